"""Analysis of trained models (torch): attention maps, noise robustness, smoothness."""
