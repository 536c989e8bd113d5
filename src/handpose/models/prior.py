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
from handpose.hand.skeleton import NUM_JOINTS
from handpose.models.backbone import ResNetEncoder
from handpose.models.conv import DEFAULT_MAX_POSITIONS
from handpose.models.rotation import matrix_to_rot6d, rot6d_to_matrix, rotation_between_palms


@dataclass
class PriorOutput:
    """``joints3d`` (B, 21, 3) mm root-relative; ``joints2d`` (B, 21, 2) crop px; ``vertices`` (B, V, 3) mm
    root-relative; ``features`` (B, F); MANO parameters ``global_orient`` (B, 3, 3), ``hand_pose`` (B, P),
    ``betas`` (B, 10); ``camera`` (B, 3) = (s px/mm, tx px, ty px); ``readout`` (B, 21, 3) mm root-relative: the
    joints the regressor reads out directly with ``rotation="readout"`` (None otherwise); ``feature_maps``: the
    encoder's stage output maps ``(B, C, h, w)`` named by :attr:`PriorNet.map_layers` (None when it names none)."""

    joints3d: Tensor
    joints2d: Tensor
    vertices: Tensor
    features: Tensor
    global_orient: Tensor
    hand_pose: Tensor
    betas: Tensor
    camera: Tensor
    readout: Tensor | None = None
    feature_maps: dict[str, Tensor] | None = None


def weak_perspective(joints3d: Tensor, camera: Tensor) -> Tensor:
    """``(B, J, 3)`` root-relative mm → ``(B, J, 2)`` crop px with ``camera`` (B, 3) = (s px/mm, tx px, ty px)."""
    return camera[:, None, :1] * joints3d[..., :2] + camera[:, None, 1:3]


@torch.no_grad()
def mean_hand_joints(hand_model: HandModel, rotation: Tensor | None = None, device: torch.device | str = "cpu") -> Tensor:
    """``(21, 3)`` mm root-relative: ``hand_model``'s mean pose (zero pose coefficients and shape), turned by
    ``rotation`` ``(3, 3)`` (identity if None), on ``device`` (where the hand model's arrays are)."""
    rot = torch.eye(3, device=device)[None] if rotation is None else rotation.to(device).float()[None]
    out = hand_model(rot, torch.zeros(1, hand_model.pose_dim, device=device), torch.zeros(1, NUM_BETAS, device=device))
    return (out.joints - out.joints[:, :1])[0].float()


#: ``rotation`` of :class:`ManoRegressor`: the 6D output, or fitted to directly read-out joints.
ROTATIONS = ("6d", "readout")
#: Units of the read-out joints (as the direct-regression control's head): the layer outputs hundreds of mm.
READOUT_SCALE_MM = 100.0


