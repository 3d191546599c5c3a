"""Torch side of transnet-infer: network definitions, losses, training and ONNX export.

Nothing in ``transnet_infer`` imports this package; it is needed only to train and export models.
"""
