"""Importers: build a dataset store from the file layouts the public face datasets ship in.

Layouts (``SRC`` is the dataset's root folder, or the CSV for ``manifest``):

- ``coma``: ``<identity>/<expression>/<name>.<frame>.ply`` (CoMA: ``FaceTalk_<id>/bareteeth/
  bareteeth.000001.ply``). Identities and expressions in alphabetical order, frames in numerical
  order. No sample is marked neutral. The store gets the CoMA protocol splits
  ``coma_interpolation`` and ``coma_extrapolation_<expression>`` (see :mod:`facefactor.data.splits`).
- ``facewarehouse``: ``Tester_<k>/Blendshape/shape_<j>.obj``, testers by k and shapes by j
  (numerically); expression label ``shape_<j>``; ``shape_0`` is the neutral (FaceWarehouse has 47
  shapes, shape_0 to shape_46).
- ``facescape``: ``<subject>/models_reg/<j>_<expression>.obj``, subjects in natural order, j
  numerically; expression label ``<expression>``; ``1_neutral`` is the neutral.
- ``bu3dfe``: registered BU-3DFE meshes ``<S><nnnn>_<EE><ii><RR>_F3D.wrl`` anywhere under SRC
  (e.g. ``F0001_HA03WH_F3D.wrl``): subject ``F0001`` (F female, M male), expression code NE AN DI
  FE HA SA SU, intensity ``ii`` (00 for NE, the neutral; 01-04 otherwise), ethnicity code ``RR``.
  Other BU-3DFE files named like this but not ``_F3D`` (raw scans) are not meshes of the registered
  topology and are left out (counted in the provenance). Subject attributes go to
  ``meta["identity_attributes"]``.
- ``manifest``: a CSV with a header and columns ``path,identity,expression`` plus optional
  ``intensity`` and ``is_neutral``; rows in file order; paths are relative to the CSV's folder and
  may not leave it (absolute paths, ``..`` escapes and symlinks pointing outside are rejected).
  Without an ``is_neutral`` column, a sample is neutral when its expression is ``neutral_expression``.

The folder layouts also accept ``.obj``, ``.ply`` and ``.off`` files in place of their native
suffix (e.g. a ``facefactor data export --format ply --layout facewarehouse`` re-imports); two
files for one sample (``shape_3.obj`` and ``shape_3.ply``) are an error.

Every layout goes through :func:`import_meshes`: all meshes must share the vertex count and face
array of the first; those that do not are reported together (files and counts) and the import
fails, unless ``skip_mismatched`` leaves them out (listed in ``meta["provenance"]["skipped"]``).
Options scale to millimetres (``units``), rigidly align every mesh to the first neutral (or a
template) by weighted Kabsch / Procrustes without scaling (``align``), and read meshes in worker
processes (``workers``) while writing them in file order. Progress goes to stderr every few seconds.
"""

from __future__ import annotations

import collections
import csv
import io
import itertools
import multiprocessing
import os
import pickle
import re
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from facefactor.data.splits import coma_extrapolation_splits, coma_interpolation_split
from facefactor.data.store import Split, Store
from facefactor.data.store_writer import StoreWriter
from facefactor.progress import Progress

__all__ = [
    "LAYOUTS",
    "UNITS",
    "ImportEntry",
    "TopologyMismatchError",
    "scan_layout",
    "scan_coma",
    "scan_facewarehouse",
    "scan_facescape",
    "scan_bu3dfe",
    "scan_manifest",
    "import_dataset",
    "import_meshes",
]

LAYOUTS = ("coma", "facewarehouse", "facescape", "bu3dfe", "manifest")

#: Millimetres per unit of the source meshes.
UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

BU3DFE_EXPRESSIONS = ("NE", "AN", "DI", "FE", "HA", "SA", "SU")

# How many meshes may be in flight (read, not yet written) per worker process.
_WINDOW_PER_WORKER = 8
# Seconds between progress lines on stderr.
_PROGRESS_INTERVAL = 5.0
# Mesh files the folder layouts accept besides their native suffix (so exports re-import).
_MESH_SUFFIXES = (".obj", ".ply", ".off")
# Mismatched files listed by name in the error message (the rest are counted).
_MAX_LISTED = 20


