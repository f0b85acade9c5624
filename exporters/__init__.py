"""Checkpoint -> ONNX exporters, parity checks, quantization and bundle writing (``cerl-export``).
Installed with the ``[train]`` extra."""
