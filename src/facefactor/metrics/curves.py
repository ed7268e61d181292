"""Error curves: CoMA-style cumulative vertex error, and compactness / generalisation / specificity.

* **Cumulative error curve** (Ranjan et al. 2018, CoMA, Fig. 7): for each threshold x, the share
  of vertices (over all meshes) whose Euclidean error is at most x mm.
* **Compactness, generalisation, specificity** over the number of components L of a linear
  model: the classic 3DMM evaluation (Styner et al. 2003; used by Booth et al.'s LSFM, and by the
  compactness study of Tewari et al. 2021, supplement Tab. 7, which reports the fitting error with
  the first 5, 10, 20, 40 and all basis vectors). For an L-component model:

  - compactness C(L): the share of training variance the model keeps,
    ``1 - sum_n ||x_n - r_L(x_n)||^2 / sum_n ||x_n - mean||^2`` over training meshes; for PCA
    this is ``sum_{i<=L} lambda_i / sum_i lambda_i`` (the cumulative explained variance);
  - generalisation G(L): mean E_avd between *held-out test* meshes and their reconstruction
    ``r_L`` by the model (the classic version is leave-one-out over the training set; we use
    the test split, as the rest of the protocol does);
  - specificity S(L): mean over ``n_samples`` random model samples of the E_avd to the nearest
    training mesh (:func:`facefactor.metrics.generation.specificity`).

  :func:`pca_curves` fits PCA itself (one SVD, reused for every L; reconstruction is the
  orthogonal projection; samples draw each coefficient from N(0, lambda_i)).
  :func:`model_curves` takes any ``fit(L)`` returning an object with ``reconstruct(verts)`` and
  ``sample(n, rng)``, for other linear models (e.g. identity + expression, bilinear).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from facefactor.metrics._common import as_vertex_batch, check_finite, positive_int, rng_from, to_numpy
from facefactor.metrics.generation import specificity

__all__ = [
    "cumulative_error_curve",
    "PCABasis",
    "fit_pca",
    "ModelCurves",
    "LinearModelFit",
    "pca_curves",
    "model_curves",
]


def cumulative_error_curve(errors: Any, thresholds: Any) -> np.ndarray:
    """Share of errors at most each threshold (CoMA's "% of vertices within x mm").

    Args:
        errors: any-shape float per-vertex errors (e.g. (B, V) from ``per_vertex_error``),
            flattened.
        thresholds: (T,) float, mm.

    Returns:
        (T,) float64 in [0, 1], non-decreasing in the threshold.

    Raises:
        ValueError: no errors, negative or non-finite values.
    """
    e = to_numpy(errors, "errors").ravel()
    t = np.atleast_1d(to_numpy(thresholds, "thresholds"))
    if e.size == 0:
        raise ValueError("errors: expected at least one value")
    if t.ndim != 1:
        raise ValueError(f"thresholds: expected shape (T,), got {tuple(t.shape)}")
    check_finite(e, "errors")
    check_finite(t, "thresholds")
    if np.any(e < 0):
        raise ValueError("errors: expected non-negative distances")
    s = np.sort(e)
    return np.searchsorted(s, t, side="right") / e.size


@dataclass(frozen=True)
class PCABasis:
    """A PCA model of meshes of one topology.

    Attributes:
        mean: (V, 3) float64 mean mesh.
        components: (K, V, 3) float64 principal directions, orthonormal as flat 3V vectors,
            by decreasing variance.
        variances: (K,) float64 variance along each component (sample variance, N - 1).
        total_variance: float, the sum of all variances (of every component, kept or not).
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    total_variance: float

    def coefficients(self, verts: Any, n_components: int | None = None) -> np.ndarray:
        """(B, L) least-squares (orthogonal projection) coefficients of meshes (B, V, 3)."""
        x, _ = as_vertex_batch(verts, "verts")
        c = self._basis(n_components)
        return (x - self.mean).reshape(x.shape[0], -1) @ c.T

    def reconstruct(self, verts: Any, n_components: int | None = None) -> np.ndarray:
        """(B, V, 3) projection of meshes onto the first ``n_components`` components."""
        x, _ = as_vertex_batch(verts, "verts")
        c = self._basis(n_components)
        z = (x - self.mean).reshape(x.shape[0], -1) @ c.T
        return self.mean + (z @ c).reshape(x.shape)

    def sample(self, n: int, n_components: int | None = None, *, seed: Any = None) -> np.ndarray:
        """(n, V, 3) meshes with coefficient i drawn from N(0, variances[i])."""
        c = self._basis(n_components)
        rng = rng_from(seed)
        z = rng.standard_normal((positive_int(n, "n"), c.shape[0])) * np.sqrt(self.variances[:c.shape[0]])
        return self.mean + (z @ c).reshape(-1, *self.mean.shape)

    def _basis(self, n_components: int | None) -> np.ndarray:
        k = self.components.shape[0]
        if n_components is None:
            n_components = k
        if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or \
                not 0 <= n_components <= k:
            raise ValueError(f"n_components: expected an integer in [0, {k}], got {n_components!r}")
        return self.components[:n_components].reshape(n_components, self.mean.size)


def fit_pca(train: Any, n_components: int | None = None) -> PCABasis:
    """PCA of meshes by the SVD of the centred (N, 3V) data matrix.

    Args:
        train: (N, V, 3) float, N >= 2.
        n_components: components kept (default: all non-trivial, min(N - 1, 3V)).

    Returns:
        PCABasis.
    """
    x, batched = as_vertex_batch(train, "train")
    if not batched or x.shape[0] < 2:
        raise ValueError(f"train: expected shape (N, V, 3) with N >= 2, got {tuple(x.shape)}")
    n = x.shape[0]
    mean = x.mean(axis=0)
    xc = (x - mean).reshape(n, -1)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    var = s**2 / (n - 1)
    kmax = min(n - 1, xc.shape[1])
    if n_components is None:
        n_components = kmax
    n_components = positive_int(n_components, "n_components", minimum=0)
    if n_components > kmax:
        raise ValueError(f"n_components: at most {kmax} for {n} meshes of {x.shape[1]} vertices, "
                         f"got {n_components}")
    return PCABasis(mean=mean, components=vt[:n_components].reshape(n_components, *mean.shape),
                    variances=var[:n_components].copy(), total_variance=float(var.sum()))


@dataclass(frozen=True)
class ModelCurves:
    """Compactness, generalisation and specificity over the number of components.

    Attributes:
        components: (K,) int64 numbers of components L.
        compactness: (K,) float64 share of training variance kept, in [0, 1].
        generalisation: (K,) float64 mean E_avd on the test meshes (mm).
        generalisation_median: (K,) float64 median of the same (mm).
        specificity: (K,) float64 mean E_avd of model samples to the nearest training mesh (mm).
    """

    components: np.ndarray
    compactness: np.ndarray
    generalisation: np.ndarray
    generalisation_median: np.ndarray
    specificity: np.ndarray

    def as_dict(self) -> dict[str, list]:
        return {k: getattr(self, k).tolist() for k in
                ("components", "compactness", "generalisation", "generalisation_median", "specificity")}


class LinearModelFit(Protocol):
    """What ``model_curves``' ``fit(L)`` returns: an L-component model fitted to the training data."""

    def reconstruct(self, verts: np.ndarray) -> np.ndarray:
        """(B, V, 3) -> (B, V, 3): the model's best fit of each mesh."""

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, V, 3) random meshes from the model's distribution."""


