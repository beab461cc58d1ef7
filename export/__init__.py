"""ONNX export of a trained policy: normalisation folded in, metadata, parity with PyTorch."""
