"""Evaluation protocols: how a prediction is aligned to the ground truth before the error is measured.

Each benchmark reports errors after a different alignment: root-relative (wrist or palm root) and root-relative with
the ground-truth length of one bone, both as in the released evaluation code of Zimmermann & Brox, "Learning to
Estimate 3D Hand Pose from Single RGB Images" (ICCV 2017, ``hand3d``'s ``EvalUtil``, used on STB and RHD); similarity
Procrustes (Umeyama 1991; the PA-MPJPE of the FreiHAND and HO-3D evaluations); fingertip-centroid alignment for
Dexter+Object and EgoDexter, where only the five tips are annotated (Minimal-Hand-pytorch's evaluation); and raw
original-image pixel errors for 2D data. :func:`align` applies one of them and returns tensors that
:mod:`handpose.metrics.functional` then measures without further knowledge of the protocol.

Two masks, two jobs:

* ``valid`` — the **annotated** ground-truth joints (a label exists, seen or not). Only these drive the alignment:
  the root, the scale bone, the Procrustes fit and the tip centroid come from annotated joints.
* ``counted`` — the joints whose error is **counted** (default: the annotated ones). RHD's standard protocol counts
  only the visible keypoints, while the ground-truth root it aligns with is annotated in 3D even when it is hidden;
  pass ``counted = visible`` for it and every dominant test hand stays in the evaluation.

A frame is *alignable* when its annotated joints are enough for the protocol (the ground-truth root and scale bone
annotated, at least 3 annotated joints for Procrustes, at least ``min_valid_tips`` annotated tips). The mask
:func:`align` returns is ``counted & valid & alignable``; frames left with no joint in it (not alignable, or nothing
counted) are the *skipped* frames of :func:`handpose.metrics.evaluate` and the metric classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from handpose.hand.skeleton import FINGERTIPS, MIDDLE_MCP, MIDDLE_PIP, ROOT

#: Named scale bones as (joint a, joint b): the middle finger's MCP–PIP bone (Zimmermann & Brox's ``hand3d``, which
#: normalises every hand by it) and wrist–middle MCP (BiHand, Minimal-Hand).
SCALE_BONES: dict[str, tuple[int, int]] = {"mcp_pip": (MIDDLE_MCP, MIDDLE_PIP), "wrist_mcp": (ROOT, MIDDLE_MCP)}
#: Named roots: the wrist, or the palm centre ½(wrist + middle MCP) that STB annotates and ``hand3d`` evaluates RHD
#: with.
ROOTS: tuple[str, ...] = ("wrist", "palm")

# Fewest annotated joints a frame needs for a similarity fit that is not trivially exact (2 points fit exactly).
_MIN_PROCRUSTES_JOINTS = 3
# Below this a length is treated as zero, so a collapsed prediction is left unscaled instead of divided by ~0.
_EPS = 1e-9


@dataclass(frozen=True)
class Protocol:
    """One entry of :data:`PROTOCOLS`: what it does and which reference it follows, the coordinate dimension it
    accepts, its units, its options and their defaults."""

    description: str
    dim: int
    units: str
    options: dict[str, Any] = field(default_factory=dict)


PROTOCOLS: dict[str, Protocol] = {
    "root_relative": Protocol(
        "Zimmermann & Brox (ICCV 2017) hand3d EvalUtil: the prediction is translated so its root (wrist, palm centre "
        "or a joint index) lies on the ground-truth root, which must be annotated; the error is counted on the "
        "counted joints (annotated, or only the visible ones for RHD); per-joint mean/median EPE, PCK at each "
        "threshold and AUC as the trapezoid normalised by the threshold range, each averaged over joints",
        dim=3,
        units="mm",
        options={"root": "wrist"},
    ),
    "root_scale": Protocol(
        "Zimmermann & Brox (ICCV 2017) hand3d EvalUtil with the ground-truth scale: root-relative as root_relative "
        "(prediction root onto the annotated ground-truth root), then the prediction is rescaled so its scale bone "
        "(default middle MCP-PIP) has the annotated ground-truth length; counted joints and summary as root_relative",
        dim=3,
        units="mm",
        options={"root": "wrist", "scale_bone": "mcp_pip"},
    ),
    "procrustes": Protocol(
        "Umeyama (1991) similarity alignment (rotation, uniform scale, translation) of the prediction onto the "
        "ground truth, fitted on the annotated joints (at least 3), then the error of the counted joints: the "
        "PA-MPJPE of the FreiHAND and HO-3D evaluations; no root is used",
        dim=3,
        units="mm",
    ),
    "tips": Protocol(
        "Minimal-Hand-pytorch's Dexter+Object / EgoDexter evaluation: fingertips only; the prediction's tips are moved "
        "onto the centroid of the annotated ground-truth tips and scaled to their mean spread around it (no root); "
        "frames with fewer than min_valid_tips (2) annotated tips are skipped; counted tips only",
        dim=3,
        units="mm",
        options={"scale": True, "min_valid_tips": 2},
    ),
    "pixel2d": Protocol(
        "2D end-point error in original-image pixels with no alignment and no root, PCK over 0-30 px (mmpose's EPE "
        "convention; the MPII+NZSL curves of Boukhayma et al., CVPR 2019); counted joints only",
        dim=2,
        units="px",
    ),
}


def protocol_spec(protocol: str) -> Protocol:
    """The :data:`PROTOCOLS` entry for ``protocol``, or a ``ValueError`` listing the known names."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown evaluation protocol {protocol!r}; choose one of {sorted(PROTOCOLS)}")
    return PROTOCOLS[protocol]


