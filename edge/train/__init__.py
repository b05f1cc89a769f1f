"""Training (torch): `edge-train` for one run, `edge-sweep` for the architecture × seed grid."""
