"""PyTorch definitions of the shipped models, written for ONNX export (import torch: export tooling only)."""