def resolve_options(protocol: str, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Merge ``options`` over the protocol's defaults, rejecting names the protocol does not take."""
    spec = protocol_spec(protocol)
    options = dict(options or {})
    unknown = sorted(set(options) - set(spec.options))
    if unknown:
        allowed = sorted(spec.options) or "none"
        raise ValueError(f"protocol {protocol!r} takes no option(s) {unknown}; allowed options: {allowed}")
    return {**spec.options, **options}


def applicable_protocols(dim: int, tips_only: bool = False) -> list[str]:
    """Protocols worth reporting for data of this kind, in reporting order.

    3D with all joints → ``root_relative``, ``root_scale``, ``procrustes``; 3D with fingertips only (D+O, EgoDexter)
    → ``tips``; 2D (MPII+NZSL, or any 2D evaluation) → ``pixel2d``.
    """
    if dim == 2:
        return ["pixel2d"]
    if dim == 3:
        return ["tips"] if tips_only else ["root_relative", "root_scale", "procrustes"]
    raise ValueError(f"applicable_protocols: dim must be 2 or 3, got {dim!r}")


def output_joints(protocol: str, num_joints: int) -> list[int]:
    """Indices (into the input's joints) of the joints a protocol evaluates: the fingertips for ``tips``, else all."""
    protocol_spec(protocol)
    if protocol == "tips":
        if num_joints == len(FINGERTIPS):
            return list(range(num_joints))  # already tips only, in thumb → pinky order
        if num_joints != 21:
            raise ValueError(
                f"protocol 'tips' needs 21 canonical joints or 5 fingertips (thumb → pinky), got {num_joints} joints"
            )
        return list(FINGERTIPS)
    return list(range(num_joints))


def _as_mask(mask: Any, shape: tuple[int, ...], device: torch.device, name: str, protocol: str) -> Tensor:
    """An ``(N, J)`` bool mask on ``device`` (None → all True), or a ``ValueError`` naming ``name``."""
    if mask is None:
        return torch.ones(shape, dtype=torch.bool, device=device)
    mask = torch.as_tensor(mask, device=device)
    if mask.shape != shape:
        raise ValueError(
            f"align({protocol!r}): {name} must have shape (N, J) = {tuple(shape)}, got {tuple(mask.shape)}"
        )
    return mask != 0


def _as_inputs(
    pred: Any, gt: Any, valid: Any, counted: Any, dim: int, protocol: str
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Convert to float64/bool tensors on pred's device and check shapes, dimension and finiteness."""
    pred = torch.as_tensor(pred).detach()
    gt = torch.as_tensor(gt, device=pred.device).detach()
    if pred.ndim != 3 or pred.shape != gt.shape:
        raise ValueError(
            f"align({protocol!r}): pred and gt must both be (N, J, D), got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    if pred.shape[-1] != dim:
        raise ValueError(
            f"align({protocol!r}): protocol works on {dim}D coordinates but inputs have D={pred.shape[-1]}; "
            f"use {applicable_protocols(pred.shape[-1]) if pred.shape[-1] in (2, 3) else 'D=2 or 3'}"
        )
    shape = tuple(pred.shape[:2])
    valid = _as_mask(valid, shape, pred.device, "valid", protocol)
    counted = valid if counted is None else _as_mask(counted, shape, pred.device, "counted", protocol)
    pred, gt = pred.double(), gt.double()
    if not torch.isfinite(gt[valid]).all():
        raise ValueError(
            f"align({protocol!r}): ground truth is NaN/inf at joints marked valid; mark missing joints invalid in "
            f"the dataset reader (e.g. D+O's z = 32001 tips) instead of leaving NaN in valid joints"
        )
    return pred, gt, valid, counted


def _check_index(index: int, num_joints: int, what: str) -> int:
    if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < num_joints:
        raise ValueError(f"{what}: joint index must be an int in [0, {num_joints}), got {index!r}")
    return index


def _root(x: Tensor, valid: Tensor, root: str | int) -> tuple[Tensor, Tensor]:
    """Root position ``(N, 1, D)`` and whether the ground truth annotates it ``(N,)`` for a root spec."""
    num_joints = x.shape[1]
    if root == "wrist":
        root = ROOT
    if root == "palm":
        _check_index(MIDDLE_MCP, num_joints, "option root='palm' (needs joints 0 and 9)")
        return 0.5 * (x[:, [ROOT]] + x[:, [MIDDLE_MCP]]), valid[:, ROOT] & valid[:, MIDDLE_MCP]
    if isinstance(root, str):
        raise ValueError(f"option root must be one of {list(ROOTS)} or a joint index, got {root!r}")
    root = _check_index(root, num_joints, "option root")
    return x[:, [root]], valid[:, root]


# Each aligner below takes the annotated mask ``valid`` and returns (pred_aligned, gt_aligned, alignable) with
# ``alignable`` the (N,) frames whose annotated joints define the alignment; :func:`align` applies the counted mask.


def _root_relative(pred: Tensor, gt: Tensor, valid: Tensor, root: str | int) -> tuple[Tensor, Tensor, Tensor]:
    pred_root, _ = _root(pred, valid, root)
    gt_root, has_root = _root(gt, valid, root)
    return pred - pred_root, gt - gt_root, has_root


def _bone_length(x: Tensor, bone: tuple[int, int]) -> Tensor:
    return torch.linalg.vector_norm(x[:, bone[0]] - x[:, bone[1]], dim=-1)


def _root_scale(
    pred: Tensor, gt: Tensor, valid: Tensor, root: str | int, scale_bone: str | tuple[int, int] | list[int]
) -> tuple[Tensor, Tensor, Tensor]:
    if isinstance(scale_bone, str):
        if scale_bone not in SCALE_BONES:
            raise ValueError(
                f"option scale_bone must be one of {sorted(SCALE_BONES)} or a (joint, joint) pair, got {scale_bone!r}"
            )
        bone = SCALE_BONES[scale_bone]
    else:
        if len(scale_bone) != 2:
            raise ValueError(f"option scale_bone must be a name or a (joint, joint) pair, got {scale_bone!r}")
        bone = tuple(scale_bone)
    for j in bone:
        _check_index(j, pred.shape[1], f"option scale_bone={scale_bone!r}")
    pred, gt, has_root = _root_relative(pred, gt, valid, root)
    gt_len, pred_len = _bone_length(gt, bone), _bone_length(pred, bone)
    # A collapsed predicted bone cannot be rescaled; leave it as is (its error stays large) rather than blow it up.
    scale = torch.where(pred_len > _EPS, gt_len / pred_len.clamp_min(_EPS), 1.0)
    has_bone = valid[:, bone[0]] & valid[:, bone[1]] & (gt_len > _EPS)
    return pred * scale[:, None, None], gt, has_root & has_bone


def proper_rotation(cov: Tensor) -> tuple[Tensor, Tensor]:
    """The proper rotation ``R`` (det = +1) that best turns ``x`` onto ``y`` given their cross-covariance
    ``cov = Σ y xᵀ`` ``(N, D, D)`` (Kabsch; Umeyama 1991), and the singular values of ``cov`` with the last one's sign
    flipped where ``R`` needed it (their sum is ``tr(R covᵀ)``, the numerator of Umeyama's scale)."""
    u, s, vh = torch.linalg.svd(cov)
    # Flip the last singular direction when U·Vᵀ is a reflection, so R is a proper rotation (det = +1).
    sign = torch.sign(torch.linalg.det(u @ vh))
    sign = torch.where(sign == 0, 1.0, sign)
    fix = torch.ones_like(s)
    fix[:, -1] = sign
    return u @ torch.diag_embed(fix) @ vh, s * fix


def _procrustes(pred: Tensor, gt: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Umeyama similarity fit of pred onto gt over each frame's annotated joints, proper rotations only."""
    w = valid.double().unsqueeze(-1)  # (N, J, 1)
    n = w.sum(dim=1, keepdim=True).clamp_min(1.0)  # (N, 1, 1)
    pred_v, gt_v = torch.where(valid.unsqueeze(-1), pred, 0.0), torch.where(valid.unsqueeze(-1), gt, 0.0)
    mu_p, mu_g = pred_v.sum(dim=1, keepdim=True) / n, gt_v.sum(dim=1, keepdim=True) / n
    x, y = (pred_v - mu_p) * w, (gt_v - mu_g) * w  # unannotated rows are exactly zero
    rot, signed = proper_rotation(y.transpose(1, 2) @ x / n)  # Σ_yx of Umeyama (1991)
    var_p = (x**2).sum(dim=(1, 2)) / n.view(-1)
    scale = torch.where(var_p > _EPS, signed.sum(dim=-1) / var_p.clamp_min(_EPS), 1.0)
    aligned = scale[:, None, None] * (pred - mu_p) @ rot.transpose(1, 2) + mu_g
    return aligned, gt, valid.sum(dim=1) >= _MIN_PROCRUSTES_JOINTS


def _tips(pred: Tensor, gt: Tensor, valid: Tensor, scale: bool, min_valid_tips: int) -> tuple[Tensor, Tensor, Tensor]:
    """Centroid (and spread) alignment on the annotated fingertips, per frame (Minimal-Hand-pytorch's D+O/ED
    protocol); ``pred``, ``gt`` and ``valid`` are already restricted to the five tips."""
    if not isinstance(min_valid_tips, int) or isinstance(min_valid_tips, bool) or min_valid_tips < 1:
        raise ValueError(f"option min_valid_tips must be a positive int, got {min_valid_tips!r}")
    w = valid.double().unsqueeze(-1)
    n = w.sum(dim=1, keepdim=True).clamp_min(1.0)
    pred_v, gt_v = torch.where(valid.unsqueeze(-1), pred, 0.0), torch.where(valid.unsqueeze(-1), gt, 0.0)
    c_p, c_g = pred_v.sum(dim=1, keepdim=True) / n, gt_v.sum(dim=1, keepdim=True) / n
    aligned = pred - c_p
    if scale:
        spread_p = torch.where(valid, torch.linalg.vector_norm(aligned, dim=-1), 0.0).sum(dim=1) / n.view(-1)
        spread_g = (torch.linalg.vector_norm(gt_v - c_g, dim=-1) * valid).sum(dim=1) / n.view(-1)
        ratio = torch.where(spread_p > _EPS, spread_g / spread_p.clamp_min(_EPS), 1.0)
        aligned = aligned * ratio[:, None, None]
    return aligned + c_g, gt, valid.sum(dim=1) >= min_valid_tips


def align(
    pred: Any,
    gt: Any,
    valid: Any = None,
    protocol: str = "root_relative",
    counted: Any = None,
    **options: Any,
) -> tuple[Tensor, Tensor, Tensor]:
    """Align a prediction to the ground truth under an evaluation protocol.

    Args:
        pred, gt: ``(N, J, D)`` joints, torch or numpy — mm for 3D protocols, original-image px for ``pixel2d``.
            ``J`` is 21 (canonical order); ``tips`` also accepts the 5 fingertips alone.
        valid: ``(N, J)`` bool (or 0/1) mask of **annotated** ground-truth joints; None means all annotated. Only
            annotated joints define the alignment (root, scale bone, Procrustes fit, tip centroid). Unannotated
            ground truth may hold anything, NaN included.
        protocol: a key of :data:`PROTOCOLS`.
        counted: ``(N, J)`` bool (or 0/1) mask of the joints whose error is **counted**, e.g. RHD's visible
            keypoints; None means the annotated ones (``valid``). Only ``counted & valid`` joints are counted.
        **options: protocol options (see each entry's ``options``): ``root`` = ``"wrist"`` | ``"palm"`` | index;
            ``scale_bone`` = ``"mcp_pip"`` (joints 9–10) | ``"wrist_mcp"`` (0–9) | (a, b); ``tips``: ``scale``
            (False = translation only, as HR) and ``min_valid_tips``.

    Returns:
        ``(pred_aligned, gt_aligned, mask)`` float64/bool on pred's device, ``(N, J', D)`` and ``(N, J')`` with
        ``J' = 5`` for ``tips`` (see :func:`output_joints`) and ``J`` otherwise. ``mask = counted & valid &
        alignable``, where a frame is alignable when its *annotated* joints define the protocol's alignment (the
        ground-truth root and scale bone annotated, at least 3 annotated joints for ``procrustes``, at least
        ``min_valid_tips`` annotated tips for ``tips``; always for ``pixel2d``). Frames the protocol cannot align
        have an all-False mask.
    """
    spec = protocol_spec(protocol)
    opts = resolve_options(protocol, options)
    pred, gt, valid, counted = _as_inputs(pred, gt, valid, counted, spec.dim, protocol)
    if protocol == "root_relative":
        pred, gt, alignable = _root_relative(pred, gt, valid, opts["root"])
    elif protocol == "root_scale":
        pred, gt, alignable = _root_scale(pred, gt, valid, opts["root"], opts["scale_bone"])
    elif protocol == "procrustes":
        pred, gt, alignable = _procrustes(pred, gt, valid)
    elif protocol == "tips":
        tips = output_joints("tips", pred.shape[1])
        pred, gt, valid, counted = pred[:, tips], gt[:, tips], valid[:, tips], counted[:, tips]
        pred, gt, alignable = _tips(pred, gt, valid, bool(opts["scale"]), opts["min_valid_tips"])
    else:  # pixel2d: the caller has already mapped predictions to original-image pixels
        alignable = torch.ones(pred.shape[0], dtype=torch.bool, device=pred.device)
    return pred, gt, counted & valid & alignable.unsqueeze(1)
