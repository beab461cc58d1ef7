"""The Zenoh inference service on onnxruntime: observation in, N-step pose delta out.

Never imports torch.
"""
