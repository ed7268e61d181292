"""Losses of the parts-based implicit face model (Gu 2024, §4.1.2 and §4.1.5).

All in the model's normalised units (the unit ball of the data), means over the batch:

- eq. (4.3)  L_SDF = lambda_Eik mean | ||grad Phi(p)|| - 1 |  +  lambda_normal mean (1 - cos(grad Phi(p), n(p)))
  (the Eikonal term over every sample, the normal term over the surface samples, whose normals
  are known);
- eq. (4.8)  L_rec = L_SDF + lambda_gt mean |Phi(p) - s|;
- eq. (4.9)  L_reg = sum_j mean(z_j^2) over the codes j (the mean squared entry, the convention
  that lambda_reg = 1e6 of §4.2.3 comes with in DIF-Net / ImFace);
- eq. (4.10) L_lmk = lambda_dl sum_j mean |D_{<=j}(p_lmk) - p_lmk^{T,j}|  +  lambda_gl sum_j mean |G(z_j) - p_lmk^j|:
  the face's landmarks carried through the cascade up to module j against their target after j
  (:func:`landmark_targets`), and each module's Landmarks-Net against the landmarks of the face
  that enters it;
- eq. (4.11) L = L_rec + L_lmk + lambda_reg L_reg;
- the dense form of the landmark deformation term (``region_deform``, not in the thesis): the
  registered vertices of a training face carried through the cascade against the same per-module
  targets, each vertex by the part it lies in (:func:`region_stage_groups`): the sequential swap
  targets of §4.1.4 (after NoseNet the template's nose, the rest unchanged, ...) everywhere on the
  face, not at five landmarks per part only.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import Tensor

__all__ = ["eikonal_loss", "normal_loss", "sdf_l1_loss", "latent_reg_loss", "landmark_targets",
           "landmark_stage_groups", "region_stage_groups", "parts_sdf_loss"]

#: The part codes in the order of a vertex's part index (as ``parts_sdf_train.PART_CODE_NAMES``).
_PARTS = ("nose", "eyes", "mouth", "rest")


def eikonal_loss(grad: Tensor) -> Tensor:
    """mean | ||g|| - 1 | of gradients (..., 3)."""
    return (grad.norm(dim=-1) - 1).abs().mean()


def normal_loss(grad: Tensor, normals: Tensor, mask: Tensor) -> Tensor:
    """mean over ``mask`` of 1 - cos(g, n); 0 when the mask is empty.

    Args:
        grad, normals: (..., 3).
        mask: (...) bool, where the normals are known.
    """
    if not bool(mask.any()):
        return grad.sum() * 0
    cos = torch.nn.functional.cosine_similarity(grad[mask], normals[mask], dim=-1)
    return (1 - cos).mean()


def sdf_l1_loss(pred: Tensor, target: Tensor) -> Tensor:
    """mean |Phi(p) - s|."""
    return (pred - target).abs().mean()


def latent_reg_loss(codes: Mapping[str, Tensor]) -> Tensor:
    """sum over codes of the mean squared entry (eq. 4.9)."""
    return sum(z.pow(2).mean() for z in codes.values())  # type: ignore[return-value]


def landmark_stage_groups(stages: tuple[str, ...], stage_landmarks: Mapping[str, list[int]], num_landmarks: int,
                          mode: str) -> list[int]:
    """For each landmark, the module after which it must sit on the template.

    With per-part landmarks, a landmark of the nose set reaches the template after NoseNet, of the
    eyes set after EyesNet and so on (§4.1.4: the sequential swap targets have the template's
    nose, then eyes, then mouth); every other landmark (and all of them with global landmarks, or
    in the ImFace-like variant) after the last module.
    """
    last = len(stages) - 1
    groups = [last] * num_landmarks
    if mode == "parts":
        for j, s in enumerate(stages):
            if s in ("expression", "identity"):
                continue
            for i in stage_landmarks[s]:
                groups[i] = min(groups[i], j)
    return groups


def region_stage_groups(stages: tuple[str, ...], part: Tensor) -> Tensor:
    """For each vertex (its part index into nose, eyes, mouth, rest), the module after which it
    must sit on the template: its part's module in the parts variant; the last module otherwise
    (the rest's module is the last one in the parts variant too).

    Args:
        stages: the cascade's module names.
        part: (...) int64 part indices.

    Returns:
        (...) int64 module indices.
    """
    last = len(stages) - 1
    table = torch.tensor([stages.index(p) if p in stages else last for p in _PARTS], device=part.device)
    return table[part]


def landmark_targets(neutral: Tensor, template: Tensor, groups: list[int], stage: int, has_expression: bool) -> Tensor:
    """Where the landmarks should be after module ``stage``.

    After ExpNet (stage 0 when ``has_expression``): the subject's neutral landmarks. After part
    module j: the template's for landmarks whose group is <= j, the neutral face's for the rest.

    Args:
        neutral: (B, K, 3) the neutral face's landmarks (for a neutral input, its own).
        template: (K, 3) the template's.
        groups: (K,) from :func:`landmark_stage_groups`.
        stage: module index.
        has_expression: the cascade starts with ExpNet.

    Returns:
        (B, K, 3).
    """
    if has_expression and stage == 0:
        return neutral
    done = torch.tensor([g <= stage for g in groups], device=neutral.device)
    return torch.where(done[None, :, None], template.to(neutral)[None], neutral)


def parts_sdf_loss(model: Any, codes: Mapping[str, Tensor], batch: Mapping[str, Tensor], weights: Any,
                   with_landmarks: bool = True) -> tuple[Tensor, dict[str, Tensor]]:
    """The total loss eq. (4.11) of a batch of faces.

    Args:
        model: a :class:`~facefactor.models.parts_sdf.PartsSdf`.
        codes: name -> (B, L) the batch's codes.
        batch: ``points`` (B, P, 3) mm, ``sdf`` (B, P) mm, ``normals`` (B, P, 3), ``surface``
            (B, P) bool; with landmarks also ``landmarks`` (B, K, 3) mm (the input face's, in the
            order of ``model.landmark_ids``), ``landmarks_neutral`` (B, K, 3) mm and
            ``has_landmarks`` (B,) bool.
        weights: a :class:`~facefactor.models.parts_sdf.LossConfig`.
        with_landmarks: add L_lmk (needs the landmark entries).

    Returns:
        ``(loss, logs)``.
    """
    scale = model.scale
    x = model.normalise(batch["points"]).detach().requires_grad_(True)
    P = x.shape[1]
    use_lmk = with_landmarks and bool(model.stages) and "landmarks" in batch
    use_region = (with_landmarks and bool(model.stages) and "region_points" in batch
                  and getattr(weights, "region_deform", 0.0) > 0)
    query = [x]
    if use_lmk:
        lmk_in = model.normalise(batch["landmarks"])
        query.append(lmk_in)
    K = query[-1].shape[1] if use_lmk else 0
    if use_region:
        query.append(model.normalise(batch["region_points"]))
    tr = model.trace(torch.cat(query, dim=1) if len(query) > 1 else x, dict(codes))
    sdf = tr.sdf[:, :P]
    (grad,) = torch.autograd.grad(sdf.sum(), x, create_graph=True)
    l_sdf = sdf_l1_loss(sdf, batch["sdf"] / scale)
    l_eik = eikonal_loss(grad)
    l_normal = normal_loss(grad, batch["normals"], batch["surface"].bool())
    l_reg = latent_reg_loss(codes)
    loss = weights.sdf * l_sdf + weights.eikonal * l_eik + weights.normal * l_normal + weights.reg * l_reg
    logs: dict[str, Tensor] = {"sdf_l1_mm": (l_sdf * scale).detach(), "eikonal": l_eik.detach(),
                               "normal": l_normal.detach(), "reg": l_reg.detach()}
    if use_lmk:
        has = batch["has_landmarks"].bool()
        neutral = model.normalise(batch["landmarks_neutral"])
        groups = landmark_stage_groups(model.stages, model.stage_landmarks, len(model.landmark_ids),
                                       model.net.landmarks)
        has_exp = model.stages[0] == "expression"
        l_dl = x.new_zeros(())
        l_gl = x.new_zeros(())
        entering = lmk_in
        if bool(has.any()):
            for j, s in enumerate(model.stages):
                target = landmark_targets(neutral, model.template_landmarks, groups, j, has_exp)
                moved = tr.points[j][:, P:P + K]
                l_dl = l_dl + (moved - target)[has].abs().mean()
                ids = model.stage_landmarks[s]
                l_gl = l_gl + (tr.landmarks[s] - entering[:, ids])[has].abs().mean()
                entering = target
        loss = loss + weights.landmark_deform * l_dl + weights.landmark_gen * l_gl
        logs["landmark_deform_mm"] = (l_dl * scale / len(model.stages)).detach()
        logs["landmark_gen_mm"] = (l_gl * scale / len(model.stages)).detach()
    if use_region:
        # the sequential targets of every drawn vertex: after ExpNet its neutral position, after a
        # part module the template's for the vertices of that part (and of the parts before it)
        neutral = model.normalise(batch["region_neutral"])
        template = model.normalise(batch["region_template"])
        groups = region_stage_groups(model.stages, batch["region_part"])  # (B, R)
        has_exp = model.stages[0] == "expression"
        l_rd = x.new_zeros(())
        for j in range(len(model.stages)):
            target = neutral if has_exp and j == 0 else torch.where((groups <= j)[..., None], template, neutral)
            l_rd = l_rd + (tr.points[j][:, P + K:] - target).abs().mean()
        loss = loss + weights.region_deform * l_rd
        logs["region_deform_mm"] = (l_rd * scale / len(model.stages)).detach()
    return loss, logs
