"""Data and training of the parts-based implicit face model (Gu 2024, ch. 4): the SDF samples of
training faces, their auto-decoder codes, the shared trainer, and fitting codes to new faces.

The training data is a :class:`SdfFaceSet`: per face, SDF samples (points, signed distances,
normals where known), the face's 68 Multi-PIE landmarks and those of its neutral, and which row of
each code table it uses. Code sharing is what teaches the parts apart (§4.1.4): every scan has its
own expression code; nose, eyes, mouth and rest codes belong to the subject that gave that part,
so a part-swapped composite ``{nose_a, eyes_a, mouth_a, rem_b}`` uses a's nose, eyes and mouth
codes and b's rest code (the ImFace-like variant: one identity code per distinct face; the
DeepSDF-like variant: one code per face).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from facefactor._atomic import atomic_path
from facefactor.models.base import Codes
from facefactor.models.parts_sdf import FitConfig, LossConfig, PartsSdf, PartsSdfConfig
from facefactor.models.parts_sdf_losses import parts_sdf_loss

__all__ = ["SdfFaceSet", "SdfFaceDataset", "SdfTrainingStore", "TEMPLATE_DONOR", "mesh_sdf_samples", "faces_from_store", "train_on_faces",
           "train_parts_sdf", "fit_codes", "fit_codes_to_mesh", "save_codes", "load_codes", "PART_CODE_NAMES"]

PART_CODE_NAMES = ("nose", "eyes", "mouth", "rest")


@dataclass
class SdfFaceSet:
    """SDF samples of F faces, concatenated (the internal training interface).

    Attributes:
        points: (N, 3) float32 sample positions, mm.
        sdf: (N,) float32 signed distances, mm (0 on the surface, negative inside).
        normals: (N, 3) float32 unit normals where ``surface``, else anything.
        surface: (N,) bool: the sample lies on the surface (its normal is known).
        offsets: (F + 1,) int64: face f's samples are ``offsets[f]:offsets[f + 1]``.
        donors: (F, 4) int64: the subject that gave each face's nose, eyes, mouth and rest.
        scan: (F,) int64: the row of each face's expression code (one per scan).
        landmarks: (F, 68, 3) float32 Multi-PIE landmarks of each face (mm), or None.
        landmarks_neutral: (F, 68, 3) float32 landmarks of each face's neutral, or None.
        names: (F,) names for reports.
        vertices: (F, V, 3) float32 registered meshes of the faces (mm), or None.
        vertices_neutral: (F, V, 3) float32 those of each face's neutral, or None.
        vertex_part: (V,) int64 part of each vertex (an index into :data:`PART_CODE_NAMES`), or
            None; with the two above it feeds ``loss.region_deform``.
    """

    points: np.ndarray
    sdf: np.ndarray
    normals: np.ndarray
    surface: np.ndarray
    offsets: np.ndarray
    donors: np.ndarray
    scan: np.ndarray
    landmarks: np.ndarray | None = None
    landmarks_neutral: np.ndarray | None = None
    names: list[str] = field(default_factory=list)
    vertices: np.ndarray | None = None
    vertices_neutral: np.ndarray | None = None
    vertex_part: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.points.shape[0]
        if self.points.shape != (n, 3) or self.normals.shape != (n, 3):
            raise ValueError(f"SDF samples: expected points and normals of shape (N, 3), got {self.points.shape} "
                             f"and {self.normals.shape}")
        if self.sdf.shape != (n,) or self.surface.shape != (n,):
            raise ValueError(f"SDF samples: expected sdf and surface of shape ({n},), got {self.sdf.shape} and "
                             f"{self.surface.shape}")
        off = np.asarray(self.offsets, dtype=np.int64)
        if off.ndim != 1 or off.size < 2 or off[0] != 0 or off[-1] != n or np.any(np.diff(off) < 1):
            raise ValueError(f"SDF samples: offsets must rise from 0 to {n} with at least one sample per face")
        self.offsets = off
        F = off.size - 1
        if self.donors.shape != (F, 4) or self.scan.shape != (F,):
            raise ValueError(f"SDF samples: expected donors (F, 4) and scan (F,) for F={F} faces, got "
                             f"{self.donors.shape} and {self.scan.shape}")
        for name in ("landmarks", "landmarks_neutral"):
            value = getattr(self, name)
            if value is not None and value.shape != (F, 68, 3):
                raise ValueError(f"SDF samples: expected {name} of shape ({F}, 68, 3), got {value.shape}")
        if not self.names:
            self.names = [f"face_{i}" for i in range(F)]
        if (self.vertices is None) != (self.vertices_neutral is None) or (self.vertices is None) != (
                self.vertex_part is None):
            raise ValueError("SDF samples: vertices, vertices_neutral and vertex_part go together")
        if self.vertices is not None:
            V = self.vertices.shape[1] if self.vertices.ndim == 3 else -1
            if (self.vertices.shape != (F, V, 3) or self.vertices_neutral.shape != (F, V, 3)
                    or np.shape(self.vertex_part) != (V,)):
                raise ValueError(f"SDF samples: expected vertices and vertices_neutral (F={F}, V, 3) and vertex_part "
                                 f"(V,), got {self.vertices.shape}, {self.vertices_neutral.shape} and "
                                 f"{np.shape(self.vertex_part)}")
            self.vertex_part = np.asarray(self.vertex_part, dtype=np.int64)
            if self.vertex_part.min() < 0 or self.vertex_part.max() >= len(PART_CODE_NAMES):
                raise ValueError(f"SDF samples: vertex_part must index {PART_CODE_NAMES}")

    @property
    def num_faces(self) -> int:
        return int(self.offsets.size - 1)

    def code_rows(self, variant: str) -> dict[str, np.ndarray]:
        """Per code name, the (F,) row of each face in that code's table (rows 0..R-1)."""
        if variant == "deepsdf":
            return {"latent": np.arange(self.num_faces)}
        rows = {"expression": _dense(self.scan)}
        if variant == "parts":
            for k, name in enumerate(PART_CODE_NAMES):
                rows[name] = _dense(self.donors[:, k])
        else:  # imface: one identity per distinct combination of donors
            rows["identity"] = _dense(np.unique(self.donors, axis=0, return_inverse=True)[1].reshape(-1))
        return rows


