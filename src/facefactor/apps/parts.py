"""Facial parts of the parts-based implicit model (Gu 2024, ch. 4): how far one part's code moves
each part of the surface (Fig. 4.18), and part editing, one part's code optimised towards a
geometric target with the other codes fixed (Gu 2024, §5.2.4, Figs. 5.11-5.13: "wider nose",
"thicker lips").

Both work on points of the model's own surface that carry a part: the vertices of a registered
mesh of the face (whose parts the store's regions give) moved onto the zero level set of the
model's SDF by Newton steps along its gradient (:func:`project_to_surface`). Moving a code moves
the level set; the new position of a surface point is its projection onto the new level set, the
nearest-point correspondence of a marching-cubes comparison without its meshing and sampling noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from facefactor.models.base import CapabilityError, Codes

__all__ = ["PART_NAMES", "project_to_surface", "part_directions", "part_motion", "disentanglement",
           "PartTarget", "part_target", "edit_part", "EditResult"]

#: The part codes of the parts model, in cascade order.
PART_NAMES = ("nose", "eyes", "mouth", "rest")


def _check_parts_model(model: Any) -> None:
    if not model.supports("implicit") or not all(p in getattr(model, "code_sizes", {}) for p in PART_NAMES):
        raise CapabilityError(f"{type(model).__name__} ({getattr(model, 'variant', '?')}) has no part codes "
                              f"{', '.join(PART_NAMES)}: parts need the parts-sdf model's 'parts' variant")


def project_to_surface(model: Any, codes: Codes, points: Any, iters: int = 8) -> Tensor:
    """Points moved onto the model's zero level set, ``p <- p - Phi(p) grad Phi / |grad Phi|^2``.

    Args:
        model: an implicit model (``sdf(points (B, P, 3) mm, codes) -> (B, P) mm``).
        codes: one face's codes.
        points: (P, 3) mm starting points (near the surface).
        iters: Newton steps.

    Returns:
        (P, 3) float32 mm.
    """
    x = torch.tensor(np.asarray(points), dtype=torch.float32)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"expected points of shape (P, 3), got {tuple(x.shape)}")
    x = x[None]
    for _ in range(int(iters)):
        x = x.detach().requires_grad_(True)
        s = model.sdf(x, codes)
        (g,) = torch.autograd.grad(s.sum(), x)
        x = x - s[..., None] * g / g.pow(2).sum(-1, keepdim=True).clamp_min(1e-8)
    return x.detach()[0]


def part_directions(codes: Codes, part: str, k: int = 3) -> tuple[Tensor, Tensor]:
    """The first ``k`` principal directions of one part's codes and their standard deviations.

    Args:
        codes: training codes (rows = faces; repeated rows count as often as they occur).
        part: a part name.

    Returns:
        ``(directions (k, L), sigma (k,))``.
    """
    z = codes.parts.get(part)
    if z is None:
        raise ValueError(f"no {part!r} codes among {sorted(codes.parts)}")
    if z.shape[0] < 2:
        raise ValueError(f"principal directions of {part!r} need >= 2 codes, got {z.shape[0]}")
    zc = z - z.mean(0)
    _, s, vt = torch.linalg.svd(zc.double(), full_matrices=False)
    k = min(int(k), vt.shape[0])
    return vt[:k].float(), (s[:k] / (z.shape[0] - 1) ** 0.5).float()


def with_part(codes: Codes, part: str, value: Tensor) -> Codes:
    """``codes`` with one part's code replaced."""
    return codes.with_(parts={**codes.parts, part: value})


def part_motion(model: Any, codes: Codes, moved: Codes, surface_points: Tensor, iters: int = 8) -> np.ndarray:
    """How far each point of the surface of ``codes`` moves when the codes become ``moved``:
    the distance to its projection onto the moved surface (mm, (P,))."""
    x1 = project_to_surface(model, moved, surface_points, iters=iters)
    return (x1 - surface_points).norm(dim=-1).numpy().astype(np.float64)


