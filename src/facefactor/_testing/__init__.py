"""Harnesses shared by the test suite and the bench scripts (``fuzz``: the readers' fuzz targets;
``crash``: kill-and-rerun of CLI commands). Not part of the public API; nothing in the library
imports it."""

__all__: list[str] = []