def _dense(values: np.ndarray) -> np.ndarray:
    return np.unique(np.asarray(values), return_inverse=True)[1].reshape(-1).astype(np.int64)


# -- SDF samples --------------------------------------------------------------------------
def _flat(surface_points: Any, surface_normals: Any, near_points: Any, near_sdf: Any, uniform_points: Any,
          uniform_sdf: Any) -> dict[str, np.ndarray]:
    sp = np.asarray(surface_points, dtype=np.float32)
    off = np.concatenate([np.asarray(near_points, dtype=np.float32).reshape(-1, 3),
                          np.asarray(uniform_points, dtype=np.float32).reshape(-1, 3)])
    osdf = np.concatenate([np.asarray(near_sdf, dtype=np.float32).reshape(-1),
                           np.asarray(uniform_sdf, dtype=np.float32).reshape(-1)])
    return {"points": np.concatenate([sp, off]),
            "sdf": np.concatenate([np.zeros(len(sp), np.float32), osdf]),
            "normals": np.concatenate([np.asarray(surface_normals, dtype=np.float32), np.zeros_like(off)]),
            "surface": np.concatenate([np.ones(len(sp), bool), np.zeros(len(off), bool)])}


def mesh_sdf_samples(verts: np.ndarray, faces: np.ndarray, n_surface: int, n_near: int, n_uniform: int, *,
                     center: np.ndarray, radius: float, near_sigma: float = 2.0, seed: Any = 0) -> dict[str, np.ndarray]:
    """SDF samples of a face mesh, mm (:func:`facefactor.geometry.sdf.sample_sdf`: the open face
    closed by lids, signs by winding number), flattened.

    Returns:
        ``points`` (N, 3), ``sdf`` (N,), ``normals`` (N, 3), ``surface`` (N,) bool, float32: the
        surface samples first.
    """
    from facefactor.geometry.sdf import sample_sdf

    s = sample_sdf(np.asarray(verts, dtype=np.float64), np.asarray(faces), surface=int(n_surface), near=int(n_near),
                   uniform=int(n_uniform), center=np.asarray(center, dtype=np.float64), radius=float(radius),
                   near_sigma=(float(near_sigma),), seed=seed)
    return _flat(s.surface_points, s.surface_normals, s.near_points, s.near_sdf, s.uniform_points, s.uniform_sdf)