@dataclass(frozen=True)
class ImportEntry:
    """One mesh file to import and its labels.

    Attributes:
        path: the mesh file.
        identity: identity name.
        expression: expression label.
        intensity: expression intensity, or None for the default (0 neutral, 1 otherwise).
        is_neutral: whether this is the identity's neutral face.
        source: the path as recorded in the store (relative to the import source).
        frame: frame number within its sequence (CoMA), else None.
    """

    path: Path
    identity: str
    expression: str
    intensity: float | None = None
    is_neutral: bool = False
    source: str = ""
    frame: int | None = None


class TopologyMismatchError(ValueError):
    """Meshes whose vertex count or faces differ from the first mesh of an import."""


# ----------------------------------------------------------------------------------------------
# Scanning the layouts
# ----------------------------------------------------------------------------------------------


def _natural_key(text: str) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def _check_src_dir(src: str | os.PathLike, layout: str) -> Path:
    src = Path(src)
    if not src.exists():
        raise FileNotFoundError(f"{layout} source {src} does not exist")
    if not src.is_dir():
        raise ValueError(f"{layout} source {src} is not a folder")
    return src


def _subdirs(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")]


def _files(folder: Path, suffixes: tuple[str, ...] | None = None) -> list[Path]:
    suffixes = suffixes or _MESH_SUFFIXES
    return [p for p in folder.iterdir()
            if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in suffixes]


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def _raise_misnamed(bad: list[Path], root: Path, expected: str) -> None:
    if bad:
        shown = ", ".join(_rel(p, root) for p in bad[:_MAX_LISTED])
        more = f" and {len(bad) - _MAX_LISTED} more" if len(bad) > _MAX_LISTED else ""
        raise ValueError(f"{len(bad)} files in {root} do not follow the naming {expected}: {shown}{more}")


def _raise_empty(entries: list[ImportEntry], src: Path, layout: str, expected: str) -> list[ImportEntry]:
    if not entries:
        raise ValueError(f"no meshes found in {src} for layout {layout} (expected {expected})")
    return entries


def _numbered_files(folder: Path, pattern: str, group: int, what: str, bad: list[Path]) -> dict[int, Path]:
    """``{number: file}`` of the files in ``folder`` whose name matches ``pattern`` (case-insensitive;
    the number is regex group ``group``); the others are appended to ``bad``.

    Raises:
        ValueError: two files with one number.
    """
    found: dict[int, Path] = {}
    for f in _files(folder):
        m = re.fullmatch(pattern, f.name, flags=re.IGNORECASE)
        if not m:
            bad.append(f)
            continue
        k = int(m.group(group))
        if k in found:
            raise ValueError(f"{what} {k} occurs twice in {folder}: {found[k].name} and {f.name}")
        found[k] = f
    return found


def scan_coma(src: str | os.PathLike) -> list[ImportEntry]:
    """The meshes of a CoMA folder ``<identity>/<expression>/<name>.<frame>.ply`` in import order.

    Raises:
        ValueError: a ``.ply`` file not named ``<name>.<frame>.ply``; a frame number twice in one
            sequence; no meshes.
    """
    root = _check_src_dir(src, "coma")
    expected = "<identity>/<expression>/<name>.<frame>.ply"
    entries: list[ImportEntry] = []
    bad: list[Path] = []
    for ident_dir in sorted(_subdirs(root), key=lambda p: p.name):
        for expr_dir in sorted(_subdirs(ident_dir), key=lambda p: p.name):
            frames = _numbered_files(expr_dir, r"(.+)\.(\d+)\.(?:ply|obj|off)", 2, "frame", bad)
            for frame in sorted(frames):
                entries.append(ImportEntry(frames[frame], ident_dir.name, expr_dir.name, None, False,
                                           _rel(frames[frame], root), frame))
    _raise_misnamed(bad, root, expected)
    return _raise_empty(entries, root, "coma", expected)


def scan_facewarehouse(src: str | os.PathLike) -> list[ImportEntry]:
    """The meshes of a FaceWarehouse folder ``Tester_<k>/Blendshape/shape_<j>.obj`` in import order.

    Folders not named ``Tester_<k>`` are not part of the layout and are ignored.

    Raises:
        ValueError: a tester without a Blendshape folder; a misnamed ``.obj`` in it; no meshes.
    """
    root = _check_src_dir(src, "facewarehouse")
    expected = "Tester_<k>/Blendshape/shape_<j>.obj"
    testers = []
    for d in _subdirs(root):
        m = re.fullmatch(r"Tester_(\d+)", d.name)
        if m:
            testers.append((int(m.group(1)), d))
    entries: list[ImportEntry] = []
    bad: list[Path] = []
    for _, d in sorted(testers, key=lambda x: (x[0], x[1].name)):
        blend = d / "Blendshape"
        if not blend.is_dir():
            raise ValueError(f"{d} has no Blendshape folder (expected {expected})")
        shapes = _numbered_files(blend, r"shape_(\d+)\.(?:obj|ply|off)", 1, "shape", bad)
        for j in sorted(shapes):
            entries.append(ImportEntry(shapes[j], d.name, f"shape_{j}", None, j == 0, _rel(shapes[j], root)))
    _raise_misnamed(bad, root, expected)
    return _raise_empty(entries, root, "facewarehouse", expected)


def scan_facescape(src: str | os.PathLike) -> list[ImportEntry]:
    """The meshes of a FaceScape folder ``<subject>/models_reg/<j>_<expression>.obj`` in import order.

    Subject folders without ``models_reg`` are ignored.

    Raises:
        ValueError: a misnamed ``.obj`` in ``models_reg``; an expression number or name twice for
            one subject; no meshes.
    """
    root = _check_src_dir(src, "facescape")
    expected = "<subject>/models_reg/<j>_<expression>.obj"
    entries: list[ImportEntry] = []
    bad: list[Path] = []
    for d in sorted(_subdirs(root), key=lambda p: _natural_key(p.name)):
        reg = d / "models_reg"
        if not reg.is_dir():
            continue
        found: dict[int, tuple[str, Path]] = {}
        for f in _files(reg):
            m = re.fullmatch(r"(\d+)_(.+)\.(?:obj|ply|off)", f.name, flags=re.IGNORECASE)
            if not m:
                bad.append(f)
                continue
            j, expr = int(m.group(1)), m.group(2)
            if j in found:
                raise ValueError(f"expression {j} occurs twice in {reg}: {found[j][1].name} and {f.name}")
            found[j] = (expr, f)
        names = [e for e, _ in found.values()]
        if len(set(names)) != len(names):
            dup = next(e for e in names if names.count(e) > 1)
            raise ValueError(f"expression {dup!r} occurs twice in {reg}")
        for j in sorted(found):
            expr, f = found[j]
            entries.append(ImportEntry(f, d.name, expr, None, expr.lower() == "neutral", _rel(f, root)))
    _raise_misnamed(bad, root, expected)
    return _raise_empty(entries, root, "facescape", expected)


_BU3DFE_NAME = re.compile(r"([FM])(\d{4})_([A-Z]{2})(\d{2})([A-Z]{2})_([A-Za-z0-9]+)\.wrl", re.IGNORECASE)


def scan_bu3dfe(src: str | os.PathLike) -> tuple[list[ImportEntry], dict[str, Any]]:
    """The registered BU-3DFE meshes (``*_F3D.wrl``) under ``src`` in import order.

    Returns:
        ``(entries, info)``: entries ordered by subject, expression (NE AN DI FE HA SA SU) and
        intensity; ``info`` holds ``identity_attributes`` ({subject: {"sex", "ethnicity"}}) and
        ``ignored`` (how many non-F3D BU-3DFE files were left out).

    Raises:
        ValueError: a ``.wrl`` file not named like BU-3DFE; an unknown expression code; an intensity
            outside 00 (NE) / 01-04; the same subject, expression and intensity twice; no meshes.
    """
    root = _check_src_dir(src, "bu3dfe")
    expected = "<F|M><nnnn>_<NE|AN|DI|FE|HA|SA|SU><ii><RR>_F3D.wrl"
    found: dict[tuple[str, int, int], Path] = {}
    attributes: dict[str, dict[str, str]] = {}
    bad: list[Path] = []
    ignored = 0
    for f in sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() == ".wrl"
                    and not any(part.startswith(".") for part in p.relative_to(root).parts)):
        m = _BU3DFE_NAME.fullmatch(f.name)
        if not m:
            bad.append(f)
            continue
        sex, num, code, level, ethnicity, kind = m.groups()
        if kind.upper() != "F3D":
            ignored += 1
            continue
        subject, code, level = f"{sex.upper()}{num}", code.upper(), int(level)
        if code not in BU3DFE_EXPRESSIONS:
            raise ValueError(f"{_rel(f, root)}: unknown BU-3DFE expression code {code!r} (expected one of "
                             f"{', '.join(BU3DFE_EXPRESSIONS)})")
        if (code == "NE") != (level == 0) or level > 4:
            raise ValueError(f"{_rel(f, root)}: intensity {level:02d} is invalid for {code} (NE is 00, the "
                             "other expressions 01-04)")
        key = (subject, BU3DFE_EXPRESSIONS.index(code), level)
        if key in found:
            raise ValueError(f"{subject} {code}{level:02d} occurs twice: {_rel(found[key], root)} and "
                             f"{_rel(f, root)}")
        found[key] = f
        attrs = {"sex": "female" if sex.upper() == "F" else "male", "ethnicity": ethnicity.upper()}
        if attributes.setdefault(subject, attrs) != attrs:
            raise ValueError(f"{_rel(f, root)}: ethnicity code {ethnicity!r} disagrees with other files of "
                             f"{subject} ({attributes[subject]['ethnicity']!r})")
    _raise_misnamed(bad, root, expected)
    entries = [ImportEntry(found[k], k[0], BU3DFE_EXPRESSIONS[k[1]], float(k[2]), k[1] == 0,
                           _rel(found[k], root)) for k in sorted(found)]
    _raise_empty(entries, root, "bu3dfe", expected)
    return entries, {"identity_attributes": {s: attributes[s] for s in sorted(attributes)}, "ignored": ignored}


