"""Reading a JSON file with one clear error for a damaged one; writing one atomically."""

from __future__ import annotations

import json
import os
from typing import Any

__all__ = ["read_json", "write_json"]


def read_json(path: str | os.PathLike, hint: str = "") -> Any:
    """The JSON document in ``path``.

    Raises:
        ValueError: ``"<path>: not valid JSON (<why>)<hint>"`` for text that is not UTF-8 JSON.
        OSError: the file cannot be read.
    """
    with open(path, "rb") as fh:
        data = fh.read()
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{os.fspath(path)}: not valid JSON ({err}){hint}") from None
    except RecursionError:  # arrays nested deeper than the interpreter's stack
        raise ValueError(f"{os.fspath(path)}: not valid JSON (nested too deeply){hint}") from None


def write_json(path: str | os.PathLike, doc: Any, indent: int = 2, **kwargs: Any) -> None:
    """Write ``doc`` as JSON (and a final newline) to ``path`` atomically (``facefactor._atomic``);
    ``kwargs`` go to ``json.dumps`` (e.g. ``default=str``)."""
    from facefactor._atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=indent, **kwargs) + "\n")
