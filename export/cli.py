"""`edge-export`: checkpoint → ONNX (one recurrent step per call), or `--verify` a file."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="edge-export",
        description="Export a checkpoint to ONNX with raw frames in and the recurrent state as "
        "explicit inputs/outputs, checked against torch; or verify an exported file.",
    )
    parser.add_argument(
        "checkpoint",
        nargs="?",
        help="checkpoint file written by training, or an exported .onnx to re-export from its own weights",
    )
    parser.add_argument("-o", "--output", help="ONNX file to write")
    parser.add_argument("--opset", type=int, default=19, help="ONNX opset (default 19; DCN/ZACN need ≥ 19)")
    parser.add_argument("--steps", type=int, default=32, help="steps of the torch/onnxruntime parity check")
    parser.add_argument("--verify", metavar="MODEL", help="re-check an exported ONNX file and exit")
    parser.add_argument(
        "--int8",
        action="store_true",
        help="also write OUTPUT with .int8.onnx: convolutions quantized (static QDQ)",
    )
    parser.add_argument(
        "--calibration",
        metavar="FRAMES",
        nargs="+",
        help="frames for --int8: recorded episode directories, or .npz files of raw rgb uint8 [N,H,W,3] "
        "(and depth uint16 [N,H,W]) in driving order; the first 256 of each; cover the conditions "
        "the car will drive in",
    )
    args = parser.parse_args(argv)

    if args.verify:
        # onnxruntime only: this path works on the car, without torch.
        from edge.verify import VerifyError, verify_model

        try:
            print(verify_model(args.verify))
        except VerifyError as error:
            return _fail(error)
        return 0
    if not args.checkpoint or not args.output:
        parser.error("give a CHECKPOINT and -o OUTPUT, or --verify MODEL")
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    if args.int8 != bool(args.calibration):
        parser.error("--int8 and --calibration go together")

    from edge.models import CheckpointError
    from export.onnx_export import ExportError, checkpoint_from_model, export_checkpoint

    try:
        with tempfile.TemporaryDirectory() as scratch:
            checkpoint = args.checkpoint
            if Path(checkpoint).suffix == ".onnx":  # the weights of an earlier export
                checkpoint = checkpoint_from_model(checkpoint, Path(scratch) / "rebuilt.pt")
            report = export_checkpoint(checkpoint, args.output, opset=args.opset, parity_steps=args.steps)
    except (CheckpointError, ExportError) as error:
        return _fail(error)
    print(f"wrote {args.output}\n{report}")
    if args.int8:
        from export.quantize import QuantizeError, quantize_model

        int8_path = Path(args.output).with_suffix(".int8.onnx")
        try:
            print(f"wrote {int8_path}\n{quantize_model(args.output, int8_path, args.calibration)}")
        except QuantizeError as error:
            return _fail(error)
    return 0


def _fail(error: Exception) -> int:
    print(f"edge-export: error: {error}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