def _parse_bool(text: str) -> bool | None:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "y"):
        return True
    if t in ("0", "false", "no", "n"):
        return False
    return None


def _manifest_csv(src: str | os.PathLike) -> Path:
    path = Path(src)
    if path.is_dir():
        path = path / "manifest.csv"
    if not path.exists():
        raise FileNotFoundError(f"manifest {path} does not exist")
    return path


def scan_manifest(src: str | os.PathLike, *, neutral_expression: str = "neutral") -> list[ImportEntry]:
    """The meshes listed by a manifest CSV (``src``, or ``src/manifest.csv`` for a folder), in row order.

    Args:
        src: the CSV (header ``path,identity,expression`` plus optional ``intensity``, ``is_neutral``).
        neutral_expression: without an ``is_neutral`` column (or with an empty cell), samples with
            this expression are neutral.

    Raises:
        ValueError: text that is not UTF-8 (a byte-order mark is fine), malformed CSV (a cell over
            the csv module's 131,072 characters, an unclosed quote), a missing header or column, an
            unknown column, an empty cell, a bad number or boolean, a path that is absolute or leaves
            the CSV's folder, a mesh listed twice ("file:line: ..." messages). Two neutrals of one
            identity are a warning on stderr (see :func:`_check_manifest_duplicates`).
        FileNotFoundError: the CSV or a listed mesh does not exist.
    """
    csv_path = _manifest_csv(src)
    root = csv_path.parent.resolve()
    raw = csv_path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise ValueError(f"{csv_path}:{line}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start}); "
                         "save the manifest as UTF-8") from None
    if "\0" in text:
        line = text[:text.index("\0")].count("\n") + 1
        raise ValueError(f"{csv_path}:{line}: binary data (a NUL character) in a text manifest")
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        entries, lines = _manifest_rows(reader, csv_path, root, neutral_expression)
    except csv.Error as err:
        raise ValueError(f"{csv_path}:{reader.line_num}: malformed CSV ({err})") from None
    if not entries:
        raise ValueError(f"{csv_path}: the manifest lists no meshes")
    _check_manifest_duplicates(entries, lines, csv_path)
    return entries


