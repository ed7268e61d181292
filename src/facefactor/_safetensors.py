"""Checked reading of safetensors files: the header is read and validated before any tensor is.

The format (https://huggingface.co/docs/safetensors): an 8-byte little-endian header length N,
N bytes of JSON ``{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {...}}``,
then the tensor bytes. :func:`read_header` checks every field of it against the file's real size
(the length, each offset, each shape's byte count, no overlaps) so that a truncated, empty or
hostile file, or a pickle / ``torch.save`` file in its place, is one :class:`ValueError` naming
the file and what is wrong, never a ``SafetensorError`` traceback nor an allocation sized by the
file's claims. :func:`load_tensors` then loads the tensors with the safetensors library.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["DTYPE_SIZES", "MAX_HEADER_BYTES", "TensorInfo", "read_header", "load_tensors"]

#: Bytes per element of each safetensors dtype this project may meet.
DTYPE_SIZES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2,
               "BF16": 2, "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}
#: The largest JSON header accepted (the library's own limit is 100 MB).
MAX_HEADER_BYTES = 100_000_000

TensorInfo = tuple[str, tuple[int, ...]]


def _sniff(head: bytes) -> str | None:
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (a torch.save file?)"
    if head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        return "a Python pickle"
    return None


def read_header(path: str | os.PathLike) -> tuple[dict[str, TensorInfo], dict[str, str]]:
    """The tensors (name -> (dtype, shape)) and the metadata of a safetensors file, validated.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: "PATH: not a safetensors file (...)" or "PATH: tensor NAME: ...", for an empty
            or truncated file, a header length past the end, a header that is not a JSON object,
            an unknown dtype, a shape that is not a list of non-negative integers, offsets outside
            the data or overlapping, or a byte count that does not match the shape; also for a
            pickle or ``torch.save`` file (never loaded: no code runs from a checkpoint).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    size = path.stat().st_size

    def bad(why: str) -> ValueError:
        return ValueError(f"{path}: not a safetensors file ({why})")

    with open(path, "rb") as fh:
        head = fh.read(8)
        sniffed = _sniff(head)
        if sniffed:
            raise bad(f"it is {sniffed}; facefactor reads only safetensors and JSON, never pickle")
        if len(head) < 8:
            raise bad(f"{size} bytes, shorter than the 8-byte header length" if size else "empty file")
        n = int.from_bytes(head, "little")
        if n > size - 8:
            raise bad(f"the header length {n} runs past the end of the {size}-byte file (truncated?)")
        if n > MAX_HEADER_BYTES:
            raise bad(f"a header of {n} bytes, over the limit of {MAX_HEADER_BYTES}")
        raw = fh.read(n)
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise bad(f"the header is not JSON: {err}") from None
    if not isinstance(doc, dict):
        raise bad(f"the header is a JSON {type(doc).__name__}, not an object")
    data_size = size - 8 - n
    meta = doc.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise bad("__metadata__ is not an object of strings")
    tensors: dict[str, TensorInfo] = {}
    spans = []
    for name, info in doc.items():
        where = f"{path}: tensor {name!r}"
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise ValueError(f"{where}: expected {{dtype, shape, data_offsets}}, got {_short(info)}")
        dtype, shape, offsets = info["dtype"], info["shape"], info["data_offsets"]
        if dtype not in DTYPE_SIZES:
            raise ValueError(f"{where}: unknown dtype {_short(dtype)}")
        if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
            raise ValueError(f"{where}: shape {_short(shape)} is not a list of non-negative integers")
        if (not isinstance(offsets, list) or len(offsets) != 2 or not all(type(o) is int for o in offsets)
                or not 0 <= offsets[0] <= offsets[1] <= data_size):
            raise ValueError(f"{where}: data_offsets {_short(offsets)} outside the {data_size} bytes of data "
                             "(truncated?)")
        nbytes = math.prod(shape) * DTYPE_SIZES[dtype]
        if offsets[1] - offsets[0] != nbytes:
            raise ValueError(f"{where}: shape {shape} of {dtype} needs {nbytes} bytes, its offsets span "
                             f"{offsets[1] - offsets[0]}")
        tensors[name] = (dtype, tuple(shape))
        spans.append((offsets[0], offsets[1], name))
    spans.sort()
    for (a0, a1, a), (b0, b1, b) in zip(spans, spans[1:]):
        if b0 < a1:
            raise ValueError(f"{path}: tensors {a!r} and {b!r} overlap in the data")
    return tensors, meta


def load_tensors(path: str | os.PathLike, device: str = "cpu") -> dict[str, Any]:
    """All tensors of a safetensors file after :func:`read_header` has validated it.

    Raises:
        FileNotFoundError, ValueError: as :func:`read_header`; also the library's own refusal,
            as a ValueError naming the file.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    read_header(path)
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, RuntimeError) as err:
        raise ValueError(f"{path}: not a readable safetensors file ({err})") from None


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."
