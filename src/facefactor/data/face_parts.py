"""Facial parts on a template: nose, eyes, mouth and the rest, from landmarks and geodesics.

A vertex belongs to a part when its geodesic distance (Dijkstra over mesh edges, edge lengths in
mm) to that part's landmark set is below the part's radius; where parts overlap the nearest wins;
everything else is "rest". The landmark sets are those of the Multi-PIE 68-point layout:
nose 27-35, eyes 36-47 (both eyes; brows stay in "rest"), mouth 48-67. The radii are fractions of
the face's inter-ocular distance d (outer eye corners 36-45, about 89 mm on the ICT face):
nose 0.22 d, eyes 0.20 d, mouth 0.16 d (about 20, 18 and 14 mm on the ICT face), so parts scale
with the face and the decimated templates keep the same parts.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

__all__ = ["PART_NAMES", "PART_LANDMARKS", "part_labels"]

PART_NAMES = ("rest", "nose", "eyes", "mouth")
PART_LANDMARKS = {
    "nose": tuple(range(27, 36)),
    "eyes": tuple(range(36, 48)),
    "mouth": tuple(range(48, 68)),
}
_RADIUS = {"nose": 0.22, "eyes": 0.2, "mouth": 0.16}


def part_labels(verts: np.ndarray, faces: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Per-vertex part labels (V,) int16, indices into ``PART_NAMES``.

    Args:
        verts: (V, 3) float, the template (mm).
        faces: (F, 3) int triangles.
        landmarks: (68,) int vertex indices in Multi-PIE order.
    """
    from facefactor.geometry.topology import edges

    verts = np.asarray(verts, dtype=np.float64)
    landmarks = np.asarray(landmarks, dtype=np.int64)
    if landmarks.shape != (68,):
        raise ValueError(f"part labels need 68 landmarks, got shape {landmarks.shape}")
    V = verts.shape[0]
    e = edges(faces)
    length = np.linalg.norm(verts[e[0]] - verts[e[1]], axis=1)
    graph = sp.coo_matrix((length, (e[0], e[1])), shape=(V, V)).tocsr()
    iod = float(np.linalg.norm(verts[landmarks[36]] - verts[landmarks[45]]))
    labels = np.zeros(V, dtype=np.int16)
    best = np.full(V, np.inf)
    for part, ids in PART_LANDMARKS.items():
        dist = dijkstra(graph, directed=False, indices=landmarks[list(ids)], min_only=True)
        take = (dist < _RADIUS[part] * iod) & (dist < best)
        labels[take] = PART_NAMES.index(part)
        best = np.where(take, dist, best)
    return labels
