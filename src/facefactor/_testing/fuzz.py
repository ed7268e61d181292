"""The fuzz harness shared by ``tests/fuzz/test_fuzz.py`` (a fixed, seeded budget in the suite) and
``bench/fuzz.py`` (longer runs, coverage-guided by atheris); not part of the public API.

A *target* is one reader fed one file: the mesh readers (OBJ, PLY ascii and binary, OFF, WRL), the
manifest CSV, a store's ``meta.json`` and ``samples.csv``, a model's ``model.json`` and
``model.safetensors`` and a training checkpoint's JSON. Every input must end in one of:

- success, or
- a *library error*: an exception of the target's own types (``MeshFormatError`` for meshes;
  ``ValueError`` / ``FileNotFoundError`` otherwise) whose message names the file (or its folder),

and stay within a time bound and a memory bound (peak traced allocations, numpy's included).
Anything else (a traceback-worthy exception, a message that names no file, too slow, too much
memory) is a *finding*, returned with the input so that it can be replayed.

Seeds live in a corpus folder, ``<corpus>/<target>/`` (the repository's is ``tests/fuzz/corpus``,
committed, written by :func:`write_seed_corpus`), which :func:`targets` takes; :func:`mutate`
derives inputs from them deterministically from a seed.
"""

from __future__ import annotations

import json
import random
import re
import shutil
import struct
import time
import tracemalloc
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

#: Bounds an input must stay within.
TIME_BOUND_S = 2.0
MEMORY_BOUND = 64 << 20  # bytes of peak traced allocation, plus 64 bytes per input byte


@dataclass
class Target:
    """A reader under fuzz: ``run(folder, data)`` writes ``data`` as its file in ``folder`` and reads it."""

    name: str
    filename: str
    run: Callable[[Path, bytes], None]
    allowed: tuple[type[BaseException], ...]
    seed_dir: Path | None = None  # its seed files (none: no seeds)


@dataclass
class Outcome:
    tried: int = 0
    ok: int = 0
    library_errors: int = 0
    findings: list[dict] = field(default_factory=list)

    def add(self, other: "Outcome") -> None:
        self.tried += other.tried
        self.ok += other.ok
        self.library_errors += other.library_errors
        self.findings += other.findings


# ---------------------------------------------------------------------------------------------
# targets


def _mesh_target(name: str, suffix: str) -> Target:
    from facefactor.io import MeshFormatError, read_mesh

    def run(folder: Path, data: bytes) -> None:
        p = folder / f"input{suffix}"
        p.write_bytes(data)
        m = read_mesh(p)
        assert m.vertices.ndim == 2 and m.vertices.shape[1] == 3 and np.isfinite(m.vertices).all()
        assert m.faces.ndim == 2 and m.faces.shape[1] == 3
        assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)

    return Target(name, f"input{suffix}", run, (MeshFormatError,))


_TRI = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def _manifest_run(folder: Path, data: bytes) -> None:
    from facefactor.data.importers import scan_manifest

    (folder / "a.obj").write_bytes(_TRI)
    (folder / "b.obj").write_bytes(_TRI)
    (folder / "m").mkdir(exist_ok=True)
    (folder / "m" / "c.obj").write_bytes(_TRI)
    (folder / "manifest.csv").write_bytes(data)
    entries = scan_manifest(folder)
    assert all(e.path.is_file() for e in entries)


def _template_copy(template: Path, folder: Path, member: str, data: bytes) -> Path:
    """A fresh copy of ``template`` in ``folder`` with its file ``member`` replaced by ``data``."""
    d = folder / template.name.lstrip("_")
    if d.exists():
        shutil.rmtree(d)
    shutil.copytree(template, d)
    (d / member).write_bytes(data)
    return d


def _store_run(member: str, corpus: Path) -> Callable[[Path, bytes], None]:
    def run(folder: Path, data: bytes) -> None:
        from facefactor.data.store import Store

        s = Store.open(_template_copy(corpus / "_store", folder, member, data))
        n = len(s)
        _ = s.samples, s.identities(), s.expressions(), s.faces
        if n:
            s.bounding_box()
            s.vertices[n - 1]
        for name in s.splits:
            s.split(name).parts()

    return run


def _model_run(member: str, corpus: Path) -> Callable[[Path, bytes], None]:
    def run(folder: Path, data: bytes) -> None:
        import torch

        from facefactor.models.base import load_model

        model = load_model(_template_copy(corpus / "_model", folder, member, data))
        with torch.no_grad():
            model.reconstruct(torch.zeros(1, model.num_vertices, 3))

    return run


