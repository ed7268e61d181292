"""Fitting a face model to a raw scan or point cloud (Tewari et al. 2021, supplement §3.4).

The scan may be a mesh of any topology or a point cloud, noisy, with holes, partial, in its own
pose and units. :func:`fit` runs, for any model that decodes codes to vertices and has a prior:

1. **Similarity alignment** of the scan to the model's mean face (:func:`align_scan`): from 3D
   landmarks where given (Umeyama's closed form against the mean face's landmark vertices), else
   from a coarse start (centroids, spread, the scan's own orientation or a principal frame that
   fits clearly better under a short ICP).
2. **ICP** (:func:`facefactor.geometry.icp`, Tukey-weighted) to the mean face: rigid when landmarks
   or ``units`` fix the scale, a similarity otherwise.
3. **Optimisation** of the codes and of a pose refinement ``q = e^ls R (p' - c) + c + t`` of the
   scan points ``p'`` about their centroid ``c``. The codes are whitened by the model's prior,
   ``c = mu + F z`` with ``F F^T`` the prior covariance (the model's Gaussian prior buffers where
   it has them, else the moments of 1024 samples of ``model.sample``). The energy is

       E(z, pose) = mean_i rho(n_j(i) . (q_i - v_j(i))) + mean_k rho(n_k . (v_k - q_nn(k)))
                    + w_L mean_l |q_l - v_l|^2 / 2 + lambda |z|^2

   the robust two-sided point-to-plane distance between the scan and the decoded vertices ``v``:
   each scan point to its nearest vertex along that vertex's normal, each vertex to its nearest
   scan point (of all the scan's points) along the vertex normal, ``rho`` the Huber function
   (``huber`` mm); plus the landmarks where given and the prior (annealed from ``prior_anneal``
   times stronger, coarse to fine). Correspondences farther than the rejection radius (3 robust
   standard deviations of the scan-to-model distances, within ``[min_reject, max_reject]`` mm) are
   dropped, so outliers, holes and the parts a partial scan does not show do not pull.

   ``optimizer="gauss-newton"`` (default): iteratively reweighted Gauss-Newton with the
   correspondences refreshed every step; the decoder's Jacobian from central differences in one
   batched decode (exact for the linear models; computed once for a model with ``affine_decode``),
   or the model's own exact ``decode_jacobian(codes) -> {code name: (B, 3V, L)}`` where it has one
   (bilinear: ``C_r x_3 w_exp`` and ``C_r x_2 w_id``, two contractions of the core instead of
   ``2 L`` decodes); the pose's analytic. ``optimizer="adam"``: the
   optimiser of Tewari et al. (step 0.05, cosine-decayed to ``lr_final``), which needs hundreds of
   steps and in our tests stopped far short of the Gauss-Newton optimum (docs/benchmarks.md).
   The scale is refined only in the first ``scale_iters`` iterations and then fixed (Tewari et
   al. fix translation and scale after the first iteration); the rotation and, by default, the
   translation stay free.

An implicit model (parts-sdf: a signed distance field of its codes, no template topology) is
fitted by :func:`fit_implicit`: the same alignment against its prior-mean surface, then its codes
auto-decoded from the aligned scan points as SDF samples, and the fitted surface extracted by
marching cubes (a mesh of its own topology, ``FitResult.faces``).

Tangential sliding of the surface is invisible to a surface distance, so the per-vertex error to
a true registration can stay above the surface residual; landmarks reduce it.

Distances inside are in the model's millimetres; the fitted face is returned in the scan's frame
and units (``FitResult.vertices``), with per-point residuals in mm.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from facefactor.apps.inputs import model_device, model_dtype, model_faces
from facefactor.geometry import MeshProjector, icp, rigid_fit, sample_surface, similarity_fit
from facefactor.geometry import barycentric_interpolate, vertex_normals
from facefactor.io.scan import Scan
from facefactor.models.base import CapabilityError, Codes, FaceModel
from facefactor.models.refine import central_difference_jacobian

__all__ = ["FitConfig", "FitResult", "CodePrior", "align_scan", "as_scan", "code_prior", "fit", "fit_implicit",
           "is_implicit"]


@dataclass
class FitConfig:
    """Settings of :func:`fit`.

    Attributes:
        optimizer: "gauss-newton" (Huber IRLS with the decoder's forward-mode Jacobian) or "adam"
            (the optimiser of Tewari et al.; converges far more slowly, see docs/benchmarks.md).
        iterations: optimiser iterations (Gauss-Newton steps, or Adam steps: set ~300 for Adam).
        lr: Adam step (0.05, Tewari et al. 2021 supplement §3.4).
        lr_final: the step at the last iteration (cosine decay from ``lr``).
        prior_weight: lambda of the prior term ``lambda |z|^2`` (z the whitened codes).
        prior_anneal: the prior starts this many times stronger and falls geometrically to
            ``prior_weight`` over the first two thirds of the iterations (coarse to fine).
        landmark_weight: weight of the landmarks' mean squared 3D offset (when landmarks are given).
        max_points: scan points used in the optimisation (a random subset; meshes are sampled
            uniformly on their surface); residuals are reported for every scan point.
        dense_points: scan points (at most) searched by the model-to-scan term.
        update_every: iterations between correspondence updates (Adam).
        huber: Huber threshold, mm.
        min_reject, max_reject: bounds of the adaptive rejection radius, mm.
        icp_iters: ICP iterations of the alignment.
        icp_points: scan points the alignment uses (a random subset).
        two_sided: add the model-to-scan term.
        fit_rotation: optimise the rotation with the codes.
        rotation_step, scale_step: Adam's step in these parameters is ``lr`` times this (radians,
            log-scale), translation in mm.
        pose_iters: the translation is refined during the first ``pose_iters`` iterations, then
            fixed; scale_iters: the same for the scale. Tewari et al. (§3.4) fix both after the
            first iteration and keep optimising the rotation; fixing the translation that early
            left 0.2 mm of error on noiseless scans in our tests, so it stays free by default.
        seed: seeds the subsets and the prior's samples.
    """

    optimizer: str = "gauss-newton"
    iterations: int = 15
    lr: float = 0.05
    lr_final: float = 0.005
    prior_weight: float = 1e-4
    prior_anneal: float = 100.0
    landmark_weight: float = 0.01
    max_points: int = 5000
    dense_points: int = 100000
    update_every: int = 5
    huber: float = 1.0
    min_reject: float = 2.0
    max_reject: float = 10.0
    icp_iters: int = 10
    icp_points: int = 1500
    two_sided: bool = True
    model_to_scan: str = "plane"
    scan_to_model: str = "plane"
    fit_rotation: bool = True
    rotation_step: float = 0.01
    jacobian_step: float = 0.01
    scale_step: float = 0.01
    pose_iters: int = 1000
    scale_iters: int = 2
    seed: int = 0

    def validate(self) -> None:
        if self.optimizer not in ("gauss-newton", "adam"):
            raise ValueError(f"fit config optimizer: expected 'gauss-newton' or 'adam', got {self.optimizer!r}")
        if self.iterations < 0 or self.update_every < 1 or self.max_points < 10 or self.icp_iters < 1:
            raise ValueError("fit config: iterations >= 0, update_every >= 1, max_points >= 10 and "
                             "icp_iters >= 1 are needed")
        if not (self.lr > 0 and self.lr_final > 0 and self.huber > 0 and self.prior_weight >= 0):
            raise ValueError("fit config: lr, lr_final and huber must be > 0 and prior_weight >= 0")
        if not 0 < self.min_reject <= self.max_reject:
            raise ValueError(f"fit config: expected 0 < min_reject <= max_reject, got "
                             f"{self.min_reject} and {self.max_reject}")


@dataclass
class _Adam:
    """Adam (Kingma and Ba 2015) on a few leaf tensors, with the step given per call."""

    def __init__(self, params: list[Tensor], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = params
        self.b1, self.b2, self.eps = betas[0], betas[1], eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = 0

    def step(self, loss: Tensor, lr: float, mask: Tensor | None = None) -> None:
        grads = torch.autograd.grad(loss, self.params, allow_unused=True)
        if mask is not None:
            grads = [None if g is None else g * mask for g in grads]
        self.t += 1
        c1, c2 = 1 - self.b1 ** self.t, 1 - self.b2 ** self.t
        with torch.no_grad():
            for p, g, m, v in zip(self.params, grads, self.m, self.v):
                if g is None:
                    continue
                m.mul_(self.b1).add_(g, alpha=1 - self.b1)
                v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
                p.sub_(lr * (m / c1) / ((v / c2).sqrt() + self.eps))


def _rotation(w: Tensor) -> Tensor:
    """Rodrigues' formula (3,) -> (3, 3), smooth at 0 and in ``w``'s dtype under forward-mode AD."""
    th = torch.sqrt((w * w).sum() + 1e-30)
    a = torch.sinc(th / math.pi)  # sin(th) / th
    b = 0.5 * torch.sinc(th / (2 * math.pi)) ** 2  # (1 - cos th) / th^2
    zero = w[0] * 0
    k = torch.stack([torch.stack([zero, -w[2], w[1]]), torch.stack([w[2], zero, -w[0]]),
                     torch.stack([-w[1], w[0], zero])])
    return torch.eye(3, dtype=w.dtype, device=w.device) + a * k + b * (k @ k)


@dataclass
class CodePrior:
    """A Gaussian prior per code tensor: ``c = mean + z @ factor.T``, z ~ N(0, I).

    Attributes:
        mean: flat code name ("identity", "parts.nose", ...) -> (L,) tensor.
        factor: name -> (L, L) tensor.
        fixed: code tensors that are not fitted (non-float extras), name -> (1, ...) tensor.
        source: where the moments came from.
    """

    mean: dict[str, Tensor]
    factor: dict[str, Tensor]
    fixed: dict[str, Tensor] = field(default_factory=dict)
    source: str = ""

    def whiten(self, name: str, code: Tensor) -> Tensor:
        """The z (L,) whose code is nearest ``code`` (L,) (least squares through the factor)."""
        f = self.factor[name].double()
        rhs = (code.to(f) - self.mean[name].double())[:, None]
        return torch.linalg.lstsq(f, rhs, driver="gelsd").solution[:, 0].to(self.mean[name].dtype)

    def codes_batch(self, z: dict[str, Tensor]) -> Codes:
        """Codes of a batch: z name -> (B, L)."""
        b = next(iter(z.values())).shape[0]
        out = {k: self.mean[k] + z[k] @ self.factor[k].T for k in self.mean}
        out.update({k: v.expand(b, *v.shape[1:]) for k, v in self.fixed.items()})
        return Codes.from_tensors(out)

    def codes(self, z: dict[str, Tensor]) -> Codes:
        out = {k: (self.mean[k] + z[k] @ self.factor[k].T)[None] for k in self.mean}
        out.update(self.fixed)
        return Codes.from_tensors(out)


def _sqrt_factor(cov: np.ndarray) -> np.ndarray:
    evals, evecs = np.linalg.eigh((cov + cov.T) / 2)
    return (evecs * np.sqrt(np.clip(evals, 0.0, None))) @ evecs.T


def code_prior(model: FaceModel, n_samples: int = 1024, seed: int = 0) -> CodePrior:
    """The Gaussian prior of every code tensor the model decodes.

    The model's own Gaussian priors (``id_prior_mean`` / ``id_prior_factor``, ``exp_prior_*``
    buffers: linear, bilinear, DR-VAE) are used where present; every other code tensor gets the
    mean and covariance of ``n_samples`` codes from ``model.sample``.

    Raises:
        CapabilityError: the model cannot sample (it has no prior to fit against).
    """
    dtype, device = model_dtype(model), model_device(model)
    if not model.supports("sample"):
        raise CapabilityError(f"model {model.name!r} cannot sample, so it has no prior over its codes "
                              "to fit against")
    with torch.no_grad():
        gen = torch.Generator(device=device).manual_seed(int(seed))
        samples = model.sample(int(n_samples), generator=gen).tensors()
    mean: dict[str, Tensor] = {}
    factor: dict[str, Tensor] = {}
    fixed: dict[str, Tensor] = {}
    sources = set()
    buffers = dict(model.named_buffers())
    for name, value in samples.items():
        if not value.is_floating_point() or value.ndim != 2:
            fixed[name] = value[:1]
            continue
        key = {"identity": "id", "expression": "exp"}.get(name)
        if key and f"{key}_prior_mean" in buffers and f"{key}_prior_factor" in buffers:
            m = buffers[f"{key}_prior_mean"].detach().to(torch.float64).cpu().numpy()
            f = buffers[f"{key}_prior_factor"].detach().to(torch.float64).cpu().numpy()
            cov = f @ f.T
            sources.add("stored priors")
        else:
            x = value.detach().to(torch.float64).cpu().numpy()
            m = x.mean(axis=0)
            cov = np.cov(x, rowvar=False).reshape(x.shape[1], x.shape[1])
            sources.add(f"{n_samples} samples")
        mean[name] = torch.as_tensor(m, dtype=dtype, device=device)
        factor[name] = torch.as_tensor(_sqrt_factor(cov), dtype=dtype, device=device)
    if not mean:
        raise CapabilityError(f"model {model.name!r} has no floating code to fit")
    return CodePrior(mean, factor, fixed, " and ".join(sorted(sources)))


@dataclass
class FitResult:
    """Output of :func:`fit`.

    Attributes:
        vertices: (V, 3) float64 the fitted face in the scan's frame and units.
        model_vertices: (V, 3) float64 the fitted face in the model's frame (mm).
        codes: the fitted codes (batch of one).
        scale, rotation, translation: the similarity ``x_scan = s R x + t`` from the model's frame
            to the scan's.
        residuals: (P,) float64 distance in mm from every scan point to the fitted surface.
        inliers: (P,) bool, points within the final rejection radius.
        iterations: Adam iterations run.
        seconds: wall time of the whole fit.
        alignment: how the start was found ("landmarks" or "coarse").
        loss: the loss at every iteration.
        faces: (F, 3) the fitted surface's triangles when it is not in the model's template
            topology (an implicit model's extracted mesh, :func:`fit_implicit`), else None.
    """

    vertices: np.ndarray
    model_vertices: np.ndarray
    codes: Codes
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    residuals: np.ndarray
    inliers: np.ndarray
    iterations: int
    seconds: float
    alignment: str
    loss: list[float]
    config: FitConfig
    faces: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        r = self.residuals
        return {"mean_residual_mm": float(r.mean()), "median_residual_mm": float(np.median(r)),
                "inlier_mean_residual_mm": float(r[self.inliers].mean()) if self.inliers.any() else None,
                "inlier_fraction": float(self.inliers.mean()), "points": int(r.size),
                "iterations": self.iterations, "seconds": self.seconds, "alignment": self.alignment,
                "scale": self.scale, "final_loss": self.loss[-1] if self.loss else None,
                "config": asdict(self.config)}


def as_scan(scan: Any) -> Scan:
    """A Scan from a Scan, a RawScan (``points``/``faces``), a Mesh (``vertices``/``faces``), an (P, 3)
    array or a tensor."""
    if isinstance(scan, Scan):
        return scan
    if hasattr(scan, "points") and hasattr(scan, "faces"):  # e.g. facefactor.data.scans.RawScan
        f = None if scan.faces is None else np.asarray(scan.faces, dtype=np.int64)
        return Scan(np.asarray(scan.points, dtype=np.float64), f)
    if hasattr(scan, "vertices") and hasattr(scan, "faces"):
        return Scan(np.asarray(scan.vertices, dtype=np.float64), np.asarray(scan.faces, dtype=np.int64))
    if isinstance(scan, Tensor):
        scan = scan.detach().cpu().numpy()
    pts = np.asarray(scan, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 4:
        raise ValueError(f"scan: expected points of shape (P, 3) with P >= 4, got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("scan: points contain NaN or inf")
    return Scan(pts, None)


def _coarse_start(pts: np.ndarray, mean: np.ndarray, faces: np.ndarray, iters: int,
                  units: float | None) -> tuple[float, np.ndarray, np.ndarray]:
    """Best of a few similarity starts (scan -> model frame) under a short Tukey ICP: the scan's own
    orientation, or one of its principal frames if that fits clearly (30 %) better."""
    pc, mc = pts.mean(0), mean.mean(0)
    spread_p = np.sqrt(((pts - pc) ** 2).sum(1).mean())
    spread_m = np.sqrt(((mean - mc) ** 2).sum(1).mean())
    s0 = spread_m / spread_p if units is None else float(units)
    _, _, vp = np.linalg.svd(pts - pc, full_matrices=False)
    _, _, vm = np.linalg.svd(mean - mc, full_matrices=False)
    rots = [np.eye(3)]
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        a = vm.T @ np.diag([sx, sy, sx * sy * np.linalg.det(vm) * np.linalg.det(vp)]) @ vp
        rots.append(a)
    best = None
    for r in rots:
        if units is None:
            res = icp(pts, mean, faces, init=(s0, r, mc - s0 * r @ pc), max_iters=iters, loss="tukey",
                      scale=True)
        else:
            res = icp(s0 * pts, mean, faces, init=(r, mc - s0 * r @ pc), max_iters=iters, loss="tukey")
        score = float(np.median(res.distances)) / (res.s if units is None else s0)  # scan units: no shrinking
        if best is None:  # the scan's own orientation first: the others must be clearly better
            best = (score, res)
            score_identity = score
        elif score < best[0] and score < 0.7 * score_identity:
            best = (score, res)
    res = best[1]
    return (res.s if units is None else s0), res.R, res.t


def _usable_landmarks(landmarks: Any, landmark_indices: Any) -> tuple[np.ndarray, np.ndarray]:
    if landmark_indices is None:
        raise ValueError("landmarks given without the template's landmark vertex indices (a store with "
                         "landmarks)")
    lm = np.asarray(landmarks, dtype=np.float64)
    idx = np.asarray(landmark_indices, dtype=np.int64).reshape(-1)
    if lm.shape != (idx.shape[0], 3):
        raise ValueError(f"expected {idx.shape[0]} landmarks of shape ({idx.shape[0]}, 3) (the store's "
                         f"landmark definition), got {lm.shape}")
    ok = np.all(np.isfinite(lm), axis=1)
    if ok.sum() < 3:
        raise ValueError(f"{int(ok.sum())} usable landmarks; a similarity needs at least 3")
    return lm[ok], idx[ok]


def align_scan(points: Any, verts: Any, faces: Any, *, landmarks: Any = None, landmark_indices: Any = None,
               units: float | None = None, icp_iters: int = 20
               ) -> tuple[float, np.ndarray, np.ndarray, str, tuple[np.ndarray, np.ndarray] | None]:
    """Similarity ``x_template = s R p + t`` taking scan points onto a template face.

    From 3D landmarks where given (Umeyama's closed form; rigid with the scale ``units`` when the
    units are known), else from a coarse start (centroids, spread, the best of the identity and
    the principal frames under a short ICP); then a Tukey-weighted ICP to the template (rigid when
    the scale is known from landmarks or units, with the scale otherwise).

    Args:
        points: (P, 3) scan points (a few thousand suffice).
        verts: (V, 3) template vertices, mm; faces: (F, 3).
        landmarks: (L, 3) scan landmarks (NaN rows missing) or None; landmark_indices: (L,) int.
        units: mm per scan unit, or None to estimate the scale.
        icp_iters: ICP iterations.

    Returns:
        ``(s, R, t, how, usable)``: the similarity, "landmarks" or "coarse", and the usable
        landmarks ``(positions (L', 3), indices (L',))`` or None.
    """
    pts = np.asarray(points, dtype=np.float64)
    mean_face = np.asarray(verts, dtype=np.float64)
    if units is not None and not (np.isfinite(units) and units > 0):
        raise ValueError(f"units must be a positive number of mm per scan unit, got {units!r}")
    if landmarks is not None:
        lm, idx = lm_use = _usable_landmarks(landmarks, landmark_indices)
        if units is None:
            s0, r0, t0 = similarity_fit(lm, mean_face[idx])
        else:
            s0 = float(units)
            r0, t0 = rigid_fit(s0 * lm, mean_face[idx])
        # the scale stays the landmarks' (rigid ICP on the pre-scaled points)
        res = icp(s0 * pts, mean_face, faces, init=(r0, t0), max_iters=icp_iters, loss="tukey")
        return float(s0), np.asarray(res.R), np.asarray(res.t), "landmarks", lm_use
    s0, r0, t0 = _coarse_start(pts[:500], mean_face, faces, 10, units)
    if units is None:
        res = icp(pts, mean_face, faces, init=(s0, r0, t0), max_iters=icp_iters, loss="tukey", scale=True)
        s_out = float(res.s)
        if not 0.8 < s_out / s0 < 1.25:  # similarity ICP shrinking a partial scan: keep the start's scale
            res = icp(s0 * pts, mean_face, faces, init=(r0, t0), max_iters=icp_iters, loss="tukey")
            s_out = float(s0)
    else:
        res = icp(float(units) * pts, mean_face, faces, init=(r0, t0), max_iters=icp_iters, loss="tukey")
        s_out = float(units)
    return s_out, np.asarray(res.R), np.asarray(res.t), "coarse", None


def fit(model: FaceModel, scan: Any, *, landmarks: Any = None, landmark_indices: Any = None,
        init: Any = None, units: float | None = None, init_codes: Codes | None = None,
        config: FitConfig | None = None, progress: Callable[[int, int], Any] | None = None,
        **overrides: Any) -> FitResult:
    """Fit ``model`` to a raw scan; see the module docstring.

    Args:
        model: any FaceModel that decodes codes to vertices and can sample (its prior).
        scan: a :class:`facefactor.io.scan.Scan`, a Mesh, or (P, 3) points, in the scan's frame.
        landmarks: (L, 3) float landmark positions on the scan (NaN rows missing), or None.
        landmark_indices: (L,) int model vertex indices of those landmarks (e.g. the store's
            68-landmark definition, ``Store.landmarks``); needed with ``landmarks``.
        init: a known similarity ``(s, R, t)`` taking the scan into the model's frame
            (``x_model = s R p + t``); it replaces the alignment (steps 1-2).
        units: millimetres per scan unit (1 for a scan in mm, 1000 in metres) when known: the
            scale is then fixed to it instead of being estimated.
        init_codes: codes to start from (batch of one) instead of the prior's mean.
        config: a FitConfig; ``overrides`` replace its fields (``fit(m, s, iterations=50)``).
        progress: called as ``progress(done, iterations)`` after the alignment (``done`` 0) and
            after every iteration; an exception it raises ends the fit (a caller's deadline).

    An implicit model (:func:`is_implicit`, parts-sdf) is fitted by :func:`fit_implicit` instead
    (``config`` is then the model's code-fitting config, and ``overrides`` go to it: ``loss``,
    ``resolution``, ``seed``, ...).

    Returns:
        FitResult.

    Raises:
        CapabilityError: the model cannot decode or sample.
        ValueError: bad scan, landmarks without indices, fewer than 3 usable landmarks.
    """
    if is_implicit(model):
        if landmarks is not None:
            raise ValueError(f"fit: model {model.name!r} is implicit (an SDF) and has no landmark vertices; "
                             "fit it without landmarks")
        return fit_implicit(model, scan, units=units, init=init, config=config, **overrides)
    t_start = time.perf_counter()
    cfg = FitConfig(**{**asdict(config or FitConfig()), **overrides})
    cfg.validate()
    sc = as_scan(scan)
    faces = model_faces(model)
    if faces is None:
        raise CapabilityError(f"model {model.name!r} stores no faces; fitting needs its surface")
    dtype, device = model_dtype(model), model_device(model)
    rng = np.random.default_rng(cfg.seed)
    prior = code_prior(model, seed=cfg.seed)
    with torch.no_grad():
        zero = {k: torch.zeros(v.shape[0], dtype=dtype, device=device) for k, v in prior.mean.items()}
        mean_face = model.decode(prior.codes(zero))[0].detach().cpu().to(torch.float64).numpy()
    if mean_face.shape != (model.num_vertices, 3):
        raise CapabilityError(f"model {model.name!r} decoded {mean_face.shape}, not ({model.num_vertices}, 3)")

    # Points for the optimisation (and their normals), in the scan frame.
    if sc.is_mesh:
        fi, bary = sample_surface(sc.points, sc.faces, cfg.max_points, seed=rng)
        opt_pts = barycentric_interpolate(sc.points, sc.faces, fi, bary)
    else:
        sub = rng.choice(sc.points.shape[0], size=min(cfg.max_points, sc.points.shape[0]), replace=False)
        opt_pts = sc.points[np.sort(sub)]

    # 1-2: similarity alignment, then ICP against the mean face (on a subset of the points).
    icp_pts = opt_pts[rng.permutation(opt_pts.shape[0])[:cfg.icp_points]]
    if init is not None:
        s_i, r_i, t_i = init
        s_a, r_a, t_a = float(s_i), np.asarray(r_i, dtype=np.float64), np.asarray(t_i, dtype=np.float64)
        if r_a.shape != (3, 3) or t_a.shape != (3,) or not s_a > 0:
            raise ValueError("fit: init must be (s > 0, R (3, 3), t (3,))")
        alignment, lm_use = "given", None
        if landmarks is not None and landmark_indices is not None:
            lm_use = _usable_landmarks(landmarks, landmark_indices)
    else:
        s_a, r_a, t_a, alignment, lm_use = align_scan(icp_pts, mean_face, faces, landmarks=landmarks,
                                                      landmark_indices=landmark_indices, units=units,
                                                      icp_iters=cfg.icp_iters)

    # 3: the codes and the pose refinement (rotation w, translation t, log-scale) about the
    # points' centroid, in the model frame: q = exp(ls) R(w) (p' - c) + c + t.
    p0 = s_a * opt_pts @ r_a.T + t_a
    centre = p0.mean(0)
    pts_t = torch.as_tensor(p0 - centre, dtype=dtype, device=device)
    # every scan point (at most dense_points of them) for the model-to-scan term
    dense = sc.points
    if dense.shape[0] > cfg.dense_points:
        dense = dense[np.sort(rng.choice(dense.shape[0], cfg.dense_points, replace=False))]
    dense_tree = cKDTree(dense)
    dense_t = torch.as_tensor(s_a * dense @ r_a.T + t_a - centre, dtype=dtype, device=device)
    centre_t = torch.as_tensor(centre, dtype=dtype, device=device)
    lm_t = lm_idx_t = None
    if lm_use is not None:
        lm_t = torch.as_tensor(s_a * lm_use[0] @ r_a.T + t_a - centre, dtype=dtype, device=device)
        lm_idx_t = torch.as_tensor(lm_use[1], device=device)
    names = list(prior.mean)
    sizes = [int(prior.mean[k].shape[0]) for k in names]
    n_code = sum(sizes)
    theta = torch.zeros(n_code + 7, dtype=dtype, device=device)  # z..., w (3), t (3), ls (1)
    if init_codes is not None:
        theta[:n_code] = torch.cat([prior.whiten(k, init_codes.tensors()[k][0]) for k in names])
    fit_scale = units is None and init is None
    steps = torch.ones(n_code + 7, dtype=dtype, device=device)  # Adam: parameter units per step
    steps[n_code:n_code + 3] = cfg.rotation_step
    steps[n_code + 6] = cfg.scale_step

    def unpack(th: Tensor) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        zs = dict(zip(names, torch.split(th[:n_code], sizes)))
        return zs, th[n_code:n_code + 3], th[n_code + 3:n_code + 6], th[n_code + 6]

    base = {"R": torch.eye(3, dtype=dtype, device=device)}  # Gauss-Newton composes rotations here

    def rotation(w: Tensor) -> Tensor:
        return _rotation(w) @ base["R"]

    def transform(th: Tensor) -> tuple[Tensor, Tensor]:
        _, w, tr, ls = unpack(th)
        rot = rotation(w)
        return torch.exp(ls) * (pts_t @ rot.T) + centre_t + tr, rot

    corr: dict[str, Any] = {}
    last: dict[str, Tensor] = {}

    def decoded(z: Tensor) -> Tensor:
        """``decode`` of the whitened codes z (V, 3), without gradients; the last one is kept (a
        Gauss-Newton step decodes where the correspondences were just refreshed)."""
        if "z" not in last or not torch.equal(last["z"], z):
            with torch.no_grad():
                last["verts"] = model.decode(prior.codes(dict(zip(names, torch.split(z, sizes)))))[0]
            last["z"] = z.detach().clone()
        return last["verts"]

    def update(th: Tensor) -> float:
        """Refresh the correspondences; return the rejection radius."""
        with torch.no_grad():
            q, _ = transform(th)
            verts = decoded(th[:n_code].detach())
        qn = q.cpu().to(torch.float64).numpy()
        vn = verts.cpu().to(torch.float64).numpy()
        normals = vertex_normals(vn, faces)
        dist_s, j_s = cKDTree(vn).query(qn)
        plane_s = np.abs(np.einsum("ij,ij->i", qn - vn[j_s], normals[j_s]))
        radius = float(np.clip(3.0 * 1.4826 * float(np.median(plane_s)), cfg.min_reject, cfg.max_reject))
        keep = np.flatnonzero(dist_s <= max(radius, 2.0 * cfg.min_reject))
        corr["s"] = (torch.as_tensor(keep, device=device), torch.as_tensor(j_s[keep], device=device),
                     torch.as_tensor(normals[j_s[keep]], dtype=dtype, device=device))
        if cfg.scan_to_model == "surface":
            mp = MeshProjector(vn, faces).project(qn[keep], k=4, exact=False)
            corr["surf"] = (torch.as_tensor(faces[mp.face_index], device=device),
                            torch.as_tensor(mp.bary, dtype=dtype, device=device))
        corr["m"] = None
        if cfg.two_sided:
            # model vertices taken back to the scan's frame, nearest of all scan points
            w, tr, ls = (x.detach().cpu().to(torch.float64).numpy() for x in unpack(th)[1:])
            rot = rotation(torch.as_tensor(w, dtype=dtype)).cpu().to(torch.float64).numpy()
            s_tot = float(np.exp(ls)) * s_a
            back = ((vn - centre - tr) @ rot / float(np.exp(ls)) + centre - t_a) @ r_a / s_a
            dist_m, j_m = dense_tree.query(back)
            keep_m = np.flatnonzero(dist_m * s_tot <= radius)
            if keep_m.size:
                corr["m"] = (torch.as_tensor(keep_m, device=device), torch.as_tensor(j_m[keep_m], device=device),
                             torch.as_tensor(normals[keep_m], dtype=dtype, device=device))
        return radius

    def residuals_of(th: Tensor) -> list[tuple[Tensor, float, bool]]:
        """Groups (residuals, weight, robust): signed point-to-plane scan->model and
        model->scan distances, and the landmarks' 3D offsets (mm)."""
        q, rot = transform(th)
        zs = unpack(th)[0]
        verts = model.decode(prior.codes(zs))[0]
        keep, j, n = corr["s"]
        if cfg.scan_to_model == "surface":
            tri, bary = corr["surf"]
            foot = (verts[tri] * bary[:, :, None]).sum(1)
            out = [((q[keep] - foot).reshape(-1), 1.0, True)]
        else:
            out = [(((q[keep] - verts[j]) * n).sum(1), 1.0, True)]
        if corr["m"] is not None:
            vk, jm, nv = corr["m"]
            _, _, tr, ls = unpack(th)
            pm = torch.exp(ls) * (dense_t[jm] @ rot.T) + centre_t + tr
            if cfg.model_to_scan == "plane":
                out.append((((verts[vk] - pm) * nv).sum(1), 1.0, True))
            else:
                out.append(((verts[vk] - pm).reshape(-1), 1.0, True))
        if lm_t is not None:
            _, w, tr, ls = unpack(th)
            ql = torch.exp(ls) * (lm_t @ rotation(w).T) + centre_t + tr
            out.append(((ql - verts[lm_idx_t]).reshape(-1), cfg.landmark_weight, False))
        return out

    def huber(d: Tensor) -> Tensor:
        d = d.abs()
        return torch.where(d < cfg.huber, 0.5 * d * d, cfg.huber * (d - 0.5 * cfg.huber))

    def energy(th: Tensor, prior_weight: float) -> Tensor:
        e = th.sum() * 0
        for r, weight, robust in residuals_of(th):
            if r.numel():
                e = e + weight * (huber(r) if robust else 0.5 * r * r).mean()
        zc = th[:n_code]
        return e + prior_weight * (zc * zc).sum()

    def prior_at(it: int, n: int) -> float:
        """The prior weight, annealed geometrically from prior_anneal x to 1 x over 2/3 of the run."""
        frac = min(it / max(2 * n / 3, 1), 1.0)
        return cfg.prior_weight * cfg.prior_anneal ** (1.0 - frac)

    def free_mask(it: int) -> Tensor:
        free = torch.ones(n_code + 7, dtype=torch.bool, device=device)
        if not cfg.fit_rotation:
            free[n_code:n_code + 3] = False
        if it >= cfg.pose_iters:  # translation fixed from here on
            free[n_code + 3:n_code + 6] = False
        if it >= cfg.scale_iters:  # the scale fixed from here on (Tewari et al. §3.4)
            free[n_code + 6] = False
        if not fit_scale:
            free[n_code + 6] = False
        return free

    jac_cache: list[Tensor] = []
    # a model's exact Jacobian hook: decode_jacobian(codes) -> {flat code name: (1, 3V, L)}
    jac_fn = getattr(model, "decode_jacobian", None)
    jac_fn = jac_fn if callable(jac_fn) else None

    def gauss_newton_step(th: Tensor, free: Tensor, prior_weight: float) -> tuple[Tensor, float]:
        """One Gauss-Newton step of the Huber energy (iteratively reweighted least squares).

        The decoder's Jacobian d verts / d z (3V, L) comes from central differences of step
        ``jacobian_step`` (whitened units) in one batched decode, exact for linear decoders (for a
        model with ``affine_decode`` it is computed at the first step only), or from the model's
        own ``decode_jacobian`` where it has one (bilinear: two contractions of its core); the
        pose enters as an increment ``q' = e^ds exp([dw]x) (q - c - t) + c + t + dt`` with
        analytic derivatives, composed into the pose after the solve. The
        normal equations (with the prior and a tiny Levenberg damping) are solved in float64.
        Returns the new parameters and the energy before the step.
        """
        zf = th[:n_code]
        with torch.no_grad():
            if jac_cache:  # an affine decoder: the Jacobian of the first step holds everywhere
                jv = jac_cache[0]
            elif jac_fn is not None:  # the model's own exact Jacobian, chained through the prior's factor
                jc = jac_fn(prior.codes(dict(zip(names, torch.split(zf, sizes)))))
                jv = torch.cat([jc[k][0].to(torch.float64) @ prior.factor[k].to(torch.float64) for k in names],
                               1).reshape(-1, 3, n_code)
            else:
                # central differences in one batched decode (exact for linear decoders), the core
                # that test-time code refinement (facefactor.models.refine) shares
                jv = central_difference_jacobian(
                    lambda zz: model.decode(prior.codes_batch(dict(zip(names, torch.split(zz, sizes, dim=1)))))
                    .reshape(zz.shape[0], -1), zf[None], cfg.jacobian_step, max_rows=2 * n_code)[0].reshape(
                        -1, 3, n_code)  # (V, 3, L)
                if getattr(model, "affine_decode", False):
                    jac_cache.append(jv)
            verts = decoded(zf).to(torch.float64).reshape(-1, 3)
            q, rot = transform(th)
            q, rot = q.to(torch.float64), rot.to(torch.float64)
            _, _, tr, ls = unpack(th)
            c = centre_t.to(torch.float64) + tr.to(torch.float64)
        groups = []  # (residuals (K,), jacobian (K, n_code + 7), weight, robust)
        keep, j, n = corr["s"]
        n = n.to(torch.float64)
        u = q[keep] - c
        r = ((q[keep] - verts[j]) * n).sum(1)
        jac = torch.cat([-torch.bmm(n[:, None, :], jv[j])[:, 0], torch.cross(u, n, dim=1), n, (n * u).sum(1, keepdim=True)], 1)
        groups.append((r, jac, 1.0, True))
        if corr["m"] is not None:
            vk, jm, nv = corr["m"]
            nv = nv.to(torch.float64)
            pm = torch.exp(ls.to(torch.float64)) * (dense_t[jm].to(torch.float64) @ rot.T) + c
            um = pm - c
            r = ((verts[vk] - pm) * nv).sum(1)
            jac = torch.cat([torch.bmm(nv[:, None, :], jv[vk])[:, 0], -torch.cross(um, nv, dim=1), -nv,
                             -(nv * um).sum(1, keepdim=True)], 1)
            groups.append((r, jac, 1.0, True))
        if lm_t is not None:
            ul = torch.exp(ls.to(torch.float64)) * (lm_t.to(torch.float64) @ rot.T)  # (L, 3)
            r = (ul + c - verts[lm_idx_t]).reshape(-1)
            zero = torch.zeros_like(ul[:, 0])
            skew = torch.stack([torch.stack([zero, ul[:, 2], -ul[:, 1]], -1),
                                torch.stack([-ul[:, 2], zero, ul[:, 0]], -1),
                                torch.stack([ul[:, 1], -ul[:, 0], zero], -1)], 1)  # d(dw x u)/d dw = -[u]x
            eye = torch.eye(3, dtype=torch.float64).expand(ul.shape[0], 3, 3)
            jac = torch.cat([-jv[lm_idx_t], skew, eye, ul[:, :, None]], 2).reshape(-1, n_code + 7)
            groups.append((r, jac, cfg.landmark_weight, False))
        idx = torch.nonzero(free).reshape(-1)
        m = idx.shape[0]
        h = torch.zeros(m, m, dtype=torch.float64)
        g = torch.zeros(m, dtype=torch.float64)
        energy = 0.0
        for r, jac, weight, robust in groups:
            if r.numel() == 0:
                continue
            jac = jac[:, idx]
            a = r.abs()
            if robust:
                w = torch.clamp(cfg.huber / a.clamp_min(1e-12), max=1.0)
                energy += weight * float(torch.where(a < cfg.huber, 0.5 * a * a,
                                                     cfg.huber * (a - 0.5 * cfg.huber)).mean())
            else:
                w = torch.ones_like(r)
                energy += weight * float((0.5 * a * a).mean())
            w = w * (weight / r.numel())
            h = h + jac.T @ (w[:, None] * jac)
            g = g + jac.T @ (w * r)
        thd = th.to(torch.float64)
        code_free = (idx < n_code).to(torch.float64)
        energy += prior_weight * float((thd[:n_code] ** 2).sum())
        h = h + 2 * prior_weight * torch.diag(code_free)
        g = g + 2 * prior_weight * thd[idx] * code_free
        h = h + 1e-9 * (1 + float(h.diagonal().mean())) * torch.eye(m, dtype=torch.float64)
        delta = torch.zeros(n_code + 7, dtype=torch.float64)
        delta[idx] = torch.linalg.solve(h, -g)
        out = thd.clone()
        out[:n_code] += delta[:n_code]
        out[n_code + 3:n_code + 6] += delta[n_code + 3:n_code + 6]
        out[n_code + 6] += delta[n_code + 6]
        # compose the rotation increment; the scale increment acts about c + t like the rotation
        base["R"] = (_rotation(delta[n_code:n_code + 3]) @ rot).to(dtype)
        out[n_code:n_code + 3] = 0.0
        return out.to(th.dtype), energy

    losses: list[float] = []
    reject = cfg.max_reject
    say = progress or (lambda done, total: None)
    say(0, cfg.iterations)
    if cfg.optimizer == "adam":
        raw = torch.zeros_like(theta, requires_grad=True)
        adam = _Adam([raw])
        for it in range(cfg.iterations):
            frac = it / max(cfg.iterations - 1, 1)
            lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))
            if it % cfg.update_every == 0:
                reject = update((raw * steps).detach())
            loss = energy(raw * steps, prior_at(it, cfg.iterations))
            adam.step(loss, lr, mask=free_mask(it))
            losses.append(float(loss.detach()))
            say(it + 1, cfg.iterations)
        theta = (raw * steps).detach()
    else:
        for it in range(cfg.iterations):
            reject = update(theta)
            theta, loss = gauss_newton_step(theta, free_mask(it), prior_at(it, cfg.iterations))
            losses.append(loss)
            say(it + 1, cfg.iterations)

    with torch.no_grad():
        zs, w, tr, ls = unpack(theta)
        rot = rotation(w).cpu().to(torch.float64).numpy()
        tr = tr.cpu().to(torch.float64).numpy()
        s_f = float(torch.exp(ls))
        codes = prior.codes(zs)
        fitted = model.decode(codes)[0].detach().cpu().to(torch.float64).numpy()
    # scan -> model: x = rot (s_a R_a p + t_a - c) + c  =  s (R p) + t
    # scan -> model: x = s_f rot (s_a R_a p + t_a - c) + c + tr
    s_sm = s_f * s_a
    r_sm = rot @ r_a
    t_sm = s_f * rot @ (t_a - centre) + centre + tr
    all_pts = s_sm * sc.points @ r_sm.T + t_sm
    proj = MeshProjector(fitted, faces).project(all_pts, k=4, exact=False)
    residuals = proj.distance
    # model -> scan (the inverse similarity)
    r_ms, s_ms = r_sm.T, 1.0 / s_sm
    t_ms = -s_ms * (r_ms @ t_sm)
    return FitResult(vertices=s_ms * fitted @ r_ms.T + t_ms, model_vertices=fitted, codes=codes.detach(),
                     scale=s_ms, rotation=r_ms, translation=t_ms, residuals=residuals,
                     inliers=residuals <= reject, iterations=cfg.iterations,
                     seconds=time.perf_counter() - t_start, alignment=alignment, loss=losses, config=cfg)


