"""`python -m edge.baselines`: the TinyLidarNet baseline on the simulated LiDAR.

python -m edge.baselines lidar-data --out out/lidar/scans.npz [--tracks oval kidney …]
python -m edge.baselines lidar-train out/lidar/scans.npz --out out/lidar
python -m edge.baselines lidar-drive out/lidar/tinylidarnet.onnx --track ood-hall --laps 2 [--plot P.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from edge.sim.expert import TRAINING_DUTY

TRAINING = ["oval", "kidney", "hairpin", "chicane", "technical"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edge.baselines", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    data = commands.add_parser("lidar-data", help="expert drives → LiDAR scans with steering labels")
    data.add_argument("--out", type=Path, required=True)
    data.add_argument("--tracks", nargs="+", default=TRAINING)
    data.add_argument("--laps", type=float, default=1.0)
    train = commands.add_parser("lidar-train", help="train and export TinyLidarNet")
    train.add_argument("scans", type=Path)
    train.add_argument("--out", type=Path, required=True)
    train.add_argument("--epochs", type=int, default=30)
    train.add_argument("--seed", type=int, default=0)
    drive = commands.add_parser("lidar-drive", help="drive the simulated car with an exported TinyLidarNet")
    drive.add_argument("model", type=Path)
    drive.add_argument("--track", default="test-hall")
    drive.add_argument("--laps", type=float, default=2.0)
    drive.add_argument("--duty", type=float, default=TRAINING_DUTY)
    drive.add_argument("--plot", type=Path)
    args = parser.parse_args(argv)

    from edge.baselines import tinylidarnet as tln
    from edge.sim.track import Track

    if args.command == "lidar-data":
        recordings = []
        for name in args.tracks:
            track = Track.load(name)
            for index, variant in enumerate((track, track.reversed())):
                recordings.append(tln.expert_scans(variant, args.laps, seed=index))
                print(f"{variant.name}: {len(recordings[-1][0])} scans", flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tln.save_recordings(args.out, recordings)
        print(f"wrote {args.out}")
    elif args.command == "lidar-train":
        training = tln.train_tinylidarnet(tln.load_recordings(args.scans), args.epochs, args.seed)
        args.out.mkdir(parents=True, exist_ok=True)
        model = tln.export_tinylidarnet(training.model, args.out / "tinylidarnet.onnx")
        tln.write_facts(args.out / "tinylidarnet.json", training, [str(args.scans)])
        print(
            f"validation MSE {training.val_loss:.4f} (scaled units) after "
            f"{len(training.history)} epochs → {model}"
        )
    else:
        if not args.model.is_file():
            parser.error(f"{args.model}: no such model")
        track = Track.load(args.track)
        report = tln.drive_lidar(track, tln.OnnxLidarPolicy(args.model), args.laps, args.duty)
        print(report.summary())
        if args.plot:
            report.plot(track, args.plot)
            print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