def _concat_samples(items: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    out = {k: np.concatenate([it[k] for it in items]) for k in ("points", "sdf", "normals", "surface")}
    out["offsets"] = np.concatenate([[0], np.cumsum([len(it["sdf"]) for it in items])]).astype(np.int64)
    return out


def _bounding_ball(points: np.ndarray, margin: float = 1.05) -> tuple[np.ndarray, float]:
    center = 0.5 * (points.min(0) + points.max(0))
    return center, float(np.linalg.norm(points - center, axis=1).max() * margin)


class SdfTrainingStore:
    """A mesh store with the SDF samples of (some of) its meshes: what ``facefactor train
    parts-sdf`` opens. Attribute access falls through to the mesh :class:`~facefactor.data.Store`
    (splits, samples, landmarks); ``sdf`` is the :class:`~facefactor.data.sdf_store.SDFStore` or
    None (a bare mesh store: samples are drawn when training), ``sdf_row`` maps a mesh store
    sample to its SDF row."""

    def __init__(self, mesh_store: Any, sdf: Any = None):
        self.mesh = mesh_store
        self.sdf = sdf
        self.sdf_row = {} if sdf is None else {int(i): r for r, i in enumerate(np.asarray(sdf.indices))}

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["mesh"], name)

    def __len__(self) -> int:
        return len(self.mesh)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "SdfTrainingStore":
        """An SDF sample directory (``facefactor data sdf STORE OUT``; its mesh store is found from
        its meta.json) or a mesh store."""
        from facefactor.data import Store

        path = Path(path)
        meta = path / "meta.json"
        if meta.is_file():
            try:
                doc = json.loads(meta.read_text())
            except (OSError, ValueError):
                doc = {}
            if isinstance(doc, dict) and str(doc.get("format", "")).startswith("facefactor.sdf/"):
                from facefactor.data.sdf_store import SDFStore

                sdf = SDFStore.open(path)
                mesh_path = Path(doc.get("store", {}).get("path", ""))
                if not (mesh_path / "meta.json").is_file():
                    raise FileNotFoundError(f"{path}: its mesh store {mesh_path} is missing (SDF samples need the "
                                            f"store they were drawn from, for splits and landmarks)")
                return cls(Store.open(mesh_path), sdf)
        return cls(Store.open(path))


#: Code row of the template's parts in the sequential swap targets (§4.1.4, Fig. 4.4 rows 2-4).
TEMPLATE_DONOR = "__template__"
_SEQ = {"seq_nose": 1, "seq_eyes": 2, "seq_mouth": 3}


def _donors(identity: str, expression: str) -> list[str]:
    """Who gave the nose, eyes, mouth and rest of a face: a composite ``"a+b"`` (facefactor data
    swap) has a's nose, eyes and mouth and b's rest; its sequential targets ``seq_nose`` /
    ``seq_eyes`` / ``seq_mouth`` the template's first 1 / 2 / 3 parts."""
    if "+" not in identity:
        return [identity] * 4
    a, b = identity.split("+", 1)
    out = [a, a, a, b]
    for k in range(_SEQ.get(expression, 0)):
        out[k] = TEMPLATE_DONOR
    return out


def _face_samples(store: SdfTrainingStore, i: int, cfg: Any, center: np.ndarray, radius: float,
                  seed: int) -> dict[str, np.ndarray]:
    if store.sdf is None:
        return mesh_sdf_samples(np.asarray(store.vertices[i], dtype=np.float64), store.faces, cfg.n_surface,
                                cfg.n_near, cfg.n_uniform, center=center, radius=radius, near_sigma=cfg.near_sigma,
                                seed=np.random.default_rng([seed, int(i)]))
    r = store.sdf_row.get(int(i))
    if r is None:
        raise ValueError(f"sample {i} of store {store.path} has no SDF samples in {store.sdf.path}")
    sd = store.sdf
    # the stored samples are independent draws: the first n of each kind are a random subset
    return _flat(sd.surface_points[r, :cfg.n_surface], sd.surface_normals[r, :cfg.n_surface],
                 sd.near_points[r, :cfg.n_near], sd.near_sdf[r, :cfg.n_near],
                 sd.uniform_points[r, :cfg.n_uniform], sd.uniform_sdf[r, :cfg.n_uniform])


