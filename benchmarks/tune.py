"""`edge-bench --tune`: the loop's session settings measured on this machine, the winner written
into the car's config with the figures that chose it.

The candidates are onnxruntime's intra-op threads (1 up to the cores the loop may use) with and
without spinning; on 2 cores, "2 threads, spin" is onnxruntime's own default, so the winner is
never slower than onnxruntime's defaults here. Each candidate runs the real edge-run loop
(mocked camera and VESC, unthrottled) in turns with the others, `rounds` times, against this
machine's noise. The winner has the lowest e2e p50; a candidate within TIE of it that uses fewer
threads or does not spin wins instead (it leaves more of the CPU to the camera driver).

With `fps` the candidates run paced instead, frames offered at the camera's rate through the
mocked librealsense device, and are weighed by CPU as well: the winner has the lowest
frame→command p50 among those that use at most `cpu_budget_ms` of CPU per frame (default half
the frame period: on 2 cores the rest is the camera driver's and the guard's). Between frames
at 30 fps a core goes cold, and a setting's paced latency is not its unthrottled one: on an
AVX2-only EPYC only spinning all the time (more than a core) keeps the unthrottled step.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from tqdm import tqdm

from benchmarks.measure import loop_record, run_loop
from benchmarks.settings import Setting, setting_name
from runtime.versions import cpu

TIE = 0.03  # within 3 % of the fastest p50 counts as as fast


def candidates(cores: int) -> list[Setting]:
    return [
        Setting(setting_name(threads, spinning), threads, spinning)
        for threads in range(1, max(min(cores, 4), 1) + 1)
        for spinning in (False, True)
    ]


def measure(
    model: Path, settings: list[Setting], steps: int, rounds: int, fps: float | None = None
) -> dict[str, dict]:
    """Each setting's loop record (`bench.loop_record`), the settings taken in turns; frames
    offered at `fps` (None: unthrottled)."""
    chunks: dict[str, list] = {setting.name: [] for setting in settings}
    with tqdm(total=rounds * len(settings), desc="tune", unit="run") as progress:
        for _ in range(rounds):
            for setting in settings:
                chunks[setting.name].append(run_loop(model, steps, fps, setting))
                progress.update()
    return {name: loop_record(parts) for name, parts in chunks.items()}


def latency(record: dict) -> float:
    """What a setting is judged by: frame→command p50 when paced, e2e p50 unthrottled."""
    return record.get("frame_to_command_ms", record["total_ms"])["p50"]


def choose(settings: list[Setting], records: dict[str, dict], cpu_budget_ms: float | None = None) -> Setting:
    """The fastest setting (within TIE: the fewest threads, then no spinning) among those within
    the CPU budget per frame; none within it: the one that uses the least CPU."""
    affordable = settings
    if cpu_budget_ms is not None:
        cpu = {setting.name: records[setting.name]["cpu_ms_per_step"] for setting in settings}
        affordable = [setting for setting in settings if cpu[setting.name] <= cpu_budget_ms]
        affordable = affordable or [min(settings, key=lambda setting: cpu[setting.name])]
    p50 = {setting.name: latency(records[setting.name]) for setting in affordable}
    best = min(p50.values())
    near = [setting for setting in affordable if p50[setting.name] <= best * (1 + TIE)]
    return min(near, key=lambda setting: (setting.threads, setting.spinning, p50[setting.name]))


def table(settings: list[Setting], records: dict[str, dict], winner: Setting) -> str:
    paced = "frame_to_command_ms" in records[winner.name]
    head = "| setting | e2e p50 ms | e2e p99 ms | infer p50 ms | CPU ms per frame |"
    lines = [head + (" frame→cmd p50 ms | frame→cmd p99 ms |" if paced else ""), "|---|---:|---:|---:|---:|"]
    lines[1] += "---:|---:|" if paced else ""
    for setting in settings:
        record = records[setting.name]
        mark = " **(chosen)**" if setting is winner else ""
        line = (
            f"| {setting.name}{mark} | {record['total_ms']['p50']:.2f} | {record['total_ms']['p99']:.2f} "
            f"| {record['infer_ms']['p50']:.2f} | {record['cpu_ms_per_step']:.1f} |"
        )
        if paced:
            line += (
                f" {record['frame_to_command_ms']['p50']:.2f} | {record['frame_to_command_ms']['p99']:.2f} |"
            )
        lines.append(line)
    return "\n".join(lines)


def write_config(path: Path, winner: Setting, summary: str) -> None:
    """`[model] threads` and `spinning` set in `path` (created if missing), comments kept, the
    figures that chose them in a comment above."""
    import tomlkit

    document = tomlkit.parse(path.read_text()) if path.exists() else tomlkit.document()
    if "model" not in document:
        document["model"] = tomlkit.table()
    model = document["model"]
    model["threads"] = winner.threads
    model["spinning"] = winner.spinning
    model["threads"].comment(summary)
    path.write_text(tomlkit.dumps(document))


def tune(
    model: Path,
    config: Path | None,
    steps: int,
    rounds: int,
    fps: float | None = None,
    cpu_budget_ms: float | None = None,
) -> Setting:
    """Measures the candidates (paced at `fps`, weighed by `cpu_budget_ms`; default half the
    frame period) and writes the winner into `config` (None: prints it)."""
    settings = candidates(len(os.sched_getaffinity(0)))
    if fps is not None and cpu_budget_ms is None:
        cpu_budget_ms = 500 / fps
    records = measure(model, settings, steps, rounds, fps)
    winner = choose(settings, records, cpu_budget_ms if fps is not None else None)
    here = cpu()
    others = ", ".join(f"{s.name} {latency(records[s.name]):.2f}" for s in settings if s is not winner)
    how = "e2e p50"
    if fps is not None:
        how = f"at {fps:g} fps, CPU ≤ {cpu_budget_ms:.1f} ms per frame: frame→command p50"
    summary = (
        f"edge-bench --tune {time.strftime('%Y-%m-%d')} on {here['model']} ({here['cpu_class']}), "
        f"{model.name}: {how} {latency(records[winner.name]):.2f} ms (others: {others})"
    )
    print(table(settings, records, winner))
    print(summary)
    if config is not None:
        write_config(config, winner, summary)
        spinning = str(winner.spinning).lower()
        print(f"wrote [model] threads = {winner.threads}, spinning = {spinning} into {config}")
    else:
        print(f"[model]\nthreads = {winner.threads}\nspinning = {str(winner.spinning).lower()}")
    return winner
