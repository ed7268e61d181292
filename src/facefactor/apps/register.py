"""Registering a raw scan to a template topology: alignment, optional model fit, non-rigid ICP.

:func:`register_scan` brings a scan in any topology (a mesh or a point cloud) into the template's
topology, the step that lets scans from any scanner become a dataset store (Amberg et al. 2007,
the registration used to build the BFM and LSFM):

1. the template is aligned to the scan: with a model, :func:`facefactor.apps.fit.fit` (the
   model's mean face aligned, then the codes fitted: a model-based initialisation); without one,
   the template (e.g. a store's mean face) by :func:`facefactor.apps.fit.align_scan`;
2. :func:`facefactor.geometry.nonrigid.nonrigid_icp` deforms it onto the scan under the
   stiffness schedule, with the landmark term where landmarks are given.

Template vertices without an accepted correspondence at the end (holes, parts the scan does not
show) are reported in ``RegistrationResult.matched``; their positions come from the stiffness term
and, after a model fit, from the fit (``hold_unmatched``), not from the scan.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from facefactor.apps.fit import FitResult, align_scan, as_scan, fit
from facefactor.geometry.nonrigid import DEFAULT_STIFFNESS, nonrigid_icp
from facefactor.models.base import FaceModel

__all__ = ["RegistrationResult", "register_scan"]


@dataclass
class RegistrationResult:
    """Output of :func:`register_scan`.

    Attributes:
        vertices: (V, 3) float64 the registered face in the template topology, scan frame and units.
        matched: (V,) bool vertices matched to the scan at the end.
        distances: (V,) float64 distance of each vertex to the scan, scan units.
        initial: (V, 3) the aligned (or model-fitted) template the non-rigid ICP started from.
        fit: the model fit, if a model was given.
        seconds: wall time.
    """

    vertices: np.ndarray
    matched: np.ndarray
    distances: np.ndarray
    initial: np.ndarray
    fit: FitResult | None
    seconds: float

    def summary(self) -> dict[str, Any]:
        d = self.distances[self.matched]
        return {"vertices": int(self.vertices.shape[0]), "matched": int(self.matched.sum()),
                "unmatched": int((~self.matched).sum()),
                "matched_fraction": float(self.matched.mean()),
                "mean_distance_matched": float(d.mean()) if d.size else None,
                "model_init": self.fit is not None, "seconds": self.seconds}


def register_scan(scan: Any, template: Any, faces: Any, *, model: FaceModel | None = None,
                  landmarks: Any = None, landmark_indices: Any = None, units: float | None = None,
                  stiffness: Sequence[float] = DEFAULT_STIFFNESS, max_distance: float = 10.0,
                  max_iters: int = 4, fit_options: dict[str, Any] | None = None,
                  **nicp_options: Any) -> RegistrationResult:
    """Register ``scan`` to the template topology (see the module docstring).

    Args:
        scan: a Scan, a Mesh or (P, 3) points, in the scan's own frame and units.
        template: (V, 3) template vertices in mm (e.g. ``Store.mean_face()``); ignored for the shape
            when ``model`` is given (its fit is the start), but its topology must be the model's.
        faces: (F, 3) template triangles.
        model: a FaceModel in the template's topology for the model-based start, or None.
        landmarks: (L, 3) scan landmarks (NaN rows missing) or None.
        landmark_indices: (L,) template vertex indices of the landmarks.
        units: mm per scan unit when known.
        stiffness: the non-rigid ICP's schedule.
        max_distance: correspondence rejection distance in mm.
        max_iters: correspondence updates per stiffness stage.
        fit_options: FitConfig overrides for the model fit.
        nicp_options: more :func:`nonrigid_icp` options (gamma, max_angle, landmark_weight, ...).

    Returns:
        RegistrationResult.
    """
    t0 = time.perf_counter()
    sc = as_scan(scan)
    tmpl = np.asarray(template, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fitted = None
    if model is not None:
        fitted = fit(model, sc, landmarks=landmarks, landmark_indices=landmark_indices, units=units,
                     **(fit_options or {}))
        start = fitted.vertices
        scale = 1.0 / fitted.scale  # scan units -> mm
    else:
        rng = np.random.default_rng(0)
        sub = sc.points[rng.permutation(sc.points.shape[0])[:1500]]
        s, r, t, _, _ = align_scan(sub, tmpl, f, landmarks=landmarks, landmark_indices=landmark_indices,
                                   units=units)
        start = (tmpl - t) @ r / s  # template -> scan frame
        scale = s
    lm_targets = None
    lm_idx = None
    if landmarks is not None:
        lm_targets = np.asarray(landmarks, dtype=np.float64)
        lm_idx = np.asarray(landmark_indices, dtype=np.int64)
    # A model fit is the best guess where the scan says nothing: vertices without a match are held
    # at it (weight 1, as a matched vertex) instead of being dragged by the stiffness term alone.
    nicp_options.setdefault("hold_unmatched", 1.0 if fitted is not None else 0.0)
    res = nonrigid_icp(start, f, sc.points, sc.faces, stiffness=stiffness, landmarks=lm_idx,
                       landmark_targets=lm_targets, max_distance=max_distance / scale,
                       max_iters=max_iters, **nicp_options)
    return RegistrationResult(res.vertices, res.matched, res.distances, start, fitted,
                              time.perf_counter() - t0)
