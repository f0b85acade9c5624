"""Test fixtures shared across the suite: toy ONNX models, tree builders and paths, a fake
OpenAI-compatible VLM server, export fixtures. Imported as ``tests.helpers.<module>``."""