def _check_manifest_duplicates(entries: list[ImportEntry], lines: list[int], csv_path: Path) -> None:
    """Refuse a file listed twice (the same row twice, or one mesh under two labels: a sample cannot be
    two samples); warn of two neutrals for one identity, which real captures can have (a neutral
    scan at the start and the end of a session): the store keeps both, and whatever needs *the*
    neutral of an identity takes the first (``Store.neutral_index``)."""
    seen: dict[str, int] = {}
    for entry, line in zip(entries, lines):
        key = os.path.normcase(str(Path(entry.path).resolve()))
        if key in seen:
            j = seen[key]
            other = entries[j]
            same = (other.identity, other.expression) == (entry.identity, entry.expression)
            what = ("the same row twice" if same else
                    f"one mesh under two labels ({other.identity}/{other.expression} and "
                    f"{entry.identity}/{entry.expression})")
            raise ValueError(f"{csv_path}:{line}: mesh {entry.source!r} is already listed at line {lines[j]}: "
                             f"{what}; list each mesh once")
        seen[key] = len(seen)
    neutral_lines: dict[str, list[int]] = {}
    for entry, line in zip(entries, lines):
        if entry.is_neutral:
            neutral_lines.setdefault(entry.identity, []).append(line)
    for identity, ls in neutral_lines.items():
        if len(ls) > 1:
            _stderr_log(f"warning: {csv_path}: identity {identity!r} has {len(ls)} neutrals (lines "
                        f"{', '.join(map(str, ls))}); all are kept, and the first (line {ls[0]}) is its "
                        "reference neutral")