def disentanglement(model: Any, train_codes: Codes, bases: Sequence[tuple[Codes, Any]], vertex_part: Any,
                    sigma: float = 3.0, components: int = 3, iters: int = 8) -> list[dict[str, float]]:
    """Fig. 4.18, measured: per part, the mean motion of that part's surface points over the mean
    motion of the others' when its code moves by +/- ``sigma`` standard deviations along each of
    its first ``components`` principal directions (the other codes fixed).

    Args:
        model: a trained parts model.
        train_codes: the training codes (for the directions and their spread).
        bases: ``(codes of one face, its registered vertices (V, 3) mm)`` pairs.
        vertex_part: (V,) part name (or index into :data:`PART_NAMES`) of every vertex.
        sigma, components: the moves.

    Returns:
        one row per part: ``part``, ``inside_mm``, ``outside_mm``, ``ratio``, and per other part
        ``<part>_mm``.
    """
    _check_parts_model(model)
    vp = np.asarray(vertex_part)
    if vp.dtype.kind in "iu":
        vp = np.asarray(PART_NAMES)[vp]
    rows = []
    surfaces = [(c, project_to_surface(model, c, v, iters=iters)) for c, v in bases]
    for p in PART_NAMES:
        dirs, sd = part_directions(train_codes, p, components)
        motion = []
        for c, x0 in surfaces:
            for d, s in zip(dirs, sd):
                for sign in (-1.0, 1.0):
                    moved = with_part(c, p, c.parts[p] + sign * sigma * float(s) * d[None])
                    motion.append(part_motion(model, c, moved, x0, iters=iters))
        m = np.mean(motion, axis=0)
        row = {"part": p, "inside_mm": float(m[vp == p].mean()), "outside_mm": float(m[vp != p].mean())}
        row["ratio"] = row["inside_mm"] / max(row["outside_mm"], 1e-12)
        row.update({f"{q}_mm": float(m[vp == q].mean()) for q in PART_NAMES})
        rows.append(row)
    return rows


# -- part editing ---------------------------------------------------------------------------
#: Axis names of a part target (the data's frame: x across the face, y up, z out of the face).
AXES = {"x": 0, "width": 0, "y": 1, "height": 1, "z": 2, "depth": 2}


@dataclass
class PartTarget:
    """A geometric target for one part: where its surface points should go.

    Attributes:
        part: the part name.
        points: (P, 3) float32 mm, the part's surface points now.
        target: (P, 3) float32 mm, where they should be.
        description: e.g. "nose width x 1.2".
    """

    part: str
    points: Tensor
    target: Tensor
    description: str


