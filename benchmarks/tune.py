"""`edge-bench --tune`: the loop's session settings measured on this machine, the winner written
into the car's config with the figures that chose it.

The candidates are onnxruntime's intra-op threads (1 up to the cores the loop may use) with and
without spinning; on 2 cores, "2 threads, spin" is onnxruntime's own default, so the winner is
never slower than onnxruntime's defaults here. Each candidate runs the real edge-run loop
(mocked camera and VESC, unthrottled) in turns with the others, `rounds` times, against this
machine's noise. The winner has the lowest e2e p50; a candidate within TIE of it that uses fewer
threads or does not spin wins instead (it leaves more of the CPU to the camera driver).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from tqdm import tqdm

from benchmarks.bench import loop_record, run_loop
from benchmarks.settings import Setting, setting_name
from runtime.versions import cpu

TIE = 0.03  # within 3 % of the fastest p50 counts as as fast


def candidates(cores: int) -> list[Setting]:
    return [
        Setting(setting_name(threads, spinning), threads, spinning)
        for threads in range(1, max(min(cores, 4), 1) + 1)
        for spinning in (False, True)
    ]


def measure(model: Path, settings: list[Setting], steps: int, rounds: int) -> dict[str, dict]:
    """Each setting's loop record (`bench.loop_record`), the settings taken in turns."""
    chunks: dict[str, list] = {setting.name: [] for setting in settings}
    with tqdm(total=rounds * len(settings), desc="tune", unit="run") as progress:
        for _ in range(rounds):
            for setting in settings:
                chunks[setting.name].append(run_loop(model, steps, None, setting))
                progress.update()
    return {name: loop_record(parts) for name, parts in chunks.items()}


def choose(settings: list[Setting], records: dict[str, dict]) -> Setting:
    p50 = {setting.name: records[setting.name]["total_ms"]["p50"] for setting in settings}
    best = min(p50.values())
    near = [setting for setting in settings if p50[setting.name] <= best * (1 + TIE)]
    return min(near, key=lambda setting: (setting.threads, setting.spinning, p50[setting.name]))


def table(settings: list[Setting], records: dict[str, dict], winner: Setting) -> str:
    lines = ["| setting | e2e p50 ms | e2e p99 ms | infer p50 ms |", "|---|---:|---:|---:|"]
    for setting in settings:
        record = records[setting.name]
        mark = " **(chosen)**" if setting is winner else ""
        lines.append(
            f"| {setting.name}{mark} | {record['total_ms']['p50']:.2f} | {record['total_ms']['p99']:.2f} "
            f"| {record['infer_ms']['p50']:.2f} |"
        )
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


def tune(model: Path, config: Path | None, steps: int, rounds: int) -> Setting:
    settings = candidates(len(os.sched_getaffinity(0)))
    records = measure(model, settings, steps, rounds)
    winner = choose(settings, records)
    here = cpu()
    p50 = records[winner.name]["total_ms"]["p50"]
    others = ", ".join(
        f"{s.name} {records[s.name]['total_ms']['p50']:.2f}" for s in settings if s is not winner
    )
    summary = (
        f"edge-bench --tune {time.strftime('%Y-%m-%d')} on {here['model']} ({here['cpu_class']}), "
        f"{model.name}: e2e p50 {p50:.2f} ms (others: {others})"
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