def _manifest_rows(reader: Any, csv_path: Path, root: Path, neutral_expression: str
                   ) -> tuple[list[ImportEntry], list[int]]:
    entries: list[ImportEntry] = []
    lines: list[int] = []
    header = next(reader, None)
    if not header:
        raise ValueError(f"{csv_path}:1: empty manifest (expected a header path,identity,expression"
                         "[,intensity][,is_neutral])")
    columns = [h.strip() for h in header]
    missing = [c for c in ("path", "identity", "expression") if c not in columns]
    if missing:
        raise ValueError(f"{csv_path}:1: the header must name path, identity and expression; missing "
                         f"{', '.join(missing)} (got {','.join(columns)!r})")
    unknown = [c for c in columns if c not in ("path", "identity", "expression", "intensity", "is_neutral")]
    if unknown:
        raise ValueError(f"{csv_path}:1: unknown column(s) {', '.join(map(repr, unknown))} (allowed: path, identity, "
                         "expression, intensity, is_neutral)")
    if len(set(columns)) != len(columns):
        raise ValueError(f"{csv_path}:1: a column is named twice in {','.join(columns)!r}")
    col = {c: i for i, c in enumerate(columns)}
    for row in reader:
        line = reader.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(columns):
            raise ValueError(f"{csv_path}:{line}: expected {len(columns)} fields, got {len(row)}")
        where = f"{csv_path}:{line}"
        rel = row[col["path"]].strip()
        identity, expression = row[col["identity"]].strip(), row[col["expression"]].strip()
        for what, value in (("path", rel), ("identity", identity), ("expression", expression)):
            if not value:
                raise ValueError(f"{where}: empty {what}")
        path = _manifest_path(rel, root, where)
        intensity = None
        if "intensity" in col and row[col["intensity"]].strip():
            try:
                intensity = float(row[col["intensity"]])
            except ValueError:
                raise ValueError(f"{where}: intensity {row[col['intensity']]!r} is not a number") from None
            if not np.isfinite(intensity):
                raise ValueError(f"{where}: intensity {intensity} is not finite")
        neutral = expression == neutral_expression
        if "is_neutral" in col and row[col["is_neutral"]].strip():
            parsed = _parse_bool(row[col["is_neutral"]])
            if parsed is None:
                raise ValueError(f"{where}: is_neutral {row[col['is_neutral']]!r} is not a boolean (1/0, "
                                 "true/false)")
            neutral = parsed
        entries.append(ImportEntry(path, identity, expression, intensity, neutral, rel))
        lines.append(line)
    return entries, lines


def _manifest_path(rel: str, root: Path, where: str) -> Path:
    """``root / rel`` if it stays inside ``root`` (also after following symlinks), else ValueError."""
    if "\x00" in rel:
        raise ValueError(f"{where}: path contains a NUL character")
    if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).is_absolute() or PureWindowsPath(rel).drive:
        raise ValueError(f"{where}: absolute path {rel!r} is not allowed (paths are relative to the "
                         f"manifest's folder {root})")
    lexical = Path(os.path.normpath(root / rel))
    if lexical != root and root not in lexical.parents:
        raise ValueError(f"{where}: path {rel!r} escapes the manifest's folder {root} ('..')")
    resolved = (root / rel).resolve()
    if resolved != root and root not in resolved.parents:
        raise ValueError(f"{where}: path {rel!r} leads outside the manifest's folder {root} through a "
                         f"symlink (to {resolved})")
    if not resolved.is_file():
        raise FileNotFoundError(f"{where}: mesh {rel!r} does not exist (in {root})")
    return root / rel


