"""The lean loop on the car: frames → onnxruntime step → VESC. Never imports torch."""