def faces_from_store(store: Any, indices: Sequence[int], config: PartsSdfConfig, *, seed: int = 0,
                     swaps: Any = None) -> tuple[SdfFaceSet, np.ndarray, float]:
    """The training faces: samples ``indices`` of ``store`` (an :class:`SdfTrainingStore` or a
    mesh store) and, with ``swaps`` (another one, of part-swapped composites), all of its faces.

    Every face gets its own expression code; its parts' codes are those of the subjects that gave
    them (:func:`_donors`). The stores need 68 landmarks for the landmark losses (without them
    those terms are off).

    Returns:
        ``(face set, center (3,), radius)``: the ball of the samples (the SDF store's, else the
        meshes' bounding ball).

    Raises:
        ValueError: no samples; a composite made from a subject outside ``indices``.
    """
    if not isinstance(store, SdfTrainingStore):
        store = SdfTrainingStore(store)
    indices = np.asarray(indices, dtype=np.int64)
    if indices.size == 0:
        raise ValueError("parts-sdf: no training samples")
    cfg = config.data
    if store.sdf is not None:
        ball = store.sdf.meta["ball"]
        center, radius = np.asarray(ball["center"], dtype=np.float64), float(ball["radius"])
    else:
        center, radius = _bounding_ball(np.asarray(store.vertices[indices], dtype=np.float64).reshape(-1, 3))
    parts: list[tuple[SdfTrainingStore, np.ndarray]] = [(store, indices)]
    if swaps is not None:
        if not isinstance(swaps, SdfTrainingStore):
            swaps = SdfTrainingStore(swaps)
        swap_idx = (np.asarray(swaps.sdf.indices, dtype=np.int64) if swaps.sdf is not None
                    else np.arange(len(swaps), dtype=np.int64))
        known = {str(x) for x in np.asarray(store.samples.identity)[indices]}
        for i in swap_idx:
            ident = str(swaps.samples.identity[i])
            for d in _donors(ident, str(swaps.samples.expression[i])):
                if d != TEMPLATE_DONOR and d not in known:
                    raise ValueError(f"swap store {swaps.path}: composite {ident!r} uses subject {d!r}, which is "
                                     f"not among the training identities (swap only training faces)")
        parts.append((swaps, swap_idx))
    items, donors, names, lms, lmns, verts, vertns = [], [], [], [], [], [], []
    vertex_part = _vertex_parts(store) if cfg.region_points > 0 else None
    for src, idx in parts:
        lm_ids = getattr(src, "landmarks", None)
        have_lm = lm_ids is not None and len(lm_ids) == 68
        ident = np.asarray(src.samples.identity)
        expr = np.asarray(src.samples.expression)
        same_mesh = vertex_part is not None and src.num_vertices == len(vertex_part)
        for i in idx:
            items.append(_face_samples(src, int(i), cfg, center, radius, seed))
            donors.append(_donors(str(ident[i]), str(expr[i])))
            names.append(f"{ident[i]}/{expr[i]}")
            row = src.neutral_index(str(ident[i])) if "+" not in str(ident[i]) else None
            v = np.asarray(src.vertices[i], dtype=np.float64)
            vn = np.asarray(src.vertices[row], dtype=np.float64) if row is not None else v
            if have_lm:
                ids = np.asarray(lm_ids)
                lms.append(v[ids])
                lmns.append(vn[ids])
            if same_mesh:
                verts.append(v.astype(np.float32))
                vertns.append(vn.astype(np.float32))
    have = len(lms) == len(items)
    have_v = vertex_part is not None and len(verts) == len(items)
    cat = _concat_samples(items)
    table = {d: k for k, d in enumerate(sorted({d for row in donors for d in row}))}
    donor_ids = np.asarray([[table[d] for d in row] for row in donors], dtype=np.int64)
    face_set = SdfFaceSet(cat["points"], cat["sdf"], cat["normals"], cat["surface"], cat["offsets"],
                          donors=donor_ids, scan=np.arange(len(items)),
                          landmarks=np.asarray(lms, dtype=np.float32) if have else None,
                          landmarks_neutral=np.asarray(lmns, dtype=np.float32) if have else None, names=names,
                          vertices=np.asarray(verts) if have_v else None,
                          vertices_neutral=np.asarray(vertns) if have_v else None,
                          vertex_part=vertex_part if have_v else None)
    return face_set, center, radius


def _vertex_parts(store: Any) -> np.ndarray | None:
    """(V,) part index (into :data:`PART_CODE_NAMES`) of every vertex of a store with regions
    nose / eyes / mouth (every other region is the rest), or None."""
    regions, names = getattr(store, "regions", None), getattr(store, "region_names", None)
    if regions is None or names is None or not {"nose", "eyes", "mouth"} <= set(names):
        return None
    table = np.array([PART_CODE_NAMES.index(n) if n in PART_CODE_NAMES[:3] else 3 for n in names], dtype=np.int64)
    return table[np.asarray(regions, dtype=np.int64)]