class ManoRegressor(nn.Module):
    """``(B, F)`` → rotation, hand pose (P), betas (10), camera (3), through a two-layer MLP.

    ``rotation="6d"``: the global rotation is a 6D output (Zhou et al., CVPR 2019). ``rotation="readout"`` (not in
    the paper): a linear layer beside the MANO outputs reads the 21 root-relative joints out directly, as a
    direct-regression head does, and the global rotation is the one that turns ``template``'s palm onto the read-out's
    palm (:func:`~handpose.models.rotation.rotation_between_palms`); the stage supervises the read-out with L_pose
    (``lambda_readout``). MANO's pose and shape still make the prior joints, so the prior stays a hand.
    """

    def __init__(
        self,
        feature_dim: int,
        pose_dim: int,
        hidden: int = 512,
        dropout: float = 0.0,
        rotation: str = "6d",
        template: Tensor | None = None,
    ) -> None:
        super().__init__()
        if rotation not in ROTATIONS:
            raise ValueError(f"model.rotation must be one of {ROTATIONS}, got {rotation!r}")
        if rotation == "readout" and (template is None or tuple(template.shape) != (NUM_JOINTS, 3)):
            raise ValueError("rotation='readout' needs the hand model's (21, 3) template joints")
        self.pose_dim = pose_dim
        self.rot_dim = 6 if rotation == "6d" else 0
        self.mlp = nn.Sequential(nn.Linear(feature_dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.out = nn.Linear(hidden, self.rot_dim + pose_dim + NUM_BETAS + 3)
        # Start at the mean hand, identity rotation, unit camera: a sane prior on step 0.
        nn.init.xavier_uniform_(self.out.weight, gain=0.01)
        with torch.no_grad():
            self.out.bias.zero_()
        self.readout: nn.Linear | None = None
        if rotation == "readout":
            self.register_buffer("template", template.detach().float().clone(), persistent=False)
            self.readout = nn.Linear(hidden, NUM_JOINTS * 3)
            nn.init.xavier_uniform_(self.readout.weight, gain=0.01)
        self.set_start_rotation(torch.eye(3))

    @torch.no_grad()
    def set_start_rotation(self, rotation: Tensor) -> None:
        """Start at ``rotation`` ``(3, 3)``: the 6D part of the output bias, or the read-out's bias (the template
        turned by ``rotation``)."""
        rotation = torch.as_tensor(rotation, dtype=self.out.bias.dtype, device=self.out.bias.device)
        if self.readout is None:
            self.out.bias[:6] = matrix_to_rot6d(rotation)
        else:
            self.readout.bias.copy_((self.template @ rotation.T).reshape(-1) / READOUT_SCALE_MM)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
        """``(rotation (B, 3, 3), hand pose, betas, camera, read-out joints (B, 21, 3) mm or None)``."""
        hidden = self.mlp(features)
        x = self.out(hidden).float()
        r, p = self.rot_dim, self.pose_dim
        pose, betas, cam = x[:, r : r + p], x[:, r + p : r + p + NUM_BETAS], x[:, r + p + NUM_BETAS :]
        if self.readout is None:
            return rot6d_to_matrix(x[:, :6]), pose, betas, cam, None
        joints = self.readout(hidden).float().view(-1, NUM_JOINTS, 3) * READOUT_SCALE_MM
        joints = joints - joints[:, :1]
        return rotation_between_palms(self.template, joints), pose, betas, cam, joints


class PriorNet(nn.Module):
    """Backbone + MANO regressor + hand-model layer → the prior pose P̃ and its 2D projection.

    Args:
        hand_model: the hand-model layer (its ``pose_dim`` sets the regressor's pose output).
        backbone: ResNet name; ``weights``: torchvision weights name or None (random init).
        image_size: crop side in px (sets the camera's centre); ``camera_scale``: ``s0`` in px/mm.
        small_map_wgrad: see :class:`~handpose.models.backbone.ResNetEncoder`.
        rotation: ``"6d"`` or ``"readout"`` (:class:`ManoRegressor`; the template is the hand model's mean hand).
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
        rotation: str = "6d",
    ) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(backbone, weights, small_map_wgrad)
        self.hand_model = hand_model
        template = mean_hand_joints(hand_model) if rotation == "readout" else None
        self.regressor = ManoRegressor(self.encoder.feature_dim, hand_model.pose_dim, head_hidden, dropout, rotation,
                                       template)  # fmt: skip
        self.image_size, self.camera_scale = image_size, camera_scale
        #: Encoder stages (``"layer1"`` … ``"layer4"``) whose output maps the forward pass also returns
        #: (``PriorOutput.feature_maps``); a stage whose deformation samples them at the joints sets it.
        self.map_layers: tuple[str, ...] = ()

    @property
    def feature_dim(self) -> int:
        return self.encoder.feature_dim

    def forward(self, image: Tensor) -> PriorOutput:
        maps = None
        if self.map_layers:
            features, maps = self.encoder.forward_maps(image, self.map_layers)
        else:
            features = self.encoder(image)
        rot, hand_pose, betas, cam, readout = self.regressor(features)
        out = self.hand_model(rot, hand_pose, betas)
        root = out.joints[:, :1]
        joints3d, vertices = out.joints - root, out.vertices - root
        centre = self.image_size / 2.0
        scale = self.camera_scale * torch.exp(cam[:, :1].clamp(-3.0, 3.0))
        trans = centre * (1.0 + cam[:, 1:3])
        camera = torch.cat([scale, trans], dim=1)
        joints2d = weak_perspective(joints3d, camera)
        return PriorOutput(joints3d, joints2d, vertices, features.float(), rot, hand_pose, betas, camera, readout, maps)
