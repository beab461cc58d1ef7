"""ONNX export of the trained policy, with normalisation folded in and metadata, parity-checked."""
