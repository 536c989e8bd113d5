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
