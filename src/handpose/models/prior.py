"""The hand-model module (stage I): image → ResNet feature → MANO parameters + camera → prior joints P̃.

Camera: weak perspective in crop pixels, ``uv = s · (x, y) + t`` on the root-relative 3D joints (mm), with
``s = s0 · exp(ŝ)`` (``s0`` ≈ crop pixels per mm of a typical hand) and ``t = c · (1 + t̂)`` (``c`` the crop centre), as in
Boukhayma et al.; it is only used by L_proj, the 3D output is root-relative and metric.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from handpose.hand.hand_model import NUM_BETAS, HandModel
from handpose.models.backbone import ResNetEncoder
from handpose.models.conv import DEFAULT_MAX_POSITIONS
from handpose.models.rotation import matrix_to_rot6d, rot6d_to_matrix


@dataclass
class PriorOutput:
    """``joints3d`` (B, 21, 3) mm root-relative; ``joints2d`` (B, 21, 2) crop px; ``vertices`` (B, V, 3) mm
    root-relative; ``features`` (B, F); MANO parameters ``global_orient`` (B, 3, 3), ``hand_pose`` (B, P),
    ``betas`` (B, 10); ``camera`` (B, 3) = (s px/mm, tx px, ty px)."""

    joints3d: Tensor
    joints2d: Tensor
    vertices: Tensor
    features: Tensor
    global_orient: Tensor
    hand_pose: Tensor
    betas: Tensor
    camera: Tensor


def weak_perspective(joints3d: Tensor, camera: Tensor) -> Tensor:
    """``(B, J, 3)`` root-relative mm → ``(B, J, 2)`` crop px with ``camera`` (B, 3) = (s px/mm, tx px, ty px)."""
    return camera[:, None, :1] * joints3d[..., :2] + camera[:, None, 1:3]


class ManoRegressor(nn.Module):
    """``(B, F)`` → rotation (6D), hand pose (P), betas (10), camera (3), through a two-layer MLP."""

    def __init__(self, feature_dim: int, pose_dim: int, hidden: int = 512, dropout: float = 0.0) -> None:
        super().__init__()
        self.pose_dim = pose_dim
        self.mlp = nn.Sequential(nn.Linear(feature_dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.out = nn.Linear(hidden, 6 + pose_dim + NUM_BETAS + 3)
        # Start at the mean hand, identity rotation, unit camera: a sane prior on step 0.
        nn.init.xavier_uniform_(self.out.weight, gain=0.01)
        with torch.no_grad():
            self.out.bias.zero_()
            self.out.bias[:6] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])

    @torch.no_grad()
    def set_start_rotation(self, rotation: Tensor) -> None:
        """Start at ``rotation`` ``(3, 3)`` instead of the identity: the 6D part of the output bias."""
        self.out.bias[:6] = matrix_to_rot6d(torch.as_tensor(rotation, dtype=self.out.bias.dtype))

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        x = self.out(self.mlp(features)).float()
        p = self.pose_dim
        return rot6d_to_matrix(x[:, :6]), x[:, 6 : 6 + p], x[:, 6 + p : 6 + p + NUM_BETAS], x[:, 6 + p + NUM_BETAS :]


class PriorNet(nn.Module):
    """Backbone + MANO regressor + hand-model layer → the prior pose P̃ and its 2D projection.

    Args:
        hand_model: the hand-model layer (its ``pose_dim`` sets the regressor's pose output).
        backbone: ResNet name; ``weights``: torchvision weights name or None (random init).
        image_size: crop side in px (sets the camera's centre); ``camera_scale``: ``s0`` in px/mm.
        small_map_wgrad: see :class:`~handpose.models.backbone.ResNetEncoder`.
    """

    def __init__(
        self,
        hand_model: HandModel,
        backbone: str = "resnet18",
        weights: str | None = None,
        head_hidden: int = 512,
        image_size: int = 128,
        camera_scale: float = 0.4,
        dropout: float = 0.0,
        small_map_wgrad: int = DEFAULT_MAX_POSITIONS,
    ) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(backbone, weights, small_map_wgrad)
        self.hand_model = hand_model
        self.regressor = ManoRegressor(self.encoder.feature_dim, hand_model.pose_dim, head_hidden, dropout)
        self.image_size, self.camera_scale = image_size, camera_scale

    @property
    def feature_dim(self) -> int:
        return self.encoder.feature_dim

    def forward(self, image: Tensor) -> PriorOutput:
        features = self.encoder(image)
        rot, hand_pose, betas, cam = self.regressor(features)
        out = self.hand_model(rot, hand_pose, betas)
        root = out.joints[:, :1]
        joints3d, vertices = out.joints - root, out.vertices - root
        centre = self.image_size / 2.0
        scale = self.camera_scale * torch.exp(cam[:, :1].clamp(-3.0, 3.0))
        trans = centre * (1.0 + cam[:, 1:3])
        camera = torch.cat([scale, trans], dim=1)
        joints2d = weak_perspective(joints3d, camera)
        return PriorOutput(joints3d, joints2d, vertices, features.float(), rot, hand_pose, betas, camera)
