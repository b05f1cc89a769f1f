"""edge-bench's headline by CPU class, from results files: `python -m benchmarks.by_cpu FILE.json…`.

With `--ort-defaults`: each model of one run against the same loop on onnxruntime's default
session options (e2e p50 and p99 of both, measured in turns), for results files made since
that baseline is the same loop (2026-12-17).

One row per results file (one edge-bench run): the CPU and its class, the setting and filter
every model was measured in first, EARLY-LSTM's e2e p50 / p99 and its ratio to the paper-style
pipeline of the same run, and the range of e2e p50 and p99 over every model of the run. README
shows it (generated), so the figures quoted are the range across the CPU classes measured, not
one machine's best run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _firsts(records: list[dict]) -> list[dict]:
    return [r for r in records if "paper" in r]  # each model's first setting carries the baselines


def row(path: Path) -> str:
    firsts = _firsts(json.loads(path.read_text()))
    if not firsts:
        raise ValueError(f"{path}: no edge-bench record with the paper-style baseline")
    first = firsts[0]
    cpu_class = first.get("cpu_class", "?")
    early = next((r for r in firsts if r["model"] == "early-lstm"), None)
    if early is None:
        headline = "—"
    else:
        loop, paper = early["memory"]["total_ms"], early["paper"]["step_ms"]["p50"]
        headline = f"{loop['p50']:.2f} / {loop['p99']:.2f} ({paper / loop['p50']:.1f}×)"
    p50s = [r["memory"]["total_ms"]["p50"] for r in firsts]
    p99s = [r["memory"]["total_ms"]["p99"] for r in firsts]
    setting = first["setting"] + ("" if "filter" not in first else f", {first['filter']} filter")
    return (
        f"| {cpu_class} | {first['cpu']} | {setting} | {headline} | {min(p50s):.2f}–{max(p50s):.2f} "
        f"| {min(p99s):.2f}–{max(p99s):.2f} | {len(firsts)} | [{path.name}]({path.as_posix()}) |"
    )


def table(paths: list[Path]) -> str:
    lines = [
        "| CPU class | CPU | setting | EARLY-LSTM e2e p50 / p99 ms (× paper-style) | e2e p50, all models "
        "| e2e p99, all models | models | results |",
        "|---|---|---|---:|---:|---:|---:|---|",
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
