"""Model tooling (PyTorch): the network definitions, training, ONNX export and checkpoint conversion.
The runtime side (ONNX sessions, the manifest check) is appliance.models."""
