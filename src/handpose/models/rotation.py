"""Rotation representations used by the regressor (the continuous 6D representation of Zhou et al. 2019)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def rot6d_to_matrix(x: Tensor) -> Tensor:
    """``(B, 6)`` → ``(B, 3, 3)`` rotation matrices by Gram–Schmidt on the two 3-vectors (columns of the result)."""
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


#: Canonical indices of the wrist and the bases (MCP joints) of the index, middle, ring and little fingers.
PALM_FRAME_JOINTS = (0, 5, 9, 13, 17)


def palm_frame(joints: Tensor) -> Tensor:
    """``(..., 21, 3)`` joints (canonical order) → ``(..., 3, 3)``: an orthonormal frame of the palm (columns).

    The first axis runs along the palm: the sum of the four wrist → finger-base vectors (index to little); the
    second across it: index base minus little base, made orthogonal to the first (Gram–Schmidt, as
    :func:`rot6d_to_matrix`); the third is their cross product. The thumb is left out: its first keypoint moves
    with the thumb's own (carpometacarpal) articulation, the four finger bases far less. A rotation of the joints
    about any point turns the frame with them: ``palm_frame(joints @ R.T) = R @ palm_frame(joints)``.
    """
    wrist, index, middle, ring, little = (joints[..., i, :] for i in PALM_FRAME_JOINTS)
    along = index + middle + ring + little - 4.0 * wrist
    return rot6d_to_matrix(torch.cat([along, index - little], dim=-1))


def rotation_between_palms(template: Tensor, joints: Tensor) -> Tensor:
    """``(21, 3)`` template joints and ``(..., 21, 3)`` joints → ``(..., 3, 3)``: the rotation that turns the
    template's palm frame onto that of ``joints`` (``R = F_joints F_templateᵀ``). Exact for a turned copy of the
    template; differentiable, and built from normalisations and cross products only (exports to ONNX)."""
    return palm_frame(joints) @ palm_frame(template).transpose(-1, -2)


def matrix_to_rot6d(rotation: Tensor) -> Tensor:
    """``(..., 3, 3)`` → ``(..., 6)``: the first two columns, the inverse of :func:`rot6d_to_matrix` on rotations."""
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)


def mean_orientation(reference: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The mean rotation that turns ``reference`` ``(J, 3)`` onto each of ``poses`` ``(N, J, 3)`` about the origin.

    Per pose, the least-squares rotation ``R_i = argmin Σ_j ‖R r_j − p_ij‖²`` (Kabsch 1976, no centring: both are
    root-relative, and the prior turns its hand about the root); then their chordal L2 mean
    (``scipy.spatial.transform.Rotation.mean``). Returns ``(3, 3)`` float64.
    """
    from scipy.spatial.transform import Rotation

    reference, poses = np.asarray(reference, np.float64), np.asarray(poses, np.float64)
    if reference.ndim != 2 or reference.shape[1] != 3 or poses.ndim != 3 or poses.shape[1:] != reference.shape:
        raise ValueError(f"mean_orientation: reference must be (J, 3) and poses (N, J, 3), got {reference.shape} and "
                         f"{poses.shape}")  # fmt: skip
    if len(poses) == 0:
        raise ValueError("mean_orientation: no poses to average")
    u, _, vt = np.linalg.svd(np.einsum("jk,njl->nkl", reference, poses))  # H_i = Σ_j r_j p_ijᵀ = U S Vᵀ
    d = np.sign(np.linalg.det(np.einsum("nkl,nlm->nkm", vt.transpose(0, 2, 1), u.transpose(0, 2, 1))))
    fix = np.ones((len(poses), 3))
    fix[:, 2] = np.where(d == 0, 1.0, d)  # no reflection
    rotations = np.einsum("nkl,nk,nmk->nlm", vt, fix, u)  # R_i = V diag(1, 1, d) Uᵀ
    return Rotation.from_matrix(rotations).mean().as_matrix()
