"""Offline learning: system identification (neural SSM) and DPC policy training, exported to ONNX."""
