"""Inference service: serves exported DPC policies (ONNX) over HTTP. Imports no torch, training or emulator."""