def part_target(points: Tensor, vertex_part: Any, part: str, axis: str = "x", scale: float = 1.2) -> PartTarget:
    """Scale one part's surface points about their centroid along an axis ("wider nose": nose,
    x, 1.2; "thicker lips": mouth, y, 1.3).

    Args:
        points: (V, 3) surface points of the face (from :func:`project_to_surface`), mm.
        vertex_part: (V,) part name or index of every point.
        part: the part to edit.
        axis: "x" / "width", "y" / "height" or "z" / "depth".
        scale: the factor (> 0).

    Raises:
        ValueError: an unknown part or axis, a scale <= 0, no points of that part.
    """
    if part not in PART_NAMES:
        raise ValueError(f"part {part!r}: expected one of {', '.join(PART_NAMES)}")
    if axis not in AXES:
        raise ValueError(f"axis {axis!r}: expected one of {', '.join(AXES)}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale: expected a number > 0, got {scale}")
    vp = np.asarray(vertex_part)
    if vp.dtype.kind in "iu":
        vp = np.asarray(PART_NAMES)[vp]
    pts = torch.as_tensor(points, dtype=torch.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or vp.shape != (pts.shape[0],):
        raise ValueError(f"expected points (V, 3) and vertex_part (V,), got {tuple(pts.shape)} and {vp.shape}")
    mask = torch.as_tensor(vp == part)
    if not bool(mask.any()):
        raise ValueError(f"no points of part {part!r}")
    p = pts[mask]
    c = p.mean(0)
    k = AXES[axis]
    t = p.clone()
    t[:, k] = c[k] + scale * (p[:, k] - c[k])
    return PartTarget(part, p, t, f"{part} {'xyz'[k]} x {scale:g}")


@dataclass
class EditResult:
    """What :func:`edit_part` did.

    Attributes:
        codes: the edited codes (batch 1; only the edited part's code differs).
        history: the loss per step.
        target_before_mm, target_after_mm: mean |Phi| (mm) of the target points before and after
            (0: the surface passes through the target).
        motion_part_mm, motion_other_mm: mean motion (mm) of the edited part's and of the other
            parts' surface points (:func:`part_motion`).
        motion_by_part_mm: per part, its points' mean motion.
        description: the target.
    """

    codes: Codes
    history: list[float]
    target_before_mm: float
    target_after_mm: float
    motion_part_mm: float
    motion_other_mm: float
    motion_by_part_mm: dict[str, float]
    description: str


def edit_part(model: Any, codes: Codes, surface_points: Tensor, vertex_part: Any, target: PartTarget,
              steps: int = 200, lr: float = 0.01, reg: float = 1e-3, iters: int = 8) -> EditResult:
    """Optimise one part's code so that the surface passes through the target points, every other
    code fixed and the network frozen: ``min_z mean Phi(t | z_part, others)^2 + reg |z - z_0|^2 / sigma^2``
    (mm; ``sigma`` the model's per-entry prior spread of that code, so ``reg`` weighs the move in
    standard deviations).

    Args:
        model: a trained parts model.
        codes: the face's codes (batch 1).
        surface_points: (V, 3) its surface points (:func:`project_to_surface`), mm.
        vertex_part: (V,) part of every point.
        target: from :func:`part_target`.
        steps, lr: Adam on the part code.
        reg: weight of the move's squared length in prior standard deviations.

    Returns:
        an :class:`EditResult`.
    """
    _check_parts_model(model)
    if codes.batch_size != 1:
        raise ValueError(f"edit_part takes the codes of one face, got a batch of {codes.batch_size}")
    if steps < 1 or not lr > 0 or reg < 0:
        raise ValueError(f"edit_part: expected steps >= 1, lr > 0 and reg >= 0, got {steps}, {lr}, {reg}")
    p = target.part
    z0 = codes.parts[p].detach()
    sd = model.get_buffer(f"code_std_{p}").detach().clamp_min(1e-6)
    z = z0.clone().requires_grad_(True)
    t = target.target[None]
    params = [q for q in model.parameters() if q.requires_grad]
    for q in params:
        q.requires_grad_(False)
    opt = torch.optim.Adam([z], lr=lr)
    history: list[float] = []

    def loss_of(zz: Tensor) -> tuple[Tensor, Tensor]:
        s = model.sdf(t, with_part(codes, p, zz))
        return s.pow(2).mean() + reg * ((zz - z0) / sd).pow(2).sum(), s

    try:
        with torch.no_grad():
            before = float(model.sdf(t, codes).abs().mean())
        for _ in range(int(steps)):
            value, _ = loss_of(z)
            opt.zero_grad(set_to_none=True)
            value.backward()
            opt.step()
            history.append(float(value.detach()))
    finally:
        for q in params:
            q.requires_grad_(True)
    edited = with_part(codes, p, z.detach())
    with torch.no_grad():
        after = float(model.sdf(t, edited).abs().mean())
    m = part_motion(model, codes, edited, torch.as_tensor(surface_points, dtype=torch.float32), iters=iters)
    vp = np.asarray(vertex_part)
    if vp.dtype.kind in "iu":
        vp = np.asarray(PART_NAMES)[vp]
    by_part = {q: float(m[vp == q].mean()) for q in PART_NAMES if (vp == q).any()}
    return EditResult(edited, history, before, after, float(m[vp == p].mean()), float(m[vp != p].mean()),
                      by_part, target.description)
