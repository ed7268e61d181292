"""Test-time refinement of a face's codes with the decoder frozen (auto-decoding from the encoder).

An encoder is one forward pass: on a face unlike its training faces its codes are only a first
guess. Auto-decoders (DeepSDF, Park et al. 2019; the parts-sdf model here) find a new face's
codes by optimising them against the frozen decoder instead. :func:`refine_codes` does the same for
every model with ``encode`` and ``decode``, starting from the encoder's answer: every floating
code tensor of the :class:`~facefactor.models.base.Codes` (identity, expression, latent, parts,
floating extras) is optimised for ``steps`` iterations, the decoder's parameters untouched, to
minimise per face

    E(c) = mean_v |decode(c)_v - x_v|^2  +  prior_weight * mean_j ((c_j - c0_j) / s_j)^2

the mean squared vertex error in mm^2 plus an optional pull toward the encoder's codes ``c0``,
``s`` the root mean square of each code tensor of the face's start (so that ``prior_weight`` is
free of the codes' units; 0, the default, optimises the reconstruction alone). The codes are
optimised in those units, ``c = c0 + s * u`` from ``u = 0``.

The faces are refined together (one decode serves the batch, no per-face loop) and each face
keeps the best codes it has met, so refinement never makes a face worse: its energy, and so its
mean squared error, never rises above the start's. (The mean vertex distance E_avd, the metric
the evaluation reports, falls with it in practice but is not what is minimised: it is not
guaranteed per face. A step counts only when it lowers E by more than a millionth, so the float32
rounding of a decoder is not chased: a linear model's least-squares codes stay where they are.)

Optimisers (``method``):

- ``"lbfgs"`` (default): ``torch.optim.LBFGS`` (history 20) with a strong Wolfe line search on the
  sum of the faces' energies (a sum of independent terms: the curvature pairs are shared by the
  batch and the best iterate is kept per face, so a face's result depends a little on the faces
  batched with it; the other two optimisers treat each face alone). Each line-search evaluation
  costs a decode and its backward pass (1.25 evaluations per step at most). On a trained CoMA (cpu
  leaderboard profile) it reached the lowest error per CPU second of the three
  (docs/benchmarks.md).
- ``"gauss-newton"``: Levenberg-Marquardt per face. The decoder's Jacobian comes from central
  differences in batched decodes (:func:`central_difference_jacobian`, the core that
  :func:`facefactor.apps.fit.fit` uses too; exact for linear decoders), the damped normal
  equations are solved in float64 and a step is taken only where it lowers E, the damping falling
  after a success and rising after a failure. One step costs ``2 L + 1`` decodes per face (L the
  total code size): exact in one step for a linear decoder, but on CoMA's 75-d latent one step
  cost as much CPU time as about 170 L-BFGS steps.
- ``"adam"``: Adam (Kingma and Ba 2015) on ``u``, step ``lr`` cosine-decayed to ``lr / 10``; one
  step costs a decode and its backward pass.

Raises (every entry point): ``TypeError`` / ``ValueError`` naming ``refine`` for a number of
steps that is not a non-negative integer; ``CapabilityError`` for a model that cannot decode.
"""

from __future__ import annotations

import math
import numbers
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor

from facefactor.models.base import CapabilityError, Codes

__all__ = ["REFINE_METHODS", "RefineResult", "check_refine_steps", "central_difference_jacobian", "refine_codes"]

REFINE_METHODS = ("lbfgs", "gauss-newton", "adam")

#: a step or an iterate counts as better when it lowers E by more than this share: the float32
#: rounding of a decoder (e.g. of a linear model's least-squares codes) is not chased
_REL_GAIN = 1e-6

#: rows of one batched decode (faces x perturbed codes) and their output elements, at most
_MAX_ROWS = 4096
_MAX_ELEMENTS = 1 << 24


@dataclass
class RefineResult:
    """Output of :func:`refine_codes`.

    Attributes:
        codes: the refined codes (detached), the same tensors as the start's.
        start_mse, mse: (B,) float64 mean squared vertex error (mm^2) of the start and the result.
        start_e_avd, e_avd: (B,) float64 mean vertex distance (mm) of the start and the result.
        steps: optimiser iterations run.
        method: the optimiser.
        seconds: wall time of the refinement (the encoder not included).
    """

    codes: Codes
    start_mse: Tensor
    mse: Tensor
    start_e_avd: Tensor
    e_avd: Tensor
    steps: int
    method: str
    seconds: float


