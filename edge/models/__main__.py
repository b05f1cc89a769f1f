"""`python -m edge.models`: the 20 architectures with their parameter counts.

With `--step`, each model also takes one step on a synthetic RGB-D frame (a smoke check that
every architecture builds and runs here).
"""

from __future__ import annotations

import argparse
import time

import torch

from edge.camera import D435I_NOMINAL
from edge.models.config import ARCHITECTURES, CORES, EXTRACTORS, ModelConfig
from edge.models.policy import Policy, parameter_count

# Parameter counts do not depend on the intrinsics; ZACN needs some to build.
_EXAMPLE_INTRINSICS = D435I_NOMINAL


def build(architecture: str, padded: bool) -> Policy:
    return Policy(ModelConfig(architecture, padded=padded, intrinsics=_EXAMPLE_INTRINSICS))


def parameter_table(padded: bool) -> str:
    lines = [
        f"Trainable parameters ({'padded' if padded else 'unpadded'} heads, 120×212 input)",
        "",
        "| extractor | " + " | ".join(core.upper() for core in CORES) + " |",
        "|---|" + "---:|" * len(CORES),
    ]
    for extractor in EXTRACTORS:
        counts = [f"{parameter_count(build(f'{extractor}-{core}', padded)):,}" for core in CORES]
        lines.append(f"| {extractor.upper()} | " + " | ".join(counts) + " |")
    return "\n".join(lines)


def step_all() -> None:
    torch.manual_seed(0)
    rgb = torch.rand(1, 3, 120, 212)
    depth = torch.rand(1, 1, 120, 212) * 3 + 0.3
    print("\nOne step on a synthetic frame:")
    for architecture in ARCHITECTURES:
        model = build(architecture, padded=False).eval()
        frame = rgb if model.config.in_channels == 3 else torch.cat((rgb, depth), dim=1)
        with torch.no_grad():
            start = time.perf_counter()
            steering, _ = model.step(frame, model.initial_state(1))
            elapsed_ms = (time.perf_counter() - start) * 1e3
        print(
            f"  {architecture:<10} steering {steering.item():+.4f} rad  ({elapsed_ms:5.1f} ms, eager torch)"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m edge.models", description=__doc__)
    parser.add_argument("--padded", action="store_true", help="count the TF-'same' padded variant")
    parser.add_argument("--step", action="store_true", help="step every model on a synthetic frame")
    args = parser.parse_args(argv)
    print(parameter_table(args.padded))
    if args.step:
        step_all()


if __name__ == "__main__":
    main()
