"""Spiral vertex sequences of a triangle mesh, the neighbourhoods of spiral convolutions.

SpiralNet++ (Gong et al. 2019, §3) orders each vertex's neighbourhood as a spiral: the vertex,
then its one-ring in the mesh's orientation, then the next ring continuing the same way, up to
a fixed length. On a fixed topology the order is computed once, so a spiral convolution is one
gather and one linear layer (:class:`facefactor.nn.SpiralConv`).

The rule used here, for a consistently oriented mesh (every face counter-clockwise seen from
outside):

* ring 0 is the vertex ``v``; ring 1 is its one-ring walked counter-clockwise, starting at the
  neighbour of lowest index (at a boundary vertex, at the neighbour where the fan starts, so the
  walk covers the whole fan);
* ring ``r + 1`` collects, for each vertex ``u`` of ring ``r`` in order, the neighbours of ``u``
  not yet in the spiral, walked counter-clockwise around ``u`` starting after the last vertex of
  an inner ring met in ``u``'s fan, so that each ring continues the direction of the one inside
  it;
* the sequence is cut at ``length`` entries; where a neighbourhood is exhausted first (small or
  open meshes), the rest is padded with ``-1``, which the layer reads as zero features.

``dilation`` takes every ``dilation``-th entry after the centre (SpiralNet++'s dilated spirals).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .topology import check_faces

__all__ = ["spiral_sequences", "one_ring_fans"]


def one_ring_fans(faces: Any, num_vertices: int | None = None, *, strict: bool = True) -> list[np.ndarray]:
    """Each vertex's neighbours in counter-clockwise order around it.

    Args:
        faces: (F, 3) int triangles, consistently oriented.
        num_vertices: V (default ``faces.max() + 1``).
        strict: raise for a vertex whose faces do not form a single consistently oriented fan.
            With ``strict=False`` such a vertex (decimated meshes have a few at their coarsest
            levels) gets its fans one after another: each walked counter-clockwise as far as it
            goes, the next starting at the lowest-index neighbour not yet reached.

    Returns:
        V arrays of neighbour indices. An interior vertex's fan is a cycle (its first entry is the
        neighbour of lowest index); a boundary vertex's fan runs from one boundary neighbour to the
        other. An isolated vertex has an empty fan.

    Raises:
        ValueError: for bad faces, or (``strict``) a vertex whose faces do not form a single fan
            (a non-manifold vertex, or faces of inconsistent orientation).
    """
    f = check_faces(faces, num_vertices)
    n = int(f.max()) + 1 if num_vertices is None else int(num_vertices)
    # for the corner v of a face (v, a, b) in counter-clockwise order, a -> b is the step around v
    centre = f.reshape(-1)
    nxt = np.roll(f, -1, axis=1).reshape(-1)
    after = np.roll(f, -2, axis=1).reshape(-1)
    order = np.argsort(centre, kind="stable")
    starts = np.searchsorted(centre[order], np.arange(n + 1))
    fans: list[np.ndarray] = []
    for v in range(n):
        corners = order[starts[v]:starts[v + 1]]
        if corners.size == 0:
            fans.append(np.zeros(0, dtype=np.int64))
            continue
        step: dict[int, int] = {}
        for a, b in zip(nxt[corners].tolist(), after[corners].tolist()):
            step.setdefault(a, b)
        if strict and len(step) != corners.size:
            raise ValueError(f"faces: vertex {v} has two faces with the same counter-clockwise edge "
                             "(inconsistent orientation or a non-manifold vertex)")
        targets = set(step.values())
        open_starts = sorted(u for u in step if u not in targets)
        if strict and len(open_starts) > 1:
            raise ValueError(f"faces: the faces around vertex {v} form {len(open_starts)} separate fans "
                             "(a non-manifold vertex)")
        neighbours = set(step) | targets
        fan: list[int] = []
        reached: set[int] = set()
        while len(reached) < len(neighbours):
            pending = [u for u in open_starts if u not in reached]
            u = pending[0] if pending else min(neighbours - reached)
            while u not in reached:
                fan.append(u)
                reached.add(u)
                if u not in step:
                    break
                u = step[u]
            if strict and len(reached) < len(neighbours):
                raise ValueError(f"faces: the faces around vertex {v} do not form a single fan "
                                 "(a non-manifold vertex)")
        fans.append(np.asarray(fan, dtype=np.int64))
    return fans


def spiral_sequences(faces: Any, length: int, num_vertices: int | None = None, *,
                     dilation: int = 1, strict: bool = True) -> np.ndarray:
    """The spiral of every vertex, as a (V, length) index table.

    Args:
        faces: (F, 3) int triangles, consistently oriented.
        length: S, entries per spiral including the centre (SpiralNet++ uses 9 on CoMA's meshes).
        num_vertices: V (default ``faces.max() + 1``).
        dilation: take every ``dilation``-th entry after the centre (1 = no dilation).
        strict: refuse non-manifold vertices (see :func:`one_ring_fans`); ``False`` orders them
            fan by fan.

    Returns:
        (V, S) int64: row ``v`` starts with ``v``; ``-1`` pads spirals that run out of vertices.

    Raises:
        ValueError: for ``length < 1``, ``dilation < 1`` or (``strict``) faces that are not a
            consistently oriented manifold.
    """
    if length < 1:
        raise ValueError(f"length: expected >= 1, got {length}")
    if dilation < 1:
        raise ValueError(f"dilation: expected >= 1, got {dilation}")
    fans = one_ring_fans(faces, num_vertices, strict=strict)
    n = len(fans)
    need = 1 + (length - 1) * dilation
    out = np.full((n, length), -1, dtype=np.int64)
    for v in range(n):
        seq = _spiral(fans, v, need)
        seq = [seq[0]] + seq[1::dilation] if dilation > 1 else seq
        seq = seq[:length]
        out[v, : len(seq)] = seq
    return out


def _spiral(fans: list[np.ndarray], v: int, need: int) -> list[int]:
    """The first ``need`` vertices of ``v``'s spiral (fewer when its component runs out)."""
    seq = [v]
    seen = {v}
    ring = [int(u) for u in fans[v]]
    for u in ring:
        seen.add(u)
    seq.extend(ring)
    while len(seq) < need and ring:
        inner = set(seq)
        new_ring: list[int] = []
        for u in ring:
            fan = fans[u].tolist()
            if not fan:
                continue
            # continue counter-clockwise from where the arc of inner vertices in u's fan ends
            m = len(fan)
            ends = [i for i in range(m) if fan[i] in inner and fan[(i + 1) % m] not in inner]
            start = ends[0] + 1 if ends else 0
            for w in fan[start:] + fan[:start]:
                if w not in seen:
                    seen.add(w)
                    new_ring.append(w)
        seq.extend(new_ring)
        ring = new_ring
    return seq[:need]