def scan_layout(layout: str, src: str | os.PathLike, *, neutral_expression: str = "neutral"
                ) -> tuple[list[ImportEntry], dict[str, Any]]:
    """Entries of ``src`` in ``layout`` and extra meta for the store.

    Returns:
        ``(entries, extra_meta)``.

    Raises:
        ValueError: unknown layout, or what the layout's scanner raises.
    """
    if layout == "coma":
        return scan_coma(src), {}
    if layout == "facewarehouse":
        return scan_facewarehouse(src), {}
    if layout == "facescape":
        return scan_facescape(src), {}
    if layout == "bu3dfe":
        entries, info = scan_bu3dfe(src)
        return entries, {"identity_attributes": info["identity_attributes"],
                         "provenance": {"ignored_non_f3d_files": info["ignored"]}}
    if layout == "manifest":
        return scan_manifest(src, neutral_expression=neutral_expression), {}
    raise ValueError(f"unknown layout {layout!r} (expected one of {', '.join(LAYOUTS)})")


# ----------------------------------------------------------------------------------------------
# Reading meshes, in this process or in workers
# ----------------------------------------------------------------------------------------------


@dataclass
class _LoadContext:
    scale: float                     # mm per file unit
    num_vertices: int                # V of the first mesh
    faces: np.ndarray                # (F, 3) int64 faces of the first mesh
    reference: np.ndarray | None     # (V, 3) float64 alignment target in mm, or None


@dataclass
class _Loaded:
    vertices: np.ndarray | None      # (V, 3) float32 in mm, or None on a topology mismatch
    num_vertices: int
    num_faces: int
    same_counts: bool


def _load_one(path: Path, ctx: _LoadContext) -> _Loaded:
    from facefactor.io import read_mesh

    mesh = read_mesh(path)
    nv, nf = mesh.vertices.shape[0], mesh.faces.shape[0]
    same_counts = nv == ctx.num_vertices and mesh.faces.shape == ctx.faces.shape
    if not same_counts or not np.array_equal(mesh.faces, ctx.faces):
        return _Loaded(None, nv, nf, same_counts)
    verts = mesh.vertices * ctx.scale
    if ctx.reference is not None:
        from facefactor.geometry.alignment import rigid_fit

        r, t = rigid_fit(verts, ctx.reference)
        verts = verts @ r.T + t
    return _Loaded(verts.astype(np.float32), nv, nf, True)


_WORKER_CTX: _LoadContext | None = None


def _init_worker(ctx: _LoadContext) -> None:
    global _WORKER_CTX
    _WORKER_CTX = ctx


def _portable(err: BaseException) -> BaseException:
    """``err`` if it survives pickling, else an exception of a built-in base class with its message."""
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:
        for base in (FileNotFoundError, PermissionError, OSError, ValueError, TypeError):
            if isinstance(err, base):
                return base(str(err))
        return RuntimeError(f"{type(err).__name__}: {err}")


def _worker_load(path: Path) -> _Loaded | BaseException:
    try:
        return _load_one(path, _WORKER_CTX)  # type: ignore[arg-type]
    except Exception as err:  # re-raised in the parent, in file order
        return _portable(err)


