"""Atomic file and directory writes: build in a temporary sibling, then rename.

A reader never sees a half-written file: either the old content (or nothing) or the new one.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_dir", "PARTIAL_MARKER", "OWNER_MARKER", "write_owner", "check_replaceable"]

#: Name of the marker file a directory writer leaves while it builds a directory.
PARTIAL_MARKER = ".facefactor-partial"
#: Name of the file that says facefactor wrote a directory: ``{"format", "kind", "entries"}``.
OWNER_MARKER = ".facefactor.json"
OWNER_FORMAT = "facefactor.output/1"
#: What a directory of each kind may hold besides the entries its marker lists.
KNOWN_ENTRIES = {
    "store": frozenset({"meta.json", "vertices.npy", "faces.npy", "samples.csv", "labels", "landmarks.npy",
                        "regions.npy", "splits.json"}),
    "run": frozenset({"config.json", "model.json", "model.safetensors", "log.csv", "steps.csv", "checkpoints",
                      "tensorboard", "train_summary.json", "dr_vae_data.json", "train_codes.safetensors"}),
    "export": frozenset({"manifest.csv"}),
}


def write_owner(directory: str | os.PathLike, kind: str) -> None:
    """Mark ``directory`` as a facefactor output of ``kind`` ("store", "export", "run", ...),
    listing what it holds now (:func:`check_replaceable` replaces nothing else)."""
    d = Path(directory)
    entries = sorted(p.name for p in d.iterdir() if p.name not in (OWNER_MARKER, PARTIAL_MARKER))
    doc = {"format": OWNER_FORMAT, "kind": kind, "entries": entries}
    (d / OWNER_MARKER).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


def _owner(d: Path) -> dict | None:
    try:
        doc = json.loads((d / OWNER_MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("format") != OWNER_FORMAT or not isinstance(doc.get("kind"), str):
        return None
    if not isinstance(doc.get("entries"), list):
        doc["entries"] = []
    return doc


def _legacy_kind(d: Path) -> str | None:
    """A store or run written before owner markers: recognised by its own metadata."""
    try:
        meta = json.loads((d / "meta.json").read_text(encoding="utf-8"))
        if isinstance(meta, dict) and "format_version" in meta and "num_samples" in meta:
            return "store"
    except (OSError, ValueError):
        pass
    for name, key in (("model.json", "method"), ("config.json", "facefactor_version")):
        try:
            doc = json.loads((d / name).read_text(encoding="utf-8"))
            if isinstance(doc, dict) and key in doc:
                return "run"
        except (OSError, ValueError):
            pass
    return None


def _foreign_entries(d: Path, allowed: frozenset, kind: str) -> list[str]:
    extra = []
    for p in d.iterdir():
        if p.name in allowed or p.name in (OWNER_MARKER, PARTIAL_MARKER):
            continue
        if kind == "run" and p.is_dir() and not p.is_symlink() and not _foreign_entries(p, KNOWN_ENTRIES["run"], "run"):
            continue  # a training stage's own run folder
        extra.append(p.name)
    return sorted(extra)


def check_replaceable(path: str | os.PathLike, kind: str, protect: tuple[str | os.PathLike, ...] = ()) -> None:
    """Refuse to replace ``path`` unless facefactor wrote it as a ``kind`` and it holds nothing else.

    Replaceable: an empty directory; a directory with an owner marker of this kind (or, for a
    store or run written before markers, its own metadata) whose entries are all its own. Never
    a file, a folder of another kind, a folder holding anything else, nor one of ``protect``
    (e.g. the source being read) or a folder above one.

    Raises:
        ValueError: "refusing to overwrite PATH: why".
    """
    d = Path(path)
    if not d.exists():
        return
    if d.is_symlink() or not d.is_dir():
        raise ValueError(f"refusing to overwrite {d}: not a directory")
    real = d.resolve()
    for p in protect:
        q = Path(p).resolve()
        if q == real or real in q.parents:
            raise ValueError(f"refusing to overwrite {d}: it {'is' if q == real else 'holds'} the source {p}")
    if not any(d.iterdir()):
        return
    owner = _owner(d)
    found = owner["kind"] if owner else _legacy_kind(d)
    if found is None and (d / PARTIAL_MARKER).is_file():
        found = kind  # an unfinished write of ours
    if found is None:
        label = {"store": "dataset store", "run": "run directory"}.get(kind, kind)
        raise ValueError(f"refusing to overwrite {d}: it is not a {label} facefactor wrote (no {OWNER_MARKER} "
                         f"marker, no {kind} metadata)")
    if found != kind:
        raise ValueError(f"refusing to overwrite {d}: it is a facefactor {found}, not a {kind}")
    allowed = KNOWN_ENTRIES.get(kind, frozenset()) | frozenset(owner["entries"] if owner else ())
    extra = _foreign_entries(d, allowed, kind)
    if extra:
        shown = ", ".join(extra[:5]) + (f" and {len(extra) - 5} more" if len(extra) > 5 else "")
        raise ValueError(f"refusing to overwrite {d}: it holds what facefactor did not write there ({shown})")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary sibling path of ``path``; on success rename it onto ``path``.

    The temporary file keeps ``path``'s suffix (or ``suffix``) so writers that dispatch on it work.
    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix,
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():  # mkstemp makes 0600 files; give the usual umask-based mode
            os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False, kind: str | None = None,
               protect: tuple[str | os.PathLike, ...] = ()) -> Iterator[Path]:
    """Yield a temporary sibling directory of ``path``; on success rename it to ``path``.

    While building, the directory holds a ``PARTIAL_MARKER`` file, so a directory left behind by a
    killed writer is recognisable. With ``kind``, the finished directory gets an owner marker
    (:func:`write_owner`) and an existing ``path`` is replaced only if :func:`check_replaceable`
    allows it (``protect``: paths it must not be or hold).

    Raises:
        FileExistsError: ``path`` exists and not ``overwrite``.
        ValueError: ``path`` may not be replaced (see :func:`check_replaceable`).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists (pass overwrite to replace it)")
    if kind is not None and overwrite:
        check_replaceable(path, kind, protect)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial-", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    (tmp / PARTIAL_MARKER).write_text("written by facefactor; incomplete until renamed\n")
    try:
        yield tmp
        if kind is not None:
            write_owner(tmp, kind)
        (tmp / PARTIAL_MARKER).unlink()
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
