"""Deformation transfer between meshes of one topology (per-vertex gradients, Sumner & Popovic
2004 in the vertex-gradient form of Gao et al.).

The deformation that takes a source neutral to a source expression is measured as per-vertex
deformation gradients ``T_i`` (:class:`~facefactor.geometry.deformation.DeformationGradients`
on the source neutral); the target expression is the mesh whose gradients relative to the
target neutral best match them, a least-squares solve on the target's reference
(:class:`~facefactor.geometry.dr.PoissonSolver`, factorised once per target). So the same
expression moves each face in a way that depends on that face's shape.

Translation: the result's centroid is the target's plus the source's centroid displacement
(``mean(src_deformed) - mean(src_neutral)``). Geometry is float64 (float32 accepted).
"""

from __future__ import annotations

import numpy as np

from ._checks import check_vertices
from .deformation import DeformationGradients
from .dr import PoissonSolver

__all__ = ["DeformationTransfer", "deformation_transfer"]


class DeformationTransfer:
    """Transfer source deformations onto one target neutral, with the target factorised once.

    Args:
        tgt_neutral: (V, 3) float target neutral mesh.
        faces: (F, 3) int, shared by source and target.
        weights: edge weight kind (see :data:`~facefactor.geometry.deformation.WEIGHT_KINDS`).
        normal_weight: normal term weight of the gradients.
        method: ``"consistent"`` or ``"gao"`` solve (see :class:`PoissonSolver`).
        gao_weight: regularising weight for ``"consistent"``.

    Example::

        dt = DeformationTransfer(identity_neutral, faces)
        smile = dt(src_neutral, src_smile)      # (V, 3)
    """

    def __init__(self, tgt_neutral, faces, *, weights: str = "cotangent_clamped",
                 normal_weight: float = 1.0, method: str = "consistent", gao_weight: float = 1.0):
        self._opts = dict(weights=weights, normal_weight=normal_weight)
        tgt_grads = DeformationGradients(tgt_neutral, faces, **self._opts)
        self.tgt_neutral = tgt_grads.ref_verts
        self.faces = tgt_grads.faces
        self.num_vertices = tgt_grads.num_vertices
        self.solver = PoissonSolver(self.tgt_neutral, self.faces, weights=weights, method=method,
                                    gao_weight=gao_weight, gradients=tgt_grads)
        self._src: DeformationGradients | None = None

    def source_operator(self, src_neutral) -> DeformationGradients:
        """The source's gradient operator (cached: rebuilt only when ``src_neutral`` changes)."""
        src = check_vertices(src_neutral, name="src_neutral")
        if src.shape != (self.num_vertices, 3):
            raise ValueError(
                f"expected src_neutral of shape ({self.num_vertices}, 3), got {src.shape}")
        if self._src is None or not np.array_equal(self._src.ref_verts, src):
            self._src = DeformationGradients(src, self.faces, **self._opts)
        return self._src

    def __call__(self, src_neutral, src_deformed) -> np.ndarray:
        """Transfer ``src_neutral -> src_deformed`` onto the target.

        Args:
            src_neutral: (V, 3) float.
            src_deformed: (V, 3) or (B, V, 3) float.

        Returns:
            (V, 3) or (B, V, 3) float64 target expression(s).
        """
        op = self.source_operator(src_neutral)
        v, single = op._check(src_deformed)
        comps = op.components(v)
        shift = v.mean(axis=1) - op.ref_verts.mean(axis=0)  # (B, 3)
        out = self.solver.solve_components(comps, v.shape[0], self.tgt_neutral.mean(axis=0) + shift)
        return out[0] if single else out


def deformation_transfer(src_neutral, src_deformed, tgt_neutral, faces, **kwargs) -> np.ndarray:
    """Apply the deformation ``src_neutral -> src_deformed`` to ``tgt_neutral``.

    Builds a :class:`DeformationTransfer` (reuse one for many expressions on one target).

    Args:
        src_neutral: (V, 3) float.
        src_deformed: (V, 3) or (B, V, 3) float.
        tgt_neutral: (V, 3) float.
        faces: (F, 3) int shared topology.
        **kwargs: options of :class:`DeformationTransfer`.

    Returns:
        (V, 3) or (B, V, 3) float64.
    """
    return DeformationTransfer(tgt_neutral, faces, **kwargs)(src_neutral, src_deformed)