def _checkpoint_run(corpus: Path) -> Callable[[Path, bytes], None]:
    def run(folder: Path, data: bytes) -> None:
        from facefactor.train.checkpoint import load_checkpoint

        load_checkpoint(_template_copy(corpus / "_checkpoint", folder, "last.json", data) / "last")

    return run


def targets(corpus: str | Path) -> dict[str, Target]:
    """Every fuzz target, by name, with its seeds and templates in ``corpus``."""
    corpus = Path(corpus)
    t = {name: _mesh_target(name, suffix) for name, suffix in
         (("obj", ".obj"), ("ply", ".ply"), ("off", ".off"), ("wrl", ".wrl"))}
    # TypeError too: the CLI reports it as one line like a ValueError; it must name the file all the same
    store_errors = (ValueError, TypeError, FileNotFoundError)
    t["manifest"] = Target("manifest", "manifest.csv", _manifest_run, store_errors)
    t["store_meta"] = Target("store_meta", "meta.json", _store_run("meta.json", corpus), store_errors)
    t["store_samples"] = Target("store_samples", "samples.csv", _store_run("samples.csv", corpus), store_errors)
    t["store_splits"] = Target("store_splits", "splits.json", _store_run("splits.json", corpus), store_errors)
    t["model_json"] = Target("model_json", "model.json", _model_run("model.json", corpus), store_errors)
    t["model_weights"] = Target("model_weights", "model.safetensors", _model_run("model.safetensors", corpus), store_errors)
    t["checkpoint_json"] = Target("checkpoint_json", "last.json", _checkpoint_run(corpus), store_errors)
    for target in t.values():
        target.seed_dir = corpus / target.name
    return t


# ---------------------------------------------------------------------------------------------
# running one input


def run_one(target: Target, data: bytes, folder: Path, *, memory: bool = True) -> tuple[str, str]:
    """Feed ``data`` to ``target`` in ``folder``: ("ok" | "library" | "finding", detail)."""
    for child in folder.iterdir():
        shutil.rmtree(child) if child.is_dir() else child.unlink()
    bound = MEMORY_BOUND + 64 * len(data)
    if memory:
        tracemalloc.start()
    t0 = time.perf_counter()
    kind, detail = "ok", ""
    try:
        target.run(folder, data)
    except target.allowed as err:
        text = str(err)
        if str(folder) in text or target.filename in text:
            kind = "library"
            if "\n" in text.strip():
                kind, detail = "finding", f"a message of several lines: {text[:300]!r}"
        else:
            kind, detail = "finding", f"{type(err).__name__} naming no file: {text[:300]}"
    except Exception as err:  # noqa: BLE001 - that is what the fuzzer looks for
        kind = "finding"
        detail = f"{type(err).__name__}: {str(err)[:300]}\n" + "".join(traceback.format_exc(limit=-4))
    finally:
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] if memory else 0
        if memory:
            tracemalloc.stop()
    if kind != "finding" and elapsed > TIME_BOUND_S:
        kind, detail = "finding", f"took {elapsed:.2f} s (bound {TIME_BOUND_S} s)"
    if kind != "finding" and peak > bound:
        kind, detail = "finding", f"allocated {peak / 2**20:.1f} MiB (bound {bound / 2**20:.1f} MiB)"
    return kind, detail


# ---------------------------------------------------------------------------------------------
# mutation

_INTERESTING_NUMBERS = [b"0", b"-1", b"1", b"3", b"2147483647", b"2147483648", b"4294967295", b"-2147483649",
                        b"9223372036854775807", b"18446744073709551616", b"1e308", b"1e309", b"-1e309", b"nan",
                        b"inf", b"-inf", b"1e-320", b"0x10", b"1_000", b"10000000000", b"1000000000000",
                        b"99999999999999999999999999", b"-0", b"3.5", b"1e9"]
_INTERESTING_BYTES = [b"\0", b"\xff", b"\xef\xbb\xbf", b"\r", b"\n", b"\r\n", b" ", b"\t", b"#", b'"', b",",
                      b"[", b"]", b"{", b"}", b"-1", b"\\", b"\x80", b"\xc3\x28", b"\xe9", b"/", b"..", b"../"]