def _components(components: Sequence[int]) -> np.ndarray:
    c = np.atleast_1d(np.asarray(components))
    if c.ndim != 1 or c.size == 0 or not np.issubdtype(c.dtype, np.integer) or np.any(c < 0):
        raise ValueError(f"components: expected a non-empty list of integers >= 0, got {components!r}")
    return c.astype(np.int64)


def _avd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=-1).mean(axis=-1)


def _curve_inputs(components: Sequence[int], train: Any, test: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    comps = _components(components)
    x, _ = as_vertex_batch(train, "train")
    y, _ = as_vertex_batch(test, "test")
    return comps, x, y


def pca_curves(train: Any, test: Any, components: Sequence[int], *, n_samples: int = 1000,
               seed: Any = 0, candidates: int | None = 32) -> ModelCurves:
    """Compactness, generalisation and specificity of PCA models with L = each of ``components``.

    Args:
        train: (N, V, 3) float training meshes.
        test: (M, V, 3) float held-out meshes.
        components: numbers of components, each <= min(N - 1, 3V).
        n_samples: model samples per L for specificity.
        seed: None, an int or a numpy Generator.
        candidates: see :func:`facefactor.metrics.generation.specificity`.

    Returns:
        ModelCurves.
    """
    comps, x, y = _curve_inputs(components, train, test)
    basis = fit_pca(x, int(comps.max()) if comps.size else None)
    rng = rng_from(seed)
    comp, gen, gmed, spec = [], [], [], []
    cum = np.concatenate([[0.0], np.cumsum(basis.variances)])
    for L in comps:
        comp.append(cum[L] / basis.total_variance if basis.total_variance > 0 else 1.0)
        e = _avd(basis.reconstruct(y, int(L)), y)
        gen.append(e.mean())
        gmed.append(np.median(e))
        s = basis.sample(positive_int(n_samples, "n_samples"), int(L), seed=rng)
        spec.append(specificity(s, x, candidates=candidates).value)
    return ModelCurves(comps, np.asarray(comp), np.asarray(gen), np.asarray(gmed), np.asarray(spec))


def model_curves(fit: Callable[[int], LinearModelFit], components: Sequence[int], train: Any,
                 test: Any, *, n_samples: int = 1000, seed: Any = 0,
                 candidates: int | None = 32) -> ModelCurves:
    """Compactness, generalisation and specificity of any model family indexed by its size L.

    ``fit(L)`` fits an L-component model to ``train`` (the caller's closure) and returns an
    object with ``reconstruct(verts (B, V, 3)) -> (B, V, 3)`` and ``sample(n, rng) -> (n, V, 3)``.
    Compactness is ``1 - sum ||x - reconstruct(x)||^2 / sum ||x - mean||^2`` over ``train``
    (the module docstring explains why this equals PCA's explained-variance ratio).

    Args:
        fit: callable L -> LinearModelFit.
        components: the sizes L to evaluate.
        train: (N, V, 3) float training meshes (compactness and specificity).
        test: (M, V, 3) float held-out meshes (generalisation).
        n_samples, candidates: as :func:`pca_curves`; seed: also passed on as ``rng`` to ``sample``.

    Returns:
        ModelCurves.
    """
    comps, x, y = _curve_inputs(components, train, test)
    n_samples = positive_int(n_samples, "n_samples")
    rng = rng_from(seed)
    total = float(((x - x.mean(axis=0)) ** 2).sum())
    comp, gen, gmed, spec = [], [], [], []
    for L in comps:
        model = fit(int(L))
        rx = to_numpy(model.reconstruct(x), "reconstruct(train)")
        if rx.shape != x.shape:
            raise ValueError(f"fit({int(L)}).reconstruct: expected shape {x.shape}, got {rx.shape}")
        comp.append(1.0 - float(((x - rx) ** 2).sum()) / total if total > 0 else 1.0)
        ry = to_numpy(model.reconstruct(y), "reconstruct(test)")
        if ry.shape != y.shape:
            raise ValueError(f"fit({int(L)}).reconstruct: expected shape {y.shape}, got {ry.shape}")
        e = _avd(ry, y)
        gen.append(e.mean())
        gmed.append(np.median(e))
        s = to_numpy(model.sample(n_samples, rng), "sample")
        spec.append(specificity(s, x, candidates=candidates).value)
    return ModelCurves(comps, np.asarray(comp), np.asarray(gen), np.asarray(gmed), np.asarray(spec))
