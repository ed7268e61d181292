"""Reading a JSON file with one clear error for a damaged one (the writing side: ``_atomic``)."""

from __future__ import annotations

import json
import os
from typing import Any

__all__ = ["read_json"]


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