_INTERESTING_INTS = [0, 1, 0x7F, 0x80, 0xFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 2**62, 2**63 - 1, 2**64 - 1]
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def mutate(data: bytes, rng: random.Random, others: list[bytes]) -> bytes:
    """A mutation of ``data``: one to four stacked edits (bit flips, byte edits, inserted and
    deleted ranges, numbers replaced by boundary values, binary integers overwritten, splices
    with another seed, truncation)."""
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(11)
        n = len(buf)
        if op == 0 and n:  # flip a bit
            i = rng.randrange(n)
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n:  # set a byte
            buf[rng.randrange(n)] = rng.randrange(256)
        elif op == 2:  # insert something interesting
            i = rng.randint(0, n)
            buf[i:i] = rng.choice(_INTERESTING_BYTES + _INTERESTING_NUMBERS)
        elif op == 3 and n:  # delete a range
            i = rng.randrange(n)
            del buf[i:i + rng.randint(1, max(1, min(64, n - i)))]
        elif op == 4 and n:  # duplicate a range
            i = rng.randrange(n)
            j = min(n, i + rng.randint(1, 256))
            k = rng.randint(0, n)
            buf[k:k] = buf[i:j]
        elif op in (5, 6):  # replace a number by a boundary value
            numbers = list(_NUMBER.finditer(bytes(buf)))
            if numbers:
                m = rng.choice(numbers)
                buf[m.start():m.end()] = rng.choice(_INTERESTING_NUMBERS)
        elif op == 7 and n >= 8:  # overwrite a binary integer
            i = rng.randrange(n - 7)
            size, fmt = rng.choice([(1, "<B"), (2, "<H"), (4, "<I"), (8, "<Q"), (4, ">I"), (8, ">Q")])
            v = rng.choice(_INTERESTING_INTS) & ((1 << (8 * size)) - 1)
            buf[i:i + size] = struct.pack(fmt, v)
        elif op == 8 and others:  # splice with another seed
            other = rng.choice(others)
            if other:
                i, j = rng.randint(0, n), rng.randrange(len(other))
                buf = buf[:i] + other[j:j + rng.randint(1, 512)] + buf[i:]
        elif op == 9 and n:  # truncate
            del buf[rng.randrange(n):]
        elif op == 10 and n:  # a random byte run
            i = rng.randint(0, n)
            buf[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    return bytes(buf)


def seeds(target: Target) -> list[bytes]:
    """The contents of ``target``'s seed files, in name order (none without a ``seed_dir``)."""
    d = target.seed_dir
    return [] if d is None else [p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()]


def fuzz(target: Target, n: int, seed: int, folder: Path, *, time_budget: float | None = None,
         memory: bool = True) -> Outcome:
    """Run the seeds and then ``n`` mutations of them (deterministic in ``seed``), stopping early at
    ``time_budget`` seconds."""
    rng = random.Random(f"{target.name}:{seed}")
    corpus = seeds(target)
    out = Outcome()
    for data in corpus:  # warm-up, unmeasured: the first call imports the readers (and models)
        run_one(target, data, folder, memory=False)
    start = time.monotonic()
    inputs = list(corpus)
    for i in range(n):
        inputs.append(None)  # mutated lazily
    for k, data in enumerate(inputs):
        if time_budget is not None and time.monotonic() - start > time_budget:
            break
        if data is None:
            data = mutate(rng.choice(corpus), rng, corpus)
        kind, detail = run_one(target, data, folder, memory=memory)
        out.tried += 1
        if kind == "ok":
            out.ok += 1
        elif kind == "library":
            out.library_errors += 1
        else:
            out.findings.append({"target": target.name, "input": data.hex() if len(data) < 4096 else
                                 data[:4096].hex() + "...", "detail": detail})
    return out


# ---------------------------------------------------------------------------------------------
# the seed corpus


def write_seed_corpus(root: Path) -> None:
    """(Re)write the committed seed corpus: small valid and near-valid files of every target, and
    the template store, model and checkpoint that the metadata targets edit."""
    import torch

    from facefactor.data.store_writer import StoreWriter
    from facefactor.io import write_mesh
    from facefactor.models.base import get_model_class
    from facefactor.train.checkpoint import rng_state, save_checkpoint

    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [1, 3, 2]], dtype=np.int64)
    tmp = root / "_tmp"
    tmp.mkdir()

    def put(target: str, name: str, data: bytes) -> None:
        (root / target).mkdir(exist_ok=True)
        (root / target / name).write_bytes(data)

    put("obj", "tri.obj", _TRI)
    put("obj", "full.obj", b"# a comment\nmtllib x.mtl\no face\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0.5\n"
        b"vt 0 0\nvt 1 0\nvn 0 0 1\ng g1\nusemtl m\ns 1\nf 1/1/1 2/2/1 3/1/1\nf -3//1 -1//1 -2//1\n")
    put("obj", "quad.obj", b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    write_mesh(tmp / "a.ply", verts, faces)
    put("ply", "binary_le.ply", (tmp / "a.ply").read_bytes())
    put("ply", "ascii.ply", b"ply\nformat ascii 1.0\ncomment c\nelement vertex 4\nproperty float x\nproperty float y\n"
        b"property float z\nproperty uchar red\nelement face 2\nproperty list uchar int vertex_indices\n"
        b"end_header\n0 0 0 1\n1 0 0 2\n0 1 0 3\n1 1 0.5 4\n3 0 1 2\n4 1 3 2 0\n")
    be = bytearray(b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
                   b"property double z\nelement face 2\nproperty list uchar uint vertex_indices\n"
                   b"element extra 1\nproperty list ushort short stuff\nend_header\n")
    for v in verts:
        be += struct.pack(">3d", *v)
    be += struct.pack(">B3I", 3, 0, 1, 2) + struct.pack(">B3I", 3, 1, 3, 2) + struct.pack(">H2h", 2, 5, 6)
    put("ply", "binary_be_lists.ply", bytes(be))
    put("off", "tri.off", b"OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n1 1 0.5\n3 0 1 2\n3 1 3 2\n")
    put("off", "quad.off", b"OFF\n# c\n4 1 4\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3 255 0 0\n")
    put("wrl", "shape.wrl", b"#VRML V2.0 utf8\nTransform { children [ Shape { appearance Appearance { material "
        b"Material { } } geometry IndexedFaceSet { coord DEF C Coordinate { point [ 0 0 0, 1 0 0, 0 1 0, "
        b"1 1 0.5 ] } coordIndex [ 0 1 2 -1 1 3 2 -1 ] texCoord TextureCoordinate { point [ 0 0, 1 1 ] } } } ] }\n")
    put("wrl", "two.wrl", b"#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0 "
        b"1 0 0 0 1 0 ] } coordIndex [ 0, 1, 2 ] } }\nShape { geometry IndexedFaceSet { coord Coordinate { "
        b"point [ 0 0 1, 1 0 1, 0 1 1 ] } coordIndex [ 0 1 2 -1 ] } }\n")
    put("manifest", "basic.csv", b"path,identity,expression\na.obj,p,neutral\nb.obj,p,smile\nm/c.obj,q,neutral\n")
    put("manifest", "full.csv", b"\xef\xbb\xbfpath,identity,expression,intensity,is_neutral\n"
        b'a.obj,p,neutral,0,1\n"m/c.obj",q,"smile, big",0.5,false\n')

    store = root / "_store"
    with StoreWriter(store, name="seed", faces=faces, num_vertices=4) as w:
        for i, (ident, expr) in enumerate([("p", "neutral"), ("p", "smile"), ("q", "neutral"), ("q", "smile")]):
            w.add(verts + i, ident, expr, is_neutral=expr == "neutral", source=f"s{i}.obj")
        w.add_split("default", [0, 2], [1, 3])
    for member, target in (("meta.json", "store_meta"), ("samples.csv", "store_samples")):
        put(target, member, (store / member).read_bytes())
    if (store / "splits.json").is_file():
        put("store_splits", "splits.json", (store / "splits.json").read_bytes())
    else:
        put("store_splits", "splits.json", b'{"default": {"train": [0, 2], "test": [1, 3]}}')

    cls = get_model_class("pca")
    model = cls({"num_vertices": 4, "num_faces": 2, "latent": 2})
    model.save(root / "_model")
    put("model_json", "model.json", (root / "_model" / "model.json").read_bytes())
    put("model_weights", "model.safetensors", (root / "_model" / "model.safetensors").read_bytes())

    torch.manual_seed(0)
    net = torch.nn.Linear(2, 2)
    opt = torch.optim.Adam(net.parameters())
    net(torch.ones(1, 2)).sum().backward()
    opt.step()
    (root / "_checkpoint").mkdir()
    save_checkpoint(root / "_checkpoint" / "last", net, {"epoch": 1, "step": 3, "optimizers": {"main": opt.state_dict()},
                                                         "rng": rng_state(), "history": [{"loss": 1.5}],
                                                         "best": {"value": float("inf"), "epoch": None}})
    put("checkpoint_json", "last.json", (root / "_checkpoint" / "last.json").read_bytes())
    json.loads((root / "checkpoint_json" / "last.json").read_text())
    shutil.rmtree(tmp)
