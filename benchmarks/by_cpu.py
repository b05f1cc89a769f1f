"""edge-bench's headline by CPU class, from results files: `python -m benchmarks.by_cpu FILE.json…`.

With `--ort-defaults`: each model of one run against the same loop on onnxruntime's default
session options (e2e p50 and p99 of both, measured in turns), for results files made since
that baseline is the same loop (2026-12-17).

One row per results file (one edge-bench run): the CPU and its class, then what the car waits
for with the bundled EARLY-LSTM as shipped (its 424×240 frames, depth aligned by librealsense's
rs.align as its metadata asks): frame → command bytes at the camera's 30 fps, p50 / p99 and the
CPU it takes per frame, the same at 60 fps, the paper-style pipeline through the same loop,
camera and alignment at 30 fps (and how many times slower), and its unthrottled e2e; then the
architectures at the paper's 848×480 (frame → command at 30 fps, rs.align where their metadata
asks). A run made before these were measured shows "—" there. README shows it (generated), so
the figures quoted are the range across the CPU classes measured, not one machine's best run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _firsts(records: list[dict]) -> list[dict]:
    return [r for r in records if "paper" in r]  # each model's first setting carries the baselines


def _pair(record: dict, key: str) -> str:
    return f"{record[key]['p50']:.2f} / {record[key]['p99']:.2f}"


def row(path: Path) -> str:
    firsts = _firsts(json.loads(path.read_text()))
    if not firsts:
        raise ValueError(f"{path}: no edge-bench record with the paper-style baseline")
    first = firsts[0]
    shipped = next((r for r in firsts if r.get("shipped") and r.get("architecture") == "early-lstm"), None)
    cells = ["—"] * 5
    if shipped is not None and "paced_30" in shipped.get("paper", {}):
        ours, theirs = shipped["paced_30"], shipped["paper"]["paced_30"]
        cells = [
            f"{_pair(ours, 'frame_to_command_ms')}, {ours['cpu_ms_per_step']:.1f}",
            _pair(shipped["paced_60"], "frame_to_command_ms"),
            f"{theirs['frame_to_command_ms']['p50']:.2f} "
            f"({theirs['frame_to_command_ms']['p50'] / ours['frame_to_command_ms']['p50']:.1f}×)",
            _pair(shipped["memory"], "total_ms"),
            f"{ours['drops']} / {shipped['paced_60']['drops']}",
        ]
    # Runs before the paced figures went through each model's own depth path say "—" here too.
    wide = [r for r in firsts if "architecture" in r and not r["shipped"] and "paced_30" in r]
    p50s = [r["paced_30"]["frame_to_command_ms"]["p50"] for r in wide]
    cells.append(f"{min(p50s):.2f}–{max(p50s):.2f} ({len(wide)})" if wide else "—")
    where = f"| {first.get('cpu_class', '?')} | {first['cpu']} | "
    return where + " | ".join(cells) + f" | [{path.name}]({path.as_posix()}) |"


def table(paths: list[Path]) -> str:
    lines = [
        "| CPU class | CPU | bundled EARLY-LSTM: frame→command @30 fps p50 / p99 ms, CPU ms a frame "
        "| @60 fps p50 / p99 | paper-style @30 p50 (× slower) | unthrottled e2e p50 / p99 | drops @30 / @60 "
        "| 848×480 architectures @30 p50 (models) | results |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    return "\n".join(lines + [row(path) for path in paths]) + "\n"


def against_ort_defaults(path: Path) -> str:
    """Per model: ours and onnxruntime's defaults, e2e p50 and p99, and who is faster at each;
    where the run has them, the CPU each takes per frame at the camera's 30 fps (the share of
    the 2 cores a spinning thread takes from the camera driver and the watchdog)."""
    firsts = _firsts(json.loads(path.read_text()))
    cpu = all("paced_30" in r["ort_default"] for r in firsts)
    lines = [
        "| model | e2e p50: ours / ORT defaults | e2e p99: ours / ORT defaults |"
        + (" CPU per frame at 30 fps: ours / ORT defaults |" if cpu else ""),
        "|---|---:|---:|" + ("---:|" if cpu else ""),
    ]
    faster = {"p50": 0, "p99": 0}
    for r in firsts:
        ours, theirs = r["memory"]["total_ms"], r["ort_default"]["step_ms"]
        for key in faster:
            faster[key] += ours[key] <= theirs[key]
        cells = [f"{ours['p50']:.2f} / {theirs['p50']:.2f}", f"{ours['p99']:.2f} / {theirs['p99']:.2f}"]
        if cpu:
            used = (r["paced_30"]["cpu_ms_per_step"], r["ort_default"]["paced_30"]["cpu_ms_per_step"])
            cells.append(f"{used[0]:.1f} / {used[1]:.1f} ms")
        lines.append(f"| {r['model'].upper()} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"edge-run's setting is as fast or faster at p50 for {faster['p50']} of {len(firsts)} models, "
        f"at p99 for {faster['p99']} of {len(firsts)} "
        f"({firsts[0]['cpu']}, {firsts[0].get('cpu_class', '?')}).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, nargs="+", help="edge-bench results.json files")
    parser.add_argument(
        "--ort-defaults", action="store_true", help="each model against onnxruntime's default session options"
    )
    args = parser.parse_args(argv)
    try:
        if args.ort_defaults:
            sys.stdout.write("\n".join(against_ort_defaults(path) for path in args.results))
        else:
            sys.stdout.write(table(args.results))
    except (OSError, ValueError, KeyError) as error:
        print(f"by_cpu: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
