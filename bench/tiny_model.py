"""The tiny ONNX model of bench/fixtures.py under its former module name (bench/server_load.py
and tests/test_server.py import it from here)."""

from .fixtures import write_tiny_model

__all__ = ["write_tiny_model"]
