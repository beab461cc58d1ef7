"""ONNX export of a trained policy, with normalisation folded in and metadata, parity-checked against PyTorch.
"""
