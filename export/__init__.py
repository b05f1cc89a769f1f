"""Checkpoint → ONNX: one stateful recurrent step per call, raw frames in, parity-checked."""
