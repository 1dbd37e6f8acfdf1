"""Inference service: serves exported DPC policies (ONNX) over HTTP. Imports no torch, training or emulator."""

__all__ = ["__version__"]

__version__ = "0.1.0"