def is_implicit(model: FaceModel) -> bool:
    """True for a model whose surface is a signed distance field of its codes (no template
    topology), such as parts-sdf: it is fitted by :func:`fit_implicit`."""
    return "implicit" in getattr(model, "capabilities", ()) and callable(getattr(model, "extract_mesh", None))


def fit_implicit(model: FaceModel, scan: Any, *, units: float | None = None, init: Any = None,
                 config: Any = None, loss: Any = None, resolution: int = 96, near: float = 1.0,
                 max_points: int = 20000, seed: int = 0) -> FitResult:
    """Fit an implicit model (parts-sdf) to a raw scan: its codes, then a mesh of their surface.

    1. The prior-mean face is extracted (marching cubes at ``resolution``) and the scan aligned to
       it as in :func:`fit` (:func:`align_scan`, coarse start and ICP; landmarks need template
       vertices, which an implicit model does not have).
    2. The aligned scan points become SDF samples, the way DeepSDF-style auto-decoders use an
       oriented point cloud: each point at distance 0 with its PCA normal (oriented by the mean
       face's nearest outward normal), and the points moved ``+-near`` mm along it at SDF
       ``+-near``; :func:`facefactor.models.parts_sdf_train.fit_codes` optimises the codes on them
       with the network frozen (Adam, the run's ``fit`` settings).
    3. The fitted codes' surface is extracted (``resolution``) and moved into the scan's frame.

    Args:
        model: an implicit model (:func:`is_implicit`).
        scan: a Scan, a Mesh or (P, 3) points in the scan's frame.
        units: mm per scan unit when known (fixes the scale).
        init: a known similarity ``(s, R, t)`` taking the scan into the model's frame.
        config: the model's code-fitting config (parts-sdf ``FitConfig``: steps, lr, points, reg);
            None: its defaults.
        loss: the model's loss weights (parts-sdf ``LossConfig``), or None.
        resolution: marching-cubes cells per axis for both meshes.
        near: offset of the off-surface samples, mm.
        max_points: scan points used for the codes at most.
        seed: sampling seed.

    Returns:
        FitResult whose ``faces`` is the extracted mesh's triangles (its own topology, not a
        template's); ``iterations`` the Adam steps.

    Raises:
        CapabilityError: the model is not implicit.
        ValueError: bad scan or init, or no surface found in the model's volume.
    """
    from facefactor.geometry.nonrigid import point_normals
    from facefactor.models.parts_sdf_train import fit_codes

    t_start = time.perf_counter()
    if not is_implicit(model):
        raise CapabilityError(f"model {model.name!r} is not an implicit (SDF) model; use fit()")
    if not (np.isfinite(near) and near > 0):
        raise ValueError(f"near: expected a positive offset in mm, got {near!r}")
    sc = as_scan(scan)
    rng = np.random.default_rng(seed)
    mean_codes = model.dict_to_codes({k: model.get_buffer(f"code_mean_{k}")[None].clone()
                                      for k in model.code_sizes})
    mean_v, mean_f = model.extract_mesh(mean_codes, resolution=resolution)
    if sc.is_mesh:
        fi, bary = sample_surface(sc.points, sc.faces, max_points, seed=rng)
        pts = barycentric_interpolate(sc.points, sc.faces, fi, bary)
    else:
        sub = rng.choice(sc.points.shape[0], size=min(max_points, sc.points.shape[0]), replace=False)
        pts = sc.points[np.sort(sub)]
    if init is not None:
        s_a, r_a, t_a = float(init[0]), np.asarray(init[1], dtype=np.float64), np.asarray(init[2], dtype=np.float64)
        if r_a.shape != (3, 3) or t_a.shape != (3,) or not s_a > 0:
            raise ValueError("fit_implicit: init must be (s > 0, R (3, 3), t (3,))")
        alignment = "given"
    else:
        icp_pts = pts[rng.permutation(pts.shape[0])[:1500]]
        s_a, r_a, t_a, alignment, _ = align_scan(icp_pts, mean_v, mean_f, units=units)
    p = s_a * pts @ r_a.T + t_a  # model frame, mm
    n = point_normals(p)
    _, j = cKDTree(mean_v).query(p)
    n *= np.where(np.einsum("ij,ij->i", n, vertex_normals(mean_v, mean_f)[j]) < 0, -1.0, 1.0)[:, None]
    samples = np.concatenate([p, p + near * n, p - near * n])
    sdf = np.concatenate([np.zeros(len(p)), np.full(len(p), near), np.full(len(p), -near)])
    surface = np.concatenate([np.ones(len(p), dtype=bool), np.zeros(2 * len(p), dtype=bool)])
    codes, history = fit_codes(model, samples, sdf, np.concatenate([n, n, n]), surface, config, loss=loss,
                               seed=seed)
    verts, faces = model.extract_mesh(codes, resolution=resolution)
    all_pts = s_a * sc.points @ r_a.T + t_a
    residuals = MeshProjector(verts, faces).project(all_pts, k=4, exact=False).distance
    r_ms, s_ms = r_a.T, 1.0 / s_a
    t_ms = -s_ms * (r_ms @ t_a)
    return FitResult(vertices=s_ms * verts @ r_ms.T + t_ms, model_vertices=verts, codes=codes.detach(),
                     scale=s_ms, rotation=r_ms, translation=t_ms, residuals=residuals,
                     inliers=residuals <= 3.0 * float(np.median(residuals)) + 1e-9, iterations=len(history),
                     seconds=time.perf_counter() - t_start, alignment=alignment, loss=history,
                     config=FitConfig(), faces=faces)