def check_refine_steps(steps: Any, what: str = "refine") -> int:
    """``steps`` as an int, checked: a non-negative integer (bools and floats refused).

    Raises:
        TypeError: not an integer (``2.5``, ``"3"``, ``True``).
        ValueError: negative.
    """
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral):
        raise TypeError(f"{what}: expected a non-negative integer number of refinement steps, "
                        f"got {steps!r} ({type(steps).__name__})")
    if steps < 0:
        raise ValueError(f"{what}: expected a non-negative integer number of refinement steps, got {int(steps)}")
    return int(steps)


def central_difference_jacobian(fn: Callable[[Tensor], Tensor], z: Tensor, step: float | Tensor,
                                max_rows: int = _MAX_ROWS) -> Tensor:
    """Jacobians of a batched function by central differences, in few batched calls.

    Args:
        fn: maps (N, L) inputs to (N, D) outputs, row by row (row n of the output depends only on
            row n of the input).
        z: (B, L) points.
        step: the difference step, a float or (B, L) per entry.
        max_rows: rows of one call of ``fn`` at most (faces are grouped to fit; one face's 2 L
            rows are never split).

    Returns:
        (B, D, L) float64: ``(fn(z + h e_l) - fn(z - h e_l)) / (2 h)``, exact for affine ``fn`` up to
        rounding.
    """
    b, n = z.shape
    h = torch.as_tensor(step, dtype=z.dtype, device=z.device).expand(b, n)
    h64 = torch.as_tensor(step, dtype=torch.float64, device=z.device).expand(b, n)  # the divisor, unrounded
    eye = torch.eye(n, dtype=z.dtype, device=z.device)
    per_face = max(1, max_rows // (2 * n))
    out = []
    for s in range(0, b, per_face):
        zs, hs, hd = z[s:s + per_face], h[s:s + per_face], h64[s:s + per_face]
        k = zs.shape[0]
        delta = eye[None] * hs[:, None, :]                               # (k, L, L): row l moves entry l
        rows = torch.cat([zs[:, None] + delta, zs[:, None] - delta], 1)  # (k, 2L, L)
        val = fn(rows.reshape(k * 2 * n, n)).to(torch.float64).reshape(k, 2, n, -1)
        jac = (val[:, 0] - val[:, 1]) / (2 * hd[:, :, None])  # (k, L, D)
        out.append(jac.transpose(1, 2))
    return torch.cat(out) if out else z.new_zeros((0, 0, n), dtype=torch.float64)


class _Flat:
    """The floating code tensors of a batch as one (B, L) matrix ``c = c0 + s * u`` and back."""

    def __init__(self, codes: Codes):
        tensors = codes.tensors()
        self.fixed = {k: v for k, v in tensors.items() if not v.is_floating_point() or v.ndim < 1}
        self.names = [k for k in tensors if k not in self.fixed]
        if not self.names:
            raise CapabilityError("refine: the codes hold no floating tensor (batch first) to optimise")
        self.shapes = {k: tuple(tensors[k].shape[1:]) for k in self.names}
        self.sizes = [math.prod(self.shapes[k]) for k in self.names]
        b = codes.batch_size
        self.c0 = torch.cat([tensors[k].detach().reshape(b, -1) for k in self.names], 1)
        scale = []
        for k, size in zip(self.names, self.sizes):
            rms = tensors[k].detach().reshape(b, -1).pow(2).mean(1, keepdim=True).sqrt()
            scale.append(rms.clamp_min(1e-3).expand(b, size))
        self.scale = torch.cat(scale, 1)  # (B, L) the units of u

    def codes(self, u: Tensor, index: Tensor | slice = slice(None)) -> Codes:
        c = self.c0[index] + self.scale[index] * u
        out = {k: part.reshape(part.shape[0], *self.shapes[k])
               for k, part in zip(self.names, torch.split(c, self.sizes, dim=1))}
        out.update({k: v[index] for k, v in self.fixed.items()})
        return Codes.from_tensors(out)


def refine_codes(model: Any, verts: Tensor, codes: Codes | None = None, *, steps: int, method: str = "lbfgs",
                 prior_weight: float = 0.0, lr: float = 0.05) -> RefineResult:
    """Optimise the codes of faces ``verts`` with ``model``'s decoder frozen; see the module docstring.

    The model is put in eval mode and its parameters' ``requires_grad`` switched off for the
    duration; both are restored after, and no parameter or buffer is written.

    Args:
        model: a FaceModel with ``decode`` (and ``encode`` when ``codes`` is None).
        verts: (B, V, 3) float, mm: the faces to fit.
        codes: the start (batch B); None: ``model.encode(verts)``.
        steps: optimiser iterations (0 returns the start).
        method: one of ``REFINE_METHODS``.
        prior_weight: weight of the pull toward the start codes (>= 0).
        lr: Adam's step in units of each code tensor's rms.

    Returns:
        RefineResult.

    Raises:
        TypeError, ValueError: bad ``steps``, ``method``, ``prior_weight``, ``lr`` or ``verts``.
        CapabilityError: the model cannot encode or decode.
    """
    steps = check_refine_steps(steps)
    if method not in REFINE_METHODS:
        raise ValueError(f"refine: method: expected one of {', '.join(REFINE_METHODS)}, got {method!r}")
    if not (isinstance(prior_weight, numbers.Real) and math.isfinite(prior_weight) and prior_weight >= 0):
        raise ValueError(f"refine: prior_weight: expected a finite number >= 0, got {prior_weight!r}")
    if not (isinstance(lr, numbers.Real) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"refine: lr: expected a finite number > 0, got {lr!r}")
    if not isinstance(verts, Tensor) or verts.ndim != 3 or verts.shape[-1] != 3 or not verts.is_floating_point():
        raise ValueError(f"refine: expected vertices of shape (B, V, 3) float, got "
                         f"{tuple(verts.shape) if isinstance(verts, Tensor) else type(verts).__name__}")
    was_training = model.training
    grads = [(p, p.requires_grad) for p in model.parameters()]
    model.eval()
    try:
        for p, _ in grads:
            p.requires_grad_(False)
        if codes is None:
            with torch.no_grad():
                codes = model.encode(verts)
        return _refine(model, verts, codes, steps, method, float(prior_weight), float(lr))
    finally:
        for p, flag in grads:
            p.requires_grad_(flag)
        model.train(was_training)


def _refine(model: Any, verts: Tensor, codes: Codes, steps: int, method: str, prior_weight: float,
            lr: float) -> RefineResult:
    t0 = time.perf_counter()
    if codes.batch_size != verts.shape[0]:
        raise ValueError(f"refine: {codes.batch_size} codes for {verts.shape[0]} faces")
    flat = _Flat(codes)
    b, n_code = flat.c0.shape
    target = verts.detach()
    n_vert = target.shape[1]

    def decode_rows(u: Tensor, face: Tensor | slice = slice(None)) -> Tensor:
        return model.decode(flat.codes(u, face))

    def energies(u: Tensor, face: Tensor | slice = slice(None)) -> tuple[Tensor, Tensor]:
        """(energy, mse) per face, float64 (differentiable in u)."""
        d = decode_rows(u, face).to(torch.float64) - target[face].to(torch.float64)
        mse = (d * d).sum(-1).mean(-1)
        return mse + prior_weight * (u.to(torch.float64) ** 2).mean(-1), mse

    def e_avd_of(u: Tensor) -> Tensor:
        with torch.no_grad():
            d = decode_rows(u).to(torch.float64) - target.to(torch.float64)
            return d.pow(2).sum(-1).sqrt().mean(-1)

    u0 = flat.c0.new_zeros(b, n_code)
    with torch.no_grad():
        e0, mse0 = energies(u0)
    best_u, best_e = u0.clone(), e0.clone()
    if steps > 0 and b > 0:
        with torch.no_grad():
            if method == "gauss-newton":
                best_u, best_e = _gauss_newton(decode_rows, energies, target, u0, e0, steps, prior_weight, n_vert)
        if method == "adam":
            with torch.enable_grad():
                best_u, best_e = _adam(energies, u0, e0, steps, lr)
        elif method == "lbfgs":
            with torch.enable_grad():
                best_u, best_e = _lbfgs(energies, u0, e0, steps)
    with torch.no_grad():
        start_avd = e_avd_of(u0)
        avd = e_avd_of(best_u)
        _, mse = energies(best_u)
        out = flat.codes(best_u).detach()
    return RefineResult(codes=out, start_mse=mse0.detach(), mse=mse.detach(), start_e_avd=start_avd, e_avd=avd,
                        steps=steps, method=method, seconds=time.perf_counter() - t0)


def _gauss_newton(decode_rows: Callable, energies: Callable, target: Tensor, u: Tensor, e: Tensor, steps: int,
                  prior_weight: float, n_vert: int) -> tuple[Tensor, Tensor]:
    """Levenberg-Marquardt per face (Marquardt's diagonal scaling), batched."""
    b, n = u.shape
    dtype = u.dtype
    faces = torch.arange(b, device=u.device)
    mu = torch.full((b,), 1e-4, dtype=torch.float64, device=u.device)
    eye = torch.eye(n, dtype=torch.float64, device=u.device)
    h_step = 1e-2  # in units of the code's rms
    rows_cap = max(2 * n, min(_MAX_ROWS, _MAX_ELEMENTS // max(1, 3 * n_vert)))
    hess = grad = None
    stale = torch.ones(b, dtype=torch.bool, device=u.device)
    for _ in range(steps):
        if bool(stale.any()):  # the Jacobians of the faces that moved
            idx = faces[stale]
            per_face = max(1, rows_cap // (2 * n))
            jac = torch.cat([central_difference_jacobian(
                lambda rows, _f=idx[s:s + per_face]: decode_rows(rows, _f.repeat_interleave(2 * n)).reshape(
                    rows.shape[0], -1), u[idx[s:s + per_face]], h_step, max_rows=2 * n * per_face)
                for s in range(0, len(idx), per_face)])  # (k, 3V, L)
            res = (decode_rows(u[idx], idx).to(torch.float64) - target[idx].to(torch.float64)).reshape(len(idx), -1)
            h_new = jac.transpose(1, 2) @ jac / n_vert + (prior_weight / n) * eye
            g_new = (jac.transpose(1, 2) @ res[:, :, None])[:, :, 0] / n_vert \
                + (prior_weight / n) * u[idx].to(torch.float64)
            if hess is None:
                hess = torch.zeros(b, n, n, dtype=torch.float64, device=u.device)
                grad = torch.zeros(b, n, dtype=torch.float64, device=u.device)
            hess[idx], grad[idx] = h_new, g_new
        diag = torch.diagonal(hess, dim1=1, dim2=2)
        floor = 1e-12 * (1.0 + diag.mean(1, keepdim=True))
        damped = hess + torch.diag_embed(mu[:, None] * (diag + floor) + floor)
        delta = -torch.linalg.solve(damped, grad[:, :, None])[:, :, 0]
        trial = u + delta.to(dtype)
        e_trial, _ = energies(trial)
        ok = torch.isfinite(e_trial) & (e_trial < e * (1 - _REL_GAIN))
        u = torch.where(ok[:, None], trial, u)
        e = torch.where(ok, e_trial, e)
        mu = torch.where(ok, (mu * 0.3).clamp_min(1e-9), (mu * 10.0).clamp_max(1e9))
        stale = ok
    return u, e


def _adam(energies: Callable, u0: Tensor, e0: Tensor, steps: int, lr: float) -> tuple[Tensor, Tensor]:
    u = u0.clone().requires_grad_(True)
    opt = torch.optim.Adam([u], lr=lr)
    best_u, best_e = u0.clone(), e0.clone()
    for it in range(steps):
        for group in opt.param_groups:  # cosine decay to lr / 10
            group["lr"] = lr * (0.1 + 0.45 * (1 + math.cos(math.pi * it / max(steps, 1))))
        opt.zero_grad(set_to_none=True)
        e, _ = energies(u)
        e.sum().backward()
        with torch.no_grad():
            better = torch.isfinite(e) & (e < best_e * (1 - _REL_GAIN))
            best_u[better], best_e[better] = u.detach()[better], e.detach()[better]
        opt.step()
    with torch.no_grad():
        e, _ = energies(u)
        better = torch.isfinite(e) & (e < best_e * (1 - _REL_GAIN))
        best_u[better], best_e[better] = u.detach()[better], e.detach()[better]
    return best_u, best_e


def _lbfgs(energies: Callable, u0: Tensor, e0: Tensor, steps: int) -> tuple[Tensor, Tensor]:
    u = u0.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([u], lr=1.0, max_iter=steps, max_eval=int(steps * 1.25) + 1, history_size=20,
                            tolerance_grad=0.0, tolerance_change=0.0, line_search_fn="strong_wolfe")
    best = {"u": u0.clone(), "e": e0.clone()}

    def closure() -> Tensor:
        opt.zero_grad(set_to_none=True)
        e, _ = energies(u)
        with torch.no_grad():
            better = torch.isfinite(e) & (e < best["e"] * (1 - _REL_GAIN))
            best["u"][better], best["e"][better] = u.detach()[better], e.detach()[better]
        total = e.sum()
        total.backward()
        return total

    opt.step(closure)
    return best["u"], best["e"]