# -- the dataset the trainer iterates ------------------------------------------------------
class SdfFaceDataset(torch.utils.data.Dataset):
    """Item f: ``points_per_face`` random SDF samples of face f (a ``surface_fraction`` share on
    the surface), its code rows and landmarks (in the order of ``landmark_ids``)."""

    def __init__(self, faces: SdfFaceSet, rows: Mapping[str, np.ndarray], points_per_face: int,
                 surface_fraction: float, landmark_ids: Sequence[int] | None, region_points: int = 0):
        self.faces = faces
        self.rows = {k: torch.as_tensor(v) for k, v in rows.items()}
        self.n = int(points_per_face)
        self.frac = float(surface_fraction)
        self.points = torch.from_numpy(np.ascontiguousarray(faces.points, dtype=np.float32))
        self.sdf = torch.from_numpy(np.ascontiguousarray(faces.sdf, dtype=np.float32))
        self.normals = torch.from_numpy(np.ascontiguousarray(faces.normals, dtype=np.float32))
        self.surface = torch.from_numpy(np.ascontiguousarray(faces.surface))
        self.lm = self.lmn = None
        if landmark_ids is not None and faces.landmarks is not None and faces.landmarks_neutral is not None:
            ids = list(landmark_ids)
            self.lm = torch.from_numpy(np.ascontiguousarray(faces.landmarks[:, ids], dtype=np.float32))
            self.lmn = torch.from_numpy(np.ascontiguousarray(faces.landmarks_neutral[:, ids], dtype=np.float32))
        self.region_points = int(region_points) if faces.vertices is not None else 0
        if self.region_points:
            self.verts = torch.from_numpy(np.ascontiguousarray(faces.vertices, dtype=np.float32))
            self.verts_n = torch.from_numpy(np.ascontiguousarray(faces.vertices_neutral, dtype=np.float32))
            #: the template's registered mesh: the mean neutral (as the template landmarks)
            self.template_mesh = self.verts_n.double().mean(0).float()
            self.vertex_part = torch.from_numpy(faces.vertex_part)
        # per face, its surface and off-surface sample indices
        self._surf: list[Tensor] = []
        self._off: list[Tensor] = []
        for f in range(faces.num_faces):
            a, b = int(faces.offsets[f]), int(faces.offsets[f + 1])
            s = torch.from_numpy(faces.surface[a:b])
            ar = torch.arange(a, b)
            self._surf.append(ar[s])
            self._off.append(ar[~s])

    def __len__(self) -> int:
        return self.faces.num_faces

    def _draw(self, pool: Tensor, n: int) -> Tensor:
        return pool[torch.randint(len(pool), (n,))]

    def __getitem__(self, f: int) -> dict[str, Any]:
        surf, off = self._surf[f], self._off[f]
        n_s = self.n if len(off) == 0 else (0 if len(surf) == 0 else int(round(self.n * self.frac)))
        idx = torch.cat([self._draw(surf, n_s), self._draw(off, self.n - n_s) if self.n > n_s else surf[:0]])
        item: dict[str, Any] = {"points": self.points[idx], "sdf": self.sdf[idx], "normals": self.normals[idx],
                                "surface": self.surface[idx], "code_index": {k: v[f] for k, v in self.rows.items()}}
        if self.lm is not None:
            item.update(landmarks=self.lm[f], landmarks_neutral=self.lmn[f], has_landmarks=torch.tensor(True))
        if self.region_points:
            vi = torch.randint(self.verts.shape[1], (self.region_points,))
            item.update(region_points=self.verts[f, vi], region_neutral=self.verts_n[f, vi],
                        region_template=self.template_mesh[vi], region_part=self.vertex_part[vi])
        return item


