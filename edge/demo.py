"""`make run` until the simulator and a trained model land: the whole chain on this machine.

An (untrained, seeded) EARLY-LSTM is exported to ONNX with its parity check, then the real
`edge-run` loop drives it on synthetic 848×480 RGB-D frames at 30 fps, with a virtual VESC on
a pseudo-terminal that decodes every serial frame. The steering is meaningless (the model
is untrained); the latency, the serial bytes and the stop at the end are real.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from export.onnx_export import export_untrained
from runtime.cli import run
from runtime.config import load_config
from runtime.pty_vesc import PtyVesc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edge.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150, help="loop steps (30 per second)")
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="where the demo model goes")
    args = parser.parse_args(argv)
    print("exporting the demo model (once) ...", flush=True)
    model = export_untrained("early-lstm", args.out)
    vesc = PtyVesc()
    try:
        config = load_config(
            None,
            {"model.path": str(model), "camera.source": "synthetic", "vesc.port": vesc.port},
        )
        code = run(config, max_steps=args.steps)
        vesc.wait_for(lambda wire: wire.ends_stopped(config.steering.neutral_servo), 1.0)
        duty, servo = vesc.of("duty"), vesc.of("servo")
        print(
            f"virtual VESC decoded {len(servo)} servo and {len(duty)} duty commands; last: "
            f"duty {duty[-1][1]:.3f}, servo {servo[-1][1]:.4f} "
            f"({'stopped, neutral' if vesc.ends_stopped(config.steering.neutral_servo) else 'NOT STOPPED'})"
        )
    finally:
        vesc.close()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
