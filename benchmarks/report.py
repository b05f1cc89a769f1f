"""edge-bench's reports from its records: `results.md` (every figure, the roofline, the
dashboard's and the filters' cost), `summary.md` (each model's first setting) and the plot."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from benchmarks.settings import ALIGNED_IN_MODEL, DASHBOARD, EDGE_RUN, setting_name
from runtime.config import ModelSettings


def markdown(records: list[dict], cpu: str) -> str:
    cores = len(records[0].get("cores") or os.sched_getaffinity(0))  # where it was measured
    lines = [
        f"Loop latency on {cpu}, {cores} cores, mocked camera and VESC "
        "(ms; `preprocess` = the preprocessing graph alone, once per filter and session options; "
        "`infer` = preprocessing + inference in one onnxruntime call; `e2e` = frameset ready "
        "→ command bytes written; `frame→cmd` = frameset handed to librealsense → bytes written).",
        "",
        "| model | setting | MMAC (int8) | preprocess p50 | infer p50 | e2e p50 | e2e p99 | e2e max "
        "| fps (unthrottled) | GOP/s | paper-style p50 | × paper | ORT defaults e2e p50 | × ORT defaults "
        "| drops @30 | drops @60 | frame→cmd p50 / p99 @30 |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in records:
        loop = r["memory"]
        cells = [
            r["model"],
            r["setting"],
            f"{r['macs'] / 1e6:.0f} ({r['macs_int8'] / 1e6:.0f})",
            f"{r['preprocess']['step_ms']['p50']:.2f}" if "preprocess" in r else "",
            f"{loop['infer_ms']['p50']:.2f}",
            f"{loop['total_ms']['p50']:.2f}",
            f"{loop['total_ms']['p99']:.2f}",
            f"{loop['total_ms']['max']:.2f}",
            f"{loop['fps']:.0f}",
            f"{2 * r['macs'] / (loop['infer_ms']['p50'] * 1e6):.1f}",
        ]
        # Both against our e2e: the paper's way is a whole step (resize + torch eager), and
        # onnxruntime's defaults are the same loop on its own session options.
        for key in ("paper", "ort_default"):
            if key in r:
                baseline = r[key]["step_ms"]["p50"]
                cells += [f"{baseline:.2f}", f"{baseline / loop['total_ms']['p50']:.2f}"]
            else:
                cells += ["", ""]
        for key in ("paced_30", "paced_60"):
            cells.append(str(r[key]["drops"]) if key in r else "")
        paced = r.get("paced_30", {}).get("frame_to_command_ms")
        cells.append(f"{paced['p50']:.2f} / {paced['p99']:.2f}" if paced else "")
        lines.append("| " + " | ".join(cells) + " |")
    lines += levers(records)
    lines += dashboard_cost(records)
    lines += filter_cost(records)
    lines += alignment_cost(records)
    lines += roofline_table(records)
    return "\n".join(lines) + "\n"


def roofline_table(records: list[dict]) -> list[str]:
    """Per model (its first setting): the step's work, what it achieved, and its floor."""
    rows = [r for r in records if "roofline" in r]
    if not rows:
        return []
    peaks = rows[0]["peaks"]
    lines = [
        "",
        f"Roofline ({rows[0]['setting']}): this CPU's peaks, measured in the same run with onnxruntime "
        f"on {setting_name(ModelSettings.threads, False)}: "
        f"float32 matmul {peaks['float32_gflops']:.0f} GFLOP/s, "
        f"uint8×int8 matmul {peaks['int8_gops']:.0f} GOP/s, memory copy {peaks['copy_gbps']:.1f} GB/s. "
        "The floor is the larger of the compute and the memory time the step's work needs at those "
        "peaks; `preprocess` is the preprocessing graph alone. The tail: `constant job` is one "
        "and the same float32 matmul (268 MFLOP) timed in the same turns as the loop, so its p99 − p50 "
        "is how far this machine alone stretches the tail of a job that never changes.",
        "",
        "| model | MMAC (int8) | MB read | preprocess p50 | infer p50 | GOP/s | GB/s | compute floor "
        "| memory floor | floor | × floor | e2e p99 − p50 | constant job p50 | constant job p99 − p50 |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        roof, infer = r["roofline"], r["memory"]["infer_ms"]["p50"]
        preprocess = r["preprocess"]["step_ms"]["p50"]
        lines.append(
            f"| {r['model']} | {r['macs'] / 1e6:.0f} ({r['macs_int8'] / 1e6:.0f}) | {r['bytes'] / 1e6:.2f} "
            f"| {preprocess:.2f} | {infer:.2f} | {roof['gops']:.1f} | {roof['gbps']:.2f} "
            f"| {roof['compute_floor_ms']:.2f} | {roof['memory_floor_ms']:.2f} | {roof['floor_ms']:.2f} "
            f"| {infer / roof['floor_ms']:.1f} | {tail(r['memory']['total_ms']):.2f} "
            f"| {r['constant_job']['step_ms']['p50']:.2f} | {tail(r['constant_job']['step_ms']):.2f} |"
        )
    return lines


def tail(times: dict[str, float]) -> float:
    """p99 − p50 (ms): how far the tail lies beyond the middle."""
    return times["p99"] - times["p50"]


def _span(values) -> str:
    low, high = min(values := list(values)), max(values)
    return f"{low:.2f}" if f"{low:.2f}" == f"{high:.2f}" else f"{low:.2f}–{high:.2f}"


def levers(records: list[dict]) -> list[str]:
    """Each explored model's settings side by side at the camera's 30 fps (measured in turns):
    frame → command and the CPU per frame, against the model's first setting."""
    lines = []
    for model in dict.fromkeys(r["model"] for r in records):
        mine = [r for r in records if r["model"] == model and "paced_30" in r]
        if len(mine) < 3:
            continue
        first = mine[0]["paced_30"]
        lines += [
            "",
            f"{model}: the levers at 30 fps, side by side in one run (frame→cmd against the first setting's "
            f"{first['frame_to_command_ms']['p50']:.2f} ms p50).",
            "",
            "| setting | frame→cmd p50 / p99 | Δ p50 | CPU ms a frame | Δ CPU | drops |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for r in mine:
            paced = r["paced_30"]
            latency = paced["frame_to_command_ms"]
            faster = latency["p50"] - first["frame_to_command_ms"]["p50"]
            cpu = paced["cpu_ms_per_step"]
            lines.append(
                f"| {r['setting']} | {latency['p50']:.2f} / {latency['p99']:.2f} | {faster:+.2f} "
                f"| {cpu:.1f} | {cpu - first['cpu_ms_per_step']:+.1f} | {paced['drops']} |"
            )
    return lines


def dashboard_cost(records: list[dict]) -> list[str]:
    """What serving the dashboard to a polling browser adds, model by model (measured in turns)."""
    lines = []
    by = {(r["model"], r["setting"]): r for r in records}
    for (model, name), served in by.items():
        plain = by.get((model, name.removesuffix(DASHBOARD)))
        if not name.endswith(DASHBOARD) or plain is None:
            continue
        p50 = served["memory"]["total_ms"]["p50"] - plain["memory"]["total_ms"]["p50"]
        p99 = served["memory"]["total_ms"]["p99"] - plain["memory"]["total_ms"]["p99"]
        drops = [f"{served[k]['drops']} (without: {plain[k]['drops']})" for k in ("paced_30", "paced_60")]
        lines.append(
            f"\n{model}: the dashboard with a browser polling adds {p50:+.3f} ms at e2e p50, "
            f"{p99:+.3f} ms at p99; drops at 30 fps {drops[0]}, at 60 fps {drops[1]}."
        )
    return lines


def filter_cost(records: list[dict]) -> list[str]:
    """What another antialiasing filter changes against edge-run's setting's, model by model
    (in turns)."""
    lines = []
    by = {(r["model"], r["setting"]): r for r in records}
    for (model, name), other in by.items():
        plain = by.get((model, EDGE_RUN.name))
        if plain is None or other["filter"] == plain["filter"] or "preprocess" not in other:
            continue
        alone = other["preprocess"]["step_ms"]["p50"], plain["preprocess"]["step_ms"]["p50"]
        e2e = other["memory"]["total_ms"], plain["memory"]["total_ms"]
        lines.append(
            f"\n{model}, {name}: the preprocessing alone p50 {alone[0]:.2f} ms against {alone[1]:.2f} "
            f"({plain['filter']}, edge-run's setting); e2e p50 {e2e[0]['p50']:.2f} against "
            f"{e2e[1]['p50']:.2f}, p99 {e2e[0]['p99']:.2f} against {e2e[1]['p99']:.2f}."
        )
    return lines


def alignment_cost(records: list[dict]) -> list[str]:
    """What aligning depth costs, model by model (in turns): in the graph against unaligned
    (e2e), and on the frame's path against librealsense's rs.align (frame→cmd at 30 fps)."""
    by = {(r["model"], r["setting"]): r for r in records}
    lines = []
    for (model, name), inside in by.items():
        plain = by.get((model, EDGE_RUN.name))
        if name != ALIGNED_IN_MODEL.name or plain is None:
            continue
        e2e = inside["memory"]["total_ms"], plain["memory"]["total_ms"]
        line = (
            f"\n{model}, depth aligned at model resolution: e2e p50 {e2e[0]['p50']:.2f} ms against "
            f"{e2e[1]['p50']:.2f} unaligned ({e2e[0]['p50'] - e2e[1]['p50']:+.2f}), p99 {e2e[0]['p99']:.2f} "
            f"against {e2e[1]['p99']:.2f}"
        )
        librealsense = next(
            (r for (m, _), r in by.items() if m == model and r.get("aligned_by_librealsense")), None
        )
        if librealsense is not None:
            ours, theirs = (r["paced_30"]["frame_to_command_ms"]["p50"] for r in (inside, librealsense))
            line += f"; frame→cmd p50 at 30 fps {ours:.2f} against {theirs:.2f} with rs.align"
        lines.append(line + ".")
    return lines


def summary(records: list[dict]) -> str:
    """Each model's first setting (edge-run's unless --setting), in a few columns: the table the
    documentation shows."""
    firsts = [r for r in records if "paper" in r]  # only each model's first setting carries the baselines
    names = sorted({r["setting"] for r in firsts} - {EDGE_RUN.name})
    lines = [f"Setting: {', '.join(names)}.", ""] if names else []
    where = firsts[0] if firsts else {}
    if "cpu_class" in where:
        lines += [
            f"Measured on {where['cpu']} ({where['cpu_class']}: {' '.join(where['isa'])}), "
            f"onnxruntime {where['onnxruntime']}.",
            "",
        ]
    aligned = {r["model"]: r for r in records if r["setting"] == ALIGNED_IN_MODEL.name}
    lines += [
        "Frame → command: from the frameset handed to librealsense to the command bytes written, frames "
        "offered at the camera's rate, through each model's own depth path (`rs.align` where its metadata "
        "says the camera aligns depth); CPU: the whole process's, per frame. e2e: unthrottled, frameset "
        "ready → bytes written. The paper-style pipeline runs in the same loop, camera and alignment.",
        "",
        "| model | frames | depth aligned by | frame→cmd @30 p50 / p99 | CPU ms a frame @30 | frame→cmd @60 "
        "p50 / p99 | paper-style frame→cmd @30 p50 (×) | preprocess p50 | e2e p50 | e2e p99 "
        "| unthrottled fps | paper-style step p50 | × paper | drops @30 / @60 "
        "| depth aligned in the graph: e2e p50 / p99 |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [_summary_row(r, aligned.get(r["model"])) for r in firsts]
    jobs = [r["constant_job"]["step_ms"] for r in firsts]
    lines += [
        "",
        f"The machine's own tail, in the same turns: a constant job (a float32 matmul, p50 "
        f"{_span(job['p50'] for job in jobs)} ms) had p99 − p50 = {_span(map(tail, jobs))} ms; the "
        f"loop's e2e p99 − p50 was {_span(tail(r['memory']['total_ms']) for r in firsts)} ms.",
    ]
    return "\n".join(lines) + "\n"


def _summary_row(r: dict, other: dict | None) -> str:
    """One model's row of the summary; `other`: its record aligned in the graph, if measured."""
    loop, paper = r["memory"]["total_ms"], r["paper"]["step_ms"]["p50"]
    drops = f"{r['paced_30']['drops']} / {r['paced_60']['drops']}"
    preprocess = r["preprocess"]["step_ms"]["p50"]
    with_alignment = (
        f"{other['memory']['total_ms']['p50']:.2f} / {other['memory']['total_ms']['p99']:.2f}"
        if other is not None and other is not r
        else "–"
    )
    ours = r["paced_30"]["frame_to_command_ms"]
    theirs = r["paper"].get("paced_30", {}).get("frame_to_command_ms")
    versus = f"{theirs['p50']:.2f} ({theirs['p50'] / ours['p50']:.1f}×)" if theirs else "–"
    by = "librealsense" if r.get("aligned_by_librealsense") else "–"
    if not r.get("aligned_by_librealsense") and r["setting"] == ALIGNED_IN_MODEL.name:
        by = "the graph"
    sixty = r["paced_60"]["frame_to_command_ms"]
    return (
        f"| {r['model'].upper()} | {r.get('resolution', '848x480')} | {by} "
        f"| {ours['p50']:.2f} / {ours['p99']:.2f} "
        f"| {r['paced_30']['cpu_ms_per_step']:.1f} | {sixty['p50']:.2f} / {sixty['p99']:.2f} | {versus} "
        f"| {preprocess:.2f} | {loop['p50']:.2f} | {loop['p99']:.2f} "
        f"| {r['memory']['fps']:.0f} | {paper:.1f} | {paper / loop['p50']:.1f} | {drops} "
        f"| {with_alignment} |"
    )


def plot(latencies: dict[str, np.ndarray], path: Path, setting: str = EDGE_RUN.name) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(latencies)
    figure, axis = plt.subplots(figsize=(max(6, 0.55 * len(labels) + 2), 4.5))
    axis.boxplot([latencies[label] for label in labels], showfliers=True, whis=(1, 99))
    axis.set_xticks(range(1, len(labels) + 1), labels, rotation=60, ha="right", fontsize=8)
    axis.axhline(1000 / 30, color="tab:red", linestyle="--", linewidth=1, label="33.3 ms (30 fps)")
    axis.axhline(1000 / 60, color="tab:orange", linestyle=":", linewidth=1, label="16.7 ms (60 fps)")
    axis.set_ylabel("end-to-end latency per step (ms)")
    axis.set_title(f"edge-run loop, mocked devices, {setting} (whiskers p1–p99)")
    axis.legend(loc="upper left", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    """`python -m benchmarks.report dashboard FILE.json`: what serving the dashboard cost in an
    edge-bench --dashboard run, model by model (docs/car.md shows it, generated)."""
    import argparse
    import json

    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.report", description=main.__doc__.split(":")[0]
    )
    parser.add_argument("what", choices=("dashboard",))
    parser.add_argument("results", type=Path, help="an edge-bench results.json")
    args = parser.parse_args(argv)
    records = json.loads(args.results.read_text())
    where = records[0]
    isa = f" ({where['cpu_class']}: {' '.join(where['isa'])})" if where.get("cpu_class") else ""
    print(
        f"Measured on {where.get('cpu', 'an unnamed CPU')}{isa}, onnxruntime {where.get('onnxruntime', '?')}:"
    )
    print("\n".join(f"- {line.strip()}" for line in dashboard_cost(records)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
