"""The ``facefactor`` command line: thin wrappers around library functions."""

__all__ = ["main"]

from facefactor.cli.main import main
