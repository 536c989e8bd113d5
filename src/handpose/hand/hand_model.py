"""The hand-model layer: MANO linear blend skinning → 21 canonical joints and the mesh, in millimetres.

One layer serves the official MANO file and the embedded procedural model: both are dicts of MANO-format arrays
(:mod:`handpose.hand.mano_io`), skinned with smplx's ``lbs`` (the same machinery ``smplx.MANO`` uses).

Fingertip convention: MANO has 16 joints; the five fingertips are mesh vertices. For the official MANO right hand we
use the smplx/HaMeR vertices thumb 744, index 320, middle 443, ring 554, pinky 671 (smplx's ``VERTEX_IDS["mano"]``);
the embedded model records its own in ``tip_vertex_ids``. The ids in use are kept in the ``tip_vertex_ids`` buffer and
in :attr:`HandModel.description`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from smplx.lbs import batch_rodrigues, lbs
from torch import Tensor, nn

from handpose.errors import ConfigError
from handpose.hand.mano_io import HandModelFileError, load_mano_file, validate_arrays
from handpose.hand.skeleton import MANO_TO_CANONICAL

#: smplx / HaMeR fingertip vertices of the official MANO right hand, order thumb, index, middle, ring, pinky.
MANO_TIP_VERTEX_IDS = (744, 320, 443, 554, 671)
NUM_BETAS = 10


@dataclass
class HandModelOutput:
    """``joints`` (B, 21, 3) mm canonical order; ``vertices`` (B, V, 3) mm; ``joints16`` (B, 16, 3) mm MANO order;
    ``full_pose`` (B, 48) axis-angle (global + 15 joints) when the pose was given as axis-angle, else None."""

    joints: Tensor
    vertices: Tensor
    joints16: Tensor
    full_pose: Tensor | None = None


def load_hand_model_arrays(source: str = "embedded", path: str | None = None) -> dict[str, Any]:
    """MANO-format arrays from ``source`` = ``"embedded"`` (procedural, built in memory) or ``"mano"`` (file at ``path``)."""
    if source == "embedded":
        from handpose.hand.embedded import build_embedded_model

        data = build_embedded_model()
        validate_arrays(data, source="embedded hand model")
        return data
    if source == "mano":
        if not path:
            raise HandModelFileError(
                "hand_model.source=mano needs hand_model.path=/path/to/MANO_RIGHT.pkl "
                "(download from https://mano.is.tue.mpg.de), or use the embedded model (hand_model=embedded)"
            )
        return load_mano_file(path)
    raise ConfigError(f"hand_model.source must be 'embedded' or 'mano', got {source!r} (pick the config group "
                      "hand_model=embedded or hand_model=mano)")


class HandModel(nn.Module):
    """MANO-style hand layer with typed, primitive arguments (Hydra- and checkpoint-friendly).

    Args:
        source: ``"embedded"`` or ``"mano"``.
        path: MANO ``.pkl``/``.npz`` (``source="mano"`` only).
        use_pca: hand pose given as ``num_pca_comps`` PCA coefficients (else the full 45-d axis-angle).
        num_pca_comps: number of PCA components (≤ 45).
        flat_hand_mean: if False the model's ``hands_mean`` is added to the hand pose (zero pose = mean pose, as
            smplx's default); if True, zero pose is the flat template hand.
        side: ``"right"`` or ``"left"``; ``"left"`` negates the x-row of ``shapedirs`` (known bug of the official
            left file, smplx#48). The pipeline itself always uses the right model and mirrors left hands.
        tip_vertex_ids: override the fingertip vertices (thumb, index, middle, ring, pinky).
    """

    def __init__(
        self,
        source: str = "embedded",
        path: str | None = None,
        use_pca: bool = True,
        num_pca_comps: int = 10,
        flat_hand_mean: bool = False,
        side: str = "right",
        tip_vertex_ids: list[int] | None = None,
    ) -> None:
        super().__init__()
        try:
            ok = int(num_pca_comps) == num_pca_comps and 1 <= int(num_pca_comps) <= 45
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(f"hand_model.num_pca_comps must be an integer in 1..45, got {num_pca_comps!r}")
        num_pca_comps = int(num_pca_comps)
        if side not in ("right", "left"):
            raise ConfigError(f"hand_model.side must be 'right' or 'left', got {side!r}")
        data = load_hand_model_arrays(source, path)
        n_components = np.asarray(data["hands_components"]).shape[0]
        if use_pca and n_components < num_pca_comps:
            raise HandModelFileError(
                f"hand_model.num_pca_comps={num_pca_comps} but the {source} hand model"
                f"{f' {path!r}' if source == 'mano' else ''} has only {n_components} pose components "
                "(hands_components rows); lower hand_model.num_pca_comps or use the official MANO file"
            )
        self.use_pca, self.num_pca_comps, self.flat_hand_mean = use_pca, num_pca_comps, flat_hand_mean

        v_template = np.asarray(data["v_template"], dtype=np.float64)
        n_verts = v_template.shape[0]
        shapedirs = np.asarray(data["shapedirs"], dtype=np.float64)[:, :, :NUM_BETAS].copy()
        if side == "left":
            shapedirs[:, 0, :] *= -1.0
        posedirs = np.asarray(data["posedirs"], dtype=np.float64).reshape(-1, 135).T  # (135, V*3), smplx layout
        j_reg = data["J_regressor"]
        j_reg = np.asarray(j_reg.toarray() if hasattr(j_reg, "toarray") else j_reg, dtype=np.float64)
        parents = np.asarray(data["kintree_table"])[0].astype(np.int64)
        parents[0] = -1

        if tip_vertex_ids is None:
            tip_vertex_ids = list(np.asarray(data["tip_vertex_ids"])) if "tip_vertex_ids" in data else list(MANO_TIP_VERTEX_IDS)
        tips = np.asarray(tip_vertex_ids, dtype=np.int64)
        if tips.shape != (5,) or tips.min() < 0 or tips.max() >= n_verts:
            raise HandModelFileError(
                f"hand_model.tip_vertex_ids must be 5 vertex indices (thumb, index, middle, ring, pinky) < {n_verts}, "
                f"got {tips.tolist()}"
            )

        f32 = torch.float32
        self.register_buffer("v_template", torch.tensor(v_template, dtype=f32))
        self.register_buffer("shapedirs", torch.tensor(shapedirs, dtype=f32))
        self.register_buffer("posedirs", torch.tensor(posedirs, dtype=f32))
        self.register_buffer("J_regressor", torch.tensor(j_reg, dtype=f32))
        self.register_buffer("lbs_weights", torch.tensor(np.asarray(data["weights"]), dtype=f32))
        self.register_buffer("parents", torch.tensor(parents))
        self.register_buffer("hand_components", torch.tensor(np.asarray(data["hands_components"])[:num_pca_comps], dtype=f32))
        self.register_buffer("hands_mean", torch.tensor(np.asarray(data["hands_mean"]).reshape(45), dtype=f32))
        self.register_buffer("tip_vertex_ids", torch.tensor(tips))
        self.register_buffer("to_canonical", torch.tensor(MANO_TO_CANONICAL, dtype=torch.long))
        self.register_buffer("faces", torch.tensor(np.asarray(data["f"]).astype(np.int64)))
        limits = data.get("joint_limits")
        self.joint_limits = None if limits is None else np.asarray(limits, dtype=np.float64)
        self.description = f"{source} hand model ({n_verts} vertices), fingertip vertices {tips.tolist()}"

    @property
    def pose_dim(self) -> int:
        """Size of the hand-pose input: PCA coefficients or 45 axis-angle values."""
        return self.num_pca_comps if self.use_pca else 45

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    def hand_pose_axis_angle(self, hand_pose: Tensor) -> Tensor:
        """PCA coefficients ``(B, num_pca_comps)`` or axis-angle ``(B, 45)`` → axis-angle ``(B, 45)`` incl. the mean."""
        if self.use_pca:
            if hand_pose.shape[-1] != self.num_pca_comps:
                raise ValueError(f"hand_pose: expected (B, {self.num_pca_comps}) PCA coefficients, got {tuple(hand_pose.shape)}")
            pose = hand_pose @ self.hand_components
        else:
            if hand_pose.shape[-1] != 45:
                raise ValueError(f"hand_pose: expected (B, 45) axis-angle, got {tuple(hand_pose.shape)}")
            pose = hand_pose
        return pose if self.flat_hand_mean else pose + self.hands_mean

    def forward(self, global_orient: Tensor, hand_pose: Tensor, betas: Tensor | None = None) -> HandModelOutput:
        """Pose the hand.

        Args:
            global_orient: ``(B, 3)`` axis-angle or ``(B, 3, 3)`` rotation matrix of the wrist.
            hand_pose: ``(B, num_pca_comps)`` PCA coefficients or ``(B, 45)`` axis-angle (see ``use_pca``).
            betas: ``(B, 10)`` shape coefficients (zeros if None).
        Returns:
            :class:`HandModelOutput` in millimetres, in the model's frame (wrist joint at the skinned position).
        """
        batch = hand_pose.shape[0]
        # The layer runs in fp32 even under bf16 autocast: LBS on bf16 loses millimetres.
        with torch.autocast(device_type=hand_pose.device.type, enabled=False):
            hand_pose = hand_pose.float()
            if betas is None:
                betas = hand_pose.new_zeros(batch, NUM_BETAS)
            hand_aa = self.hand_pose_axis_angle(hand_pose)
            full_pose = None
            if global_orient.shape[-2:] == (3, 3):
                hand_rot = batch_rodrigues(hand_aa.reshape(-1, 3)).reshape(batch, 15, 3, 3)
                pose = torch.cat([global_orient.float().reshape(batch, 1, 3, 3), hand_rot], dim=1)
            else:
                pose = full_pose = torch.cat([global_orient.float(), hand_aa], dim=1)
            vertices, joints16 = lbs(
                betas.float(), pose, self.v_template, self.shapedirs, self.posedirs,
                self.J_regressor, self.parents, self.lbs_weights, pose2rot=full_pose is not None,
            )  # fmt: skip
            vertices, joints16 = vertices * 1000.0, joints16 * 1000.0
            joints21 = torch.cat([joints16, vertices[:, self.tip_vertex_ids]], dim=1)[:, self.to_canonical]
        return HandModelOutput(joints=joints21, vertices=vertices, joints16=joints16, full_pose=full_pose)
