"""`edge-data build INPUT… --out DIR [--downscale 4] [--filter F]`: recordings → a training dataset.

INPUT is one of:
- an episode directory (`edge-run --record`, `python -m edge.sim generate`), or a directory of them;
- a RealSense recording (`.bag`/`.db3`) with `--steering-log LOG.csv` (timestamp_ms,steering_rad);
- a ROS 1 `.bag` or ROS 2 bag directory with `--color-topic`, `--depth-topic`, `--steering-topic`.
A sidecar `INPUT.laps.csv` (start_s,end_s per lap) marks the laps to keep in bags and logs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from edge.data.build import DatasetError, build_dataset, same_drives
from edge.data.formats.episode import episode_recording
from edge.data.recording import SourceDataError, with_laps
from edge.preprocess import ALIGN_AT, DATASET_FILTER, FILTERS


def _recordings(args: argparse.Namespace) -> list:
    """The recordings named on the command line; SourceDataError names a bad one."""
    steering = None
    if args.car_config:
        from runtime.config import ConfigError, load_config

        try:
            steering = load_config(args.car_config).steering
        except ConfigError as error:
            raise SourceDataError(str(error)) from None
    recordings = []
    for path in args.inputs:
        if (path / "episode.json").is_file():
            recordings.append(episode_recording(path))
        elif args.color_topic:
            from edge.data.formats.ros import ros_recording

            if not path.exists():
                raise SourceDataError(f"{path}: no such ROS bag")
            recording = ros_recording(
                path,
                args.color_topic,
                args.depth_topic,
                args.steering_topic,
                args.camera_info_topic,
                steering,
            )
            recordings.append(with_laps(recording, path))
        elif path.suffix in (".bag", ".db3"):
            if args.steering_log is None:
                raise SourceDataError(
                    f"{path}: a RealSense recording needs --steering-log LOG.csv (or --color-topic etc. "
                    "for a ROS bag)"
                )
            from edge.data.formats.realsense import realsense_recording

            recordings.append(with_laps(realsense_recording(path, args.steering_log, steering), path))
        elif path.is_dir():
            episodes = sorted(p.parent for p in path.glob("*/episode.json"))
            if not episodes:
                raise SourceDataError(f"{path}: no episodes in this directory")
            recordings.extend(episode_recording(episode) for episode in episodes)
        else:
            raise SourceDataError(f"{path}: not an episode, a directory of episodes, a recording or a bag")
    return recordings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge-data", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    build = commands.add_parser("build", help="recordings → downscaled, labelled shards + manifest")
    build.add_argument("inputs", nargs="+", type=Path)
    build.add_argument("--out", type=Path, required=True)
    build.add_argument("--downscale", type=int, default=4)
    build.add_argument(
        "--filter", choices=FILTERS, default=DATASET_FILTER,
        help="antialiasing filter: area (block means, the default: fast on every CPU) or lanczos "
        "(the paper's; several ms a frame on the car without integer matrix units; docs/benchmarks.md)",
    )  # fmt: skip
    build.add_argument(
        "--depth-align-at", choices=ALIGN_AT, default="camera",
        help="camera: depth as recorded (aligned to color by librealsense, the default); model: "
        "recordings of the depth camera's own frames, aligned at model resolution with their "
        "calibration, as the exported model's graph then does on the car (docs/data-and-training.md)",
    )  # fmt: skip
    build.add_argument("--steering-log", type=Path, help="for a RealSense recording: CSV of commands")
    build.add_argument("--color-topic", help="ROS bag: sensor_msgs/Image color topic")
    build.add_argument("--depth-topic", help="ROS bag: aligned depth topic (16UC1 mm or 32FC1 m)")
    build.add_argument("--steering-topic", help="ROS bag: AckermannDriveStamped or Float64 servo topic")
    build.add_argument("--camera-info-topic", help="ROS bag: sensor_msgs/CameraInfo (intrinsics)")
    build.add_argument("--car-config", type=Path, help="car.toml whose [steering] maps servo → angle")
    build.add_argument(
        "--correction-weight", type=float, default=1.0, metavar="W",
        help="the loss weight of frames a person (or the simulator's expert) took over (HG-DAgger)",
    )  # fmt: skip
    build.add_argument(
        "--takeovers-only", type=float, metavar="SECONDS",
        help="of recordings with takeovers, keep each takeover and the SECONDS before it only",
    )  # fmt: skip
    subset = commands.add_parser("subset", help="the recordings of a dataset that drove what another's did")
    subset.add_argument("dataset", type=Path)
    subset.add_argument("--like", type=Path, required=True, help="the dataset whose drives to keep")
    subset.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "subset":
        try:
            report = same_drives(args.dataset, args.like, args.out)
        except (DatasetError, OSError, KeyError, ValueError) as error:
            print(f"edge-data: error: {error}", file=sys.stderr)
            return 1
        print(f"{report.recordings} recordings, {report.frames} frames, {report.shards} shards in {args.out}")
        return 0
    if args.color_topic and not args.steering_topic:
        parser.error("a ROS bag needs --steering-topic as well as --color-topic")
    try:
        recordings = _recordings(args)
    except SourceDataError as error:
        print(f"edge-data: error: {error}", file=sys.stderr)
        return 2
    try:
        if args.correction_weight < 0 or (args.takeovers_only is not None and args.takeovers_only < 0):
            parser.error("--correction-weight and --takeovers-only take numbers of 0 or more")
        report = build_dataset(recordings, args.out, args.downscale, args.filter, args.depth_align_at,
                               args.correction_weight, args.takeovers_only)  # fmt: skip
    except (DatasetError, SourceDataError, ValueError) as error:
        print(f"edge-data: error: {error}", file=sys.stderr)
        return 1
    print(f"{report.recordings} recordings, {report.frames} frames, {report.shards} shards in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
