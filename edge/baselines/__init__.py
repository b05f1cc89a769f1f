"""Baselines the paper compares against (torch for training; the exported models run in onnxruntime)."""
