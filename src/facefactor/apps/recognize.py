"""Face recognition from identity codes: rank-1 identification by cosine similarity (Gu 2024, §3.2.7).

Each probe is identified as the gallery identity whose identity code is most similar (cosine) to
the probe's; rank-1 accuracy is the share of probes identified correctly
(facefactor.metrics.rank1_identification does the arithmetic).

Gallery and probes are dataset stores or folders of mesh files (facefactor.apps.inputs.face_set):

- a store gallery holds one face per identity, its first neutral sample (``is_neutral``);
  identities without a neutral are not in the gallery;
- a store probe set holds every sample of the store that is not in the gallery (so with the same
  store for both, the probes are the expressive samples, Gu's protocol), or every sample of a
  different store;
- a folder gives one face per mesh file, its identity from ``labels.csv`` or the file's place
  (``DIR/<identity>/...`` or ``DIR/<identity>_<anything>.obj``, facefactor.apps.inputs.folder_identity);
  a folder gallery must hold exactly one file per identity.

Probes whose identity is not in the gallery cannot be right or wrong: they are left out of the
accuracy and listed in ``Recognition.skipped``. Needs the "disentangle" capability.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facefactor.apps.inputs import FaceSet, face_set
from facefactor.data.tables import neutral_table
from facefactor.models.base import FaceModel

__all__ = ["ProbeResult", "Recognition", "gallery_set", "probe_set", "recognize", "RECOGNIZE_SCHEMA"]

RECOGNIZE_SCHEMA = "facefactor.recognize/1"


@dataclass(frozen=True)
class ProbeResult:
    """One probe's identification.

    Attributes:
        name: the probe (``STORE#index`` or its path relative to the folder).
        identity: its true identity.
        predicted: the identity of its most similar gallery face.
        correct: predicted == identity.
        similarity: cosine similarity to the predicted gallery face.
        true_similarity: cosine similarity to its own identity's gallery face.
        rank: 1 + the number of gallery faces more similar than its own identity's.
    """

    name: str
    identity: str
    predicted: str
    correct: bool
    similarity: float
    true_similarity: float
    rank: int


@dataclass
class Recognition:
    """Rank-1 identification of a probe set against a gallery.

    Attributes:
        accuracy: share of the (not skipped) probes identified correctly, in [0, 1].
        gallery_names, gallery_identity: the gallery faces and their identities (G,).
        probes: per-probe results, in probe order.
        skipped: names of the probes whose identity is not in the gallery.
        similarity: (P, G) cosine similarities of the scored probes to the gallery.
    """

    accuracy: float
    gallery_names: list[str]
    gallery_identity: list[str]
    probes: list[ProbeResult]
    skipped: list[str] = field(default_factory=list)
    similarity: np.ndarray | None = None

    @property
    def n_correct(self) -> int:
        return sum(p.correct for p in self.probes)

    def to_json(self, **header: Any) -> dict[str, Any]:
        """A JSON-able dict (schema ``facefactor.recognize/1``); ``header`` entries go first."""
        return {"schema": RECOGNIZE_SCHEMA, **header, "rank1_accuracy": self.accuracy,
                "n_probes": len(self.probes), "n_correct": self.n_correct,
                "n_gallery": len(self.gallery_names), "n_skipped": len(self.skipped),
                "gallery": [{"name": n, "identity": i} for n, i in zip(self.gallery_names, self.gallery_identity)],
                "probes": [asdict(p) for p in self.probes], "skipped": list(self.skipped)}


def gallery_set(source: str | os.PathLike, model: FaceModel | None = None) -> FaceSet:
    """The gallery faces of a store (first neutral per identity) or folder (one file per identity).

    Raises:
        ValueError: a store without neutral samples; a folder with two files of one identity.
    """
    faces = face_set(source, model)
    if faces.is_store:
        gallery = neutral_table(faces.identity, faces.is_neutral).gallery()
        if gallery.size == 0:
            raise ValueError(f"gallery store {source}: no neutral samples (is_neutral); a store gallery "
                             "holds each identity's neutral")
        return faces.subset(gallery)
    uniq, inverse, counts = np.unique(faces.identity, return_inverse=True, return_counts=True)
    if (counts > 1).any():
        k = int(np.flatnonzero(counts > 1)[0])
        files = ", ".join(faces.names[inverse == k][:4])
        raise ValueError(f"gallery folder {source}: identity {str(uniq[k])!r} has {int(counts[k])} meshes ({files}); "
                         "a gallery holds one mesh per identity")
    return faces


def probe_set(source: str | os.PathLike, gallery: FaceSet, model: FaceModel | None = None) -> FaceSet:
    """The probe faces: every face of ``source`` except the gallery's own (see the module docstring)."""
    faces = face_set(source, model)
    if faces.is_store and gallery.is_store and Path(source).resolve() == gallery.source.resolve():
        keep = ~np.isin(faces.indices, gallery.indices)
        faces = faces.subset(np.flatnonzero(keep))
    elif not faces.is_store and not gallery.is_store and Path(source).resolve() == gallery.source.resolve():
        raise ValueError(f"gallery and probe are the same folder {source}: every probe would match itself")
    if len(faces) == 0:
        raise ValueError(f"probe set {source}: no probes (every sample is in the gallery)")
    return faces


def recognize(model: FaceModel, gallery: str | os.PathLike | FaceSet,
              probe: str | os.PathLike | FaceSet) -> Recognition:
    """Identify every probe against the gallery by the cosine similarity of identity codes.

    Args:
        model: a model with the "disentangle" capability.
        gallery: a store, a folder, or a FaceSet from :func:`gallery_set`.
        probe: a store, a folder, or a FaceSet from :func:`probe_set`.

    Raises:
        CapabilityError: the model has no identity code.
        ValueError: see :func:`gallery_set` / :func:`probe_set`; no probe of a gallery identity.
    """
    from facefactor.metrics.recognition import rank1_identification

    model.require("disentangle")
    g = gallery if isinstance(gallery, FaceSet) else gallery_set(gallery, model)
    p = probe if isinstance(probe, FaceSet) else probe_set(probe, g, model)
    known = np.isin(p.identity, g.identity)
    skipped = [str(n) for n in p.names[~known]]
    if not known.any():
        raise ValueError(f"no probe has an identity of the gallery ({len(g)} gallery identities, e.g. "
                         f"{str(g.identity[0])!r}; probe identities e.g. {str(p.identity[0])!r})")
    p = p.subset(np.flatnonzero(known))
    g_codes = g.encode(model).identity.double().cpu().numpy()
    p_codes = p.encode(model).identity.double().cpu().numpy()
    res = rank1_identification(g_codes, g.identity, p_codes, p.identity)
    sim = res.similarity
    col = {ident: j for j, ident in enumerate(g.identity)}
    true_col = np.array([col[i] for i in p.identity])
    true_sim = sim[np.arange(len(p)), true_col]
    ranks = 1 + (sim > true_sim[:, None]).sum(axis=1)
    best = sim.max(axis=1)
    results = [ProbeResult(str(p.names[k]), str(p.identity[k]), str(res.predicted[k]), bool(res.correct[k]),
                           float(best[k]), float(true_sim[k]), int(ranks[k])) for k in range(len(p))]
    return Recognition(res.accuracy, [str(n) for n in g.names], [str(i) for i in g.identity], results,
                       skipped, sim)