def _ordered_loads(paths: Sequence[Path], ctx: _LoadContext, workers: int) -> Iterator[_Loaded]:
    """Yield the loaded meshes in the order of ``paths``, reading them in ``workers`` processes.

    At most ``workers * _WINDOW_PER_WORKER`` meshes are in flight, so memory stays bounded however
    slow the consumer is.
    """
    if workers <= 1:
        for p in paths:
            yield _load_one(p, ctx)
        return
    executor = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=(ctx,))
    try:
        it = iter(paths)
        pending = collections.deque(executor.submit(_worker_load, p)
                                    for p in itertools.islice(it, workers * _WINDOW_PER_WORKER))
        while pending:
            result = pending.popleft().result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(executor.submit(_worker_load, nxt))
            if isinstance(result, BaseException):
                raise result
            yield result
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def _stderr_log(message: str) -> None:
    print(f"facefactor: {message}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# Importing
# ----------------------------------------------------------------------------------------------


def _mismatch_message(mismatched: list[tuple[ImportEntry, _Loaded]], first: ImportEntry, nv: int, nf: int,
                      total: int) -> str:
    def describe(entry: ImportEntry, loaded: _Loaded) -> str:
        if loaded.same_counts:
            return f"{entry.source or entry.path} (V={loaded.num_vertices}, F={loaded.num_faces}, different faces)"
        return f"{entry.source or entry.path} (V={loaded.num_vertices}, F={loaded.num_faces})"

    shown = "; ".join(describe(e, l) for e, l in mismatched[:_MAX_LISTED])
    more = f"; and {len(mismatched) - _MAX_LISTED} more" if len(mismatched) > _MAX_LISTED else ""
    return (f"{len(mismatched)} of {total} meshes differ in topology from the first, "
            f"{first.source or first.path} (V={nv}, F={nf}): {shown}{more}")


def import_meshes(entries: Sequence[ImportEntry], out: str | os.PathLike, *, name: str, importer: str = "custom",
                  source: str | os.PathLike | None = None, units: str = "mm", align: bool = False,
                  align_template: str | os.PathLike | None = None, workers: int = 1,
                  skip_mismatched: bool = False, overwrite: bool = False, progress: bool = True,
                  log: Callable[[str], None] | None = None,
                  splits: Callable[[list[ImportEntry]], Mapping[str, Split]] | None = None,
                  extra_meta: Mapping[str, Any] | None = None) -> Store:
    """Read ``entries`` and write them as one store at ``out`` (atomically); return the opened store.

    Args:
        entries: the meshes, in store order.
        out: the store directory.
        name: the store's name.
        importer: recorded in the provenance (the layout name).
        source: recorded in the provenance (the dataset folder).
        units: unit of the mesh files: "mm", "cm" or "m"; the store is in mm.
        align: rigidly align every mesh (rotation + translation) to the first neutral entry (the first
            entry if none is neutral).
        align_template: align to this mesh instead (same vertex count, same units as the entries).
        workers: processes reading meshes (1: read here; 0: one per CPU).
        skip_mismatched: leave out meshes whose topology differs from the first instead of failing.
        overwrite: replace an existing store at ``out`` (only a store facefactor wrote, holding
            nothing else, and neither a source folder nor above one).
        progress: show progress on stderr (a bar on a terminal, a line every few seconds otherwise).
        log: where notes (skipped meshes) go; default stderr.
        splits: computes ``{name: Split}`` from the entries actually imported (store order).
        extra_meta: merged into meta.json (``provenance`` merged into the provenance).

    Raises:
        TopologyMismatchError: meshes differ in topology from the first and not ``skip_mismatched``.
        ValueError, FileNotFoundError: bad options, unreadable meshes (``facefactor.io.MeshFormatError``).
    """
    from facefactor.io import read_mesh

    log = log or _stderr_log
    entries = list(entries)
    if not entries:
        raise ValueError("nothing to import: no meshes")
    if units not in UNITS:
        raise ValueError(f"unknown units {units!r} (expected one of {', '.join(UNITS)})")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be a non-negative integer, got {workers!r}")
    workers = workers or (os.cpu_count() or 1)
    scale = UNITS[units]
    first = read_mesh(entries[0].path)
    nv, nf = first.vertices.shape[0], first.faces.shape[0]
    reference = None
    alignment: dict[str, Any] | None = None
    if align_template is not None:
        template = read_mesh(align_template)
        if template.vertices.shape[0] != nv:
            raise ValueError(f"alignment template {align_template} has {template.vertices.shape[0]} vertices, the "
                             f"meshes have {nv} ({entries[0].source or entries[0].path})")
        reference = template.vertices * scale
        alignment = {"method": "rigid (Kabsch, no scaling)", "reference": str(Path(align_template).resolve())}
    elif align:
        ref_entry = next((e for e in entries if e.is_neutral), entries[0])
        ref_mesh = first if ref_entry is entries[0] else read_mesh(ref_entry.path)
        if ref_mesh.vertices.shape[0] != nv:
            raise ValueError(f"alignment reference {ref_entry.source or ref_entry.path} has "
                             f"{ref_mesh.vertices.shape[0]} vertices, the first mesh has {nv}")
        reference = ref_mesh.vertices * scale
        alignment = {"method": "rigid (Kabsch, no scaling)", "reference": ref_entry.source or str(ref_entry.path),
                     "reference_is_neutral": bool(ref_entry.is_neutral)}
    ctx = _LoadContext(scale=scale, num_vertices=nv, faces=first.faces, reference=reference)
    del first

    extra = dict(extra_meta or {})
    provenance = {
        "importer": importer,
        "source": None if source is None else str(Path(source).resolve()),
        "options": {"units": units, "align": bool(align or align_template is not None),
                    "align_template": None if align_template is None else str(align_template),
                    "workers": workers, "skip_mismatched": bool(skip_mismatched)},
        **dict(extra.pop("provenance", {}) or {}),
    }
    if alignment is not None:
        provenance["alignment"] = alignment
    # plain lines every few seconds in a log, a tqdm bar on a terminal (facefactor.progress)
    report = Progress(len(entries), f"import {importer}", "meshes", enabled=progress, interval=_PROGRESS_INTERVAL)
    kept: list[ImportEntry] = []
    mismatched: list[tuple[ImportEntry, _Loaded]] = []
    protect = ([source] if source is not None else []) + [e.path for e in entries]  # never replace a source
    with StoreWriter(out, name=name, faces=ctx.faces, num_vertices=nv, overwrite=overwrite,
                     protect=protect) as writer:
        for k, (entry, loaded) in enumerate(zip(entries, _ordered_loads([e.path for e in entries], ctx, workers))):
            if loaded.vertices is None:
                mismatched.append((entry, loaded))
            else:
                writer.add(loaded.vertices, entry.identity, entry.expression, intensity=entry.intensity,
                           is_neutral=entry.is_neutral, source=entry.source or str(entry.path))
                kept.append(entry)
            report.update(1)
        report.close()
        if mismatched:
            message = _mismatch_message(mismatched, entries[0], nv, nf, len(entries))
            if not skip_mismatched:
                raise TopologyMismatchError(message + "; pass --skip-mismatched (skip_mismatched=True) to import "
                                            "the others without them")
            log("skipped " + message)
            provenance["skipped"] = [{"source": e.source or str(e.path), "num_vertices": l.num_vertices,
                                      "num_faces": l.num_faces} for e, l in mismatched]
        if splits is not None:
            for split_name, split in splits(kept).items():
                writer.add_split(split_name, split.train, split.test, split.val)
        writer.meta.update(extra)
        writer.meta["provenance"] = provenance
    return Store.open(out)


def _coma_splits(entries: list[ImportEntry]) -> dict[str, Split]:
    out: dict[str, Split] = {}
    if not entries:
        return out
    keys = [f"{e.identity}/{e.expression}" for e in entries]
    frames = [int(e.frame if e.frame is not None else i) for i, e in enumerate(entries)]
    out["coma_interpolation"] = coma_interpolation_split(keys, frames)
    if len({e.expression for e in entries}) >= 2:
        out.update(coma_extrapolation_splits([e.expression for e in entries]))
    return out


def import_dataset(layout: str, src: str | os.PathLike, out: str | os.PathLike, *, units: str = "mm",
                   align: bool = False, align_template: str | os.PathLike | None = None, workers: int = 1,
                   skip_mismatched: bool = False, overwrite: bool = False, name: str | None = None,
                   neutral_expression: str = "neutral", progress: bool = True,
                   log: Callable[[str], None] | None = None) -> Store:
    """Import the dataset at ``src`` laid out as ``layout`` into a new store at ``out``.

    Args:
        layout: one of :data:`LAYOUTS` (see the module docstring).
        src: the dataset folder (the CSV, or its folder, for ``manifest``).
        out: the store directory to create.
        name: the store's name (default: ``out``'s folder name).
        neutral_expression: ``manifest`` only: the expression label of neutral samples.
        units, align, align_template, workers, skip_mismatched, overwrite, progress, log: see
            :func:`import_meshes`.

    Returns:
        The new store, opened.
    """
    entries, extra = scan_layout(layout, src, neutral_expression=neutral_expression)
    return import_meshes(entries, out, name=name or Path(out).name, importer=layout, source=src, units=units,
                         align=align, align_template=align_template, workers=workers,
                         skip_mismatched=skip_mismatched, overwrite=overwrite, progress=progress, log=log,
                         splits=_coma_splits if layout == "coma" else None, extra_meta=extra)