class _AutoDecoder(nn.Module):
    """The model and the training codes (one embedding table per code name), trained together."""

    def __init__(self, model: PartsSdf, rows: Mapping[str, np.ndarray], init_std: float, seed: int):
        super().__init__()
        self.model = model
        gen = torch.Generator().manual_seed(seed)
        self.codes = nn.ParameterDict({
            name: nn.Parameter(torch.randn(int(np.max(r)) + 1, model.code_sizes[name], generator=gen) * init_std)
            for name, r in rows.items()})

    def batch_codes(self, index: Mapping[str, Tensor]) -> dict[str, Tensor]:
        return {name: self.codes[name][index[name]] for name in self.model.code_sizes}

    def face_codes(self, rows: Mapping[str, np.ndarray]) -> dict[str, Tensor]:
        return {name: self.codes[name].detach()[torch.as_tensor(rows[name])] for name in self.model.code_sizes}


# -- training -----------------------------------------------------------------------------
def _template_landmarks(faces: SdfFaceSet, ids: Sequence[int]) -> np.ndarray | None:
    if faces.landmarks_neutral is None:
        return None
    return faces.landmarks_neutral[:, list(ids)].astype(np.float64).mean(0)


def train_on_faces(faces: SdfFaceSet, config: PartsSdfConfig, run_dir: str | os.PathLike, *,
                   center: np.ndarray | None = None, radius: float | None = None
                   ) -> tuple[PartsSdf, dict[str, Tensor]]:
    """Train a parts-sdf model and its auto-decoder codes on ``faces``.

    Args:
        faces: the training faces' SDF samples.
        config: the run's config.
        run_dir: where the trainer writes logs and checkpoints.
        center, radius: the normalisation ball (default: the samples' bounding ball).

    Returns:
        ``(model, codes)``: the trained model (CPU, eval) and each training face's codes (name ->
        (F, L)).
    """
    config.validate()
    if center is None or radius is None:
        c, r = _bounding_ball(faces.points[faces.surface] if faces.surface.any() else faces.points)
        center = c if center is None else center
        radius = r if radius is None else radius
    torch.manual_seed(config.seed)
    net = config.network
    model_cfg: dict[str, Any] = {"network": _asdict(net), "center": [float(v) for v in center],
                                 "scale": float(radius)}
    probe = PartsSdf(model_cfg)
    tl = _template_landmarks(faces, probe.landmark_ids)
    if tl is not None:
        model_cfg["template_landmarks"] = ((tl - center) / radius).tolist()
    model = PartsSdf(model_cfg)
    rows = faces.code_rows(net.variant)
    auto = _AutoDecoder(model, rows, config.code_init_std, config.seed)
    data = SdfFaceDataset(faces, rows, config.data.points_per_face, config.data.surface_fraction,
                          model.landmark_ids if tl is not None else None,
                          config.data.region_points if config.loss.region_deform > 0 else 0)
    weights: LossConfig = config.loss

    def loss_fn(module: nn.Module, batch: Mapping[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
        codes = module.batch_codes(batch["code_index"])  # type: ignore[operator]
        return parts_sdf_loss(module.model, codes, batch, weights)  # type: ignore[union-attr]

    from facefactor.train.trainer import Trainer, make_optimizer, make_scheduler

    opt = make_optimizer(model.parameters(), config.optimizer)
    opt.add_param_group({"params": list(auto.codes.parameters()), "lr": config.code_lr})
    sched = make_scheduler(opt, config.optimizer, config.train.epochs)
    trainer = Trainer(auto, data, config.train, run_dir, loss_fn=loss_fn, optimizers=opt, schedulers=sched)
    trainer.fit()
    auto.cpu().eval()
    codes = auto.face_codes(rows)
    model.set_code_prior({k: v for k, v in auto.codes.items()})
    return model.eval(), codes


def _asdict(obj: Any) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(obj)


def train_parts_sdf(store: Any, train_indices: Any, config: PartsSdfConfig, run_dir: str | os.PathLike) -> PartsSdf:
    """``facefactor train parts-sdf``: the SDF samples of the store's training meshes (and of the
    part-swapped composites of ``data.swap_sdf``), training, and the training codes written to
    ``RUN/train_codes.safetensors`` (for ``facefactor decode``)."""
    swaps = SdfTrainingStore.open(config.data.swap_sdf) if config.data.swap_sdf else None
    faces, center, radius = faces_from_store(store, train_indices, config, seed=config.seed, swaps=swaps)
    model, codes = train_on_faces(faces, config, run_dir, center=center, radius=radius)
    save_codes(Path(run_dir) / "train_codes.safetensors", model.dict_to_codes(codes), faces.names)
    return model


# -- codes of new faces (eq. 4.12) and code files -----------------------------------------
def fit_codes(model: PartsSdf, points: Any, sdf: Any, normals: Any, surface: Any, config: FitConfig | None = None,
              *, reg: float | None = None, loss: LossConfig | None = None, seed: int = 0,
              init: Codes | None = None) -> tuple[Codes, list[float]]:
    """Auto-decode one face: its codes by minimising L_rec + lambda_reg L_reg with the network
    frozen (eq. 4.12).

    Args:
        model: a trained model.
        points: (N, 3) mm SDF samples of the face; sdf (N,) mm; normals (N, 3); surface (N,) bool.
        config: steps, learning rate, samples per step.
        reg: lambda_reg (default ``config.reg``, else the training default 1e6).
        loss: the other weights (default :class:`LossConfig`).
        seed: the sampling generator's seed.
        init: starting codes (default the prior mean).

    Returns:
        ``(codes (batch 1), loss per step)``.
    """
    config = config or FitConfig()
    loss = loss or LossConfig()
    weights = LossConfig(**{**_asdict(loss), "reg": reg if reg is not None else
                            (config.reg if config.reg is not None else loss.reg)})
    pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"fit_codes: expected points of shape (N, 3), N >= 1, got {tuple(pts.shape)}")
    s = torch.as_tensor(np.asarray(sdf), dtype=torch.float32)
    nrm = torch.as_tensor(np.asarray(normals), dtype=torch.float32)
    srf = torch.as_tensor(np.asarray(surface), dtype=torch.bool)
    if s.shape != (len(pts),) or nrm.shape != pts.shape or srf.shape != (len(pts),):
        raise ValueError(f"fit_codes: sdf, normals and surface must match {len(pts)} points, got {tuple(s.shape)}, "
                         f"{tuple(nrm.shape)}, {tuple(srf.shape)}")
    dev = model.center.device
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    start = init.to(dev) if init is not None else model.dict_to_codes(
        {k: model.get_buffer(f"code_mean_{k}")[None].clone() for k in model.code_sizes})
    z = {k: v.detach().clone().requires_grad_(True) for k, v in model.codes_to_dict(start).items()}
    opt = torch.optim.Adam(list(z.values()), lr=config.lr)
    gen = torch.Generator().manual_seed(seed)
    history: list[float] = []
    try:
        for _ in range(config.steps):
            idx = torch.randint(len(pts), (min(config.points, len(pts)),), generator=gen)
            batch = {"points": pts[idx][None].to(dev), "sdf": s[idx][None].to(dev),
                     "normals": nrm[idx][None].to(dev), "surface": srf[idx][None].to(dev)}
            value, _ = parts_sdf_loss(model, z, batch, weights, with_landmarks=False)
            opt.zero_grad(set_to_none=True)
            value.backward()
            opt.step()
            history.append(float(value.detach()))
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    return model.dict_to_codes({k: v.detach() for k, v in z.items()}), history


def fit_codes_to_mesh(model: PartsSdf, verts: Any, faces: Any, config: FitConfig | None = None, *,
                      n_surface: int = 20000, n_near: int = 5000, n_uniform: int = 5000, seed: int = 0,
                      **kwargs: Any) -> tuple[Codes, list[float]]:
    """:func:`fit_codes` on SDF samples of a mesh (mm) drawn by :func:`mesh_sdf_samples` in the
    model's ball."""
    center = model.center.double().cpu().numpy()
    s = mesh_sdf_samples(np.asarray(verts), np.asarray(faces), n_surface, n_near, n_uniform, center=center,
                         radius=float(model.scale), seed=seed)
    return fit_codes(model, s["points"], s["sdf"], s["normals"], s["surface"], config, seed=seed, **kwargs)


def save_codes(path: str | os.PathLike, codes: Codes, names: Sequence[str] | None = None) -> Path:
    """Write codes (rows = faces) as safetensors; face names in the metadata."""
    from safetensors.torch import save_file

    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous().float() for k, v in codes.tensors().items()}
    meta = {"format": "facefactor-codes", "names": json.dumps(list(names) if names is not None else [])}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)
    return path


def load_codes(path: str | os.PathLike) -> tuple[Codes, list[str]]:
    """Codes and face names written by :func:`save_codes`."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"codes file {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as err:  # safetensors raises its own error types
        raise ValueError(f"{path}: not a safetensors codes file ({err})") from None
    names = json.loads(meta.get("names", "[]"))
    return Codes.from_tensors(tensors), list(names)
