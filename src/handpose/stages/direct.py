"""Control (``direct``): the same ResNet regressing the 21 root-relative 3D joints directly, without a hand model.

He & Hu report that their staged pipeline beats plain direct regression clearly; this stage is that baseline, run on
the same data, crops, augmentation, epochs and optimiser as stage I so the comparison in the stage table is like for
like. It is evaluated exactly as the other stages (same protocols, ``test_results.json``, checkpoints).
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from torch import Tensor, nn

from handpose.models.prior import PriorOutput
from handpose.stages.base import HandPoseStage, Prediction

log = logging.getLogger(__name__)

NUM_JOINTS = 21


class DirectRegressionStage(HandPoseStage):
    """ResNet → pooled feature F → MLP → 63 numbers: the 21 joints in units of ``coord_scale_mm``, root-relative.

    The encoder is stage I's (``backbone``, ``weights``; random init by default) and the 3D head has the shape of stage
    I's MANO regressor (``Linear(F, head_hidden)`` → ReLU → dropout → ``Linear(head_hidden, 63)``), so the only
    difference from stage I is the output: coordinates instead of MANO parameters through the hand-model layer. The
    head starts at the hand model's mean pose (as stage I does at step 0) and the joints are made root-relative by
    subtracting joint 0, so the wrist is exactly zero.

    Loss: L_pose only (``lambda_len`` and ``lambda_dir`` default to 0; non-zero values add the paper's bone losses and
    make it no longer a plain baseline). The encoder and the 3D head learn from L_pose alone.

    2D joints (for the ``pixel2d`` protocol): a separate linear head on the *detached* feature predicts the 42
    crop-pixel coordinates, trained with ``lambda_proj`` · L_proj like the other stages. Being detached, it reads the
    features out without changing them, so the 3D numbers are those of an L_pose-only network. With
    ``lambda_proj=0`` the 2D head is frozen at its start (the mean hand projected at the crop centre) and pixel2d is
    meaningless.

    There is no mesh, no MANO parameters and no camera: the :class:`~handpose.models.prior.PriorOutput` in the
    prediction carries the joints and the image feature, and zero-size tensors for the rest.

    ``init_from`` (and the previous stage's checkpoint in a multi-stage run) is ignored: the control trains from the
    backbone's initialisation, and a stage run after it does not start from its weights either.

    Args (beyond :class:`~handpose.stages.base.HandPoseStage`; ``hand_model`` only sets the head's starting pose):
        coord_scale_mm: the 3D head predicts coordinates in units of this many mm (keeps its outputs near unit scale).
    """

    stage_name = "direct"
    #: Its weights do not initialise a following stage: ``stages=[direct,prior,generator,adversarial]`` trains the
    #: control and then the pipeline from scratch, and prints them in one table.
    initialises_next_stage = False

    def __init__(
        self,
        *,
        coord_scale_mm: float = 100.0,
        lambda_len: float = 0.0,
        lambda_dir: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(lambda_len=lambda_len, lambda_dir=lambda_dir, **kwargs)
        self.save_hyperparameters()
        if coord_scale_mm <= 0:
            raise ValueError(f"coord_scale_mm must be positive, got {coord_scale_mm}")
        hp = self.hparams
        # Only the encoder of the prior network is used; the MANO regressor is not part of this model (calling
        # ``self.prior(image)`` is not supported: use ``self(image)``). The hand model stays for the starting pose.
        self.prior.regressor = None
        feature_dim = self.prior.feature_dim
        self.head = nn.Sequential(
            nn.Linear(feature_dim, hp.head_hidden), nn.ReLU(inplace=True), nn.Dropout(hp.dropout),
            nn.Linear(hp.head_hidden, NUM_JOINTS * 3),
        )  # fmt: skip
        self.head2d = nn.Linear(feature_dim, NUM_JOINTS * 2)
        mean3d, mean2d = self._mean_pose()
        with torch.no_grad():
            for layer, mean in ((self.head[-1], mean3d), (self.head2d, mean2d)):
                nn.init.xavier_uniform_(layer.weight, gain=0.01)
                layer.bias.copy_(mean.reshape(-1))
        if hp.lambda_proj == 0:  # no loss reaches it: keep it out of the optimiser (and of DDP's gradient reduction)
            self.head2d.requires_grad_(False)
        self.description = (
            f"direct regression of {NUM_JOINTS} root-relative joints ({hp.backbone} encoder, L_pose only; "
            f"2D read-out {'trained' if hp.lambda_proj > 0 else 'frozen'}), "
            f"starting at the mean pose of the {self.prior.hand_model.description}"
        )

    @torch.no_grad()
    def _mean_pose(self, rotation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The hand model's mean pose as stage I outputs it at step 0 (turned by ``rotation``, as stage I's with the
        same ``init_rotation``): 3D in ``coord_scale_mm`` units (root-relative) and its projection by the unit camera,
        in units of half the crop around the crop centre."""
        joints = self.start_pose(rotation)
        half = self.prior.image_size / 2.0
        uv = self.prior.camera_scale * joints[:, :2] + half
        return joints / self.hparams.coord_scale_mm, (uv - half) / half

    @torch.no_grad()
    def set_start_rotation(self, rotation: Tensor) -> None:
        """Start both heads at the mean pose turned by ``rotation`` (stage I's start with the same rotation)."""
        mean3d, mean2d = self._mean_pose(rotation)
        self.head[-1].bias.copy_(mean3d.reshape(-1))
        self.head2d.bias.copy_(mean2d.reshape(-1))

    def forward(self, image: Tensor) -> Prediction:
        features = self.prior.encoder(image)
        b = features.shape[0]
        joints3d = self.head(features).float().view(b, NUM_JOINTS, 3) * self.hparams.coord_scale_mm
        joints3d = joints3d - joints3d[:, :1]
        half = self.prior.image_size / 2.0
        joints2d = self.head2d(features.detach()).float().view(b, NUM_JOINTS, 2) * half + half
        empty = features.new_zeros(b, 0).float()
        prior = PriorOutput(
            joints3d=joints3d, joints2d=joints2d, vertices=empty.view(b, 0, 3), features=features.float(),
            global_orient=empty.view(b, 0, 3), hand_pose=empty, betas=empty, camera=empty,
        )  # fmt: skip
        return Prediction(joints3d, joints2d, prior)

    def generator_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def load_weights_from(self, checkpoint_path: str) -> None:
        """Ignored: the control starts from the backbone's own initialisation, never from an earlier stage (so it may
        follow the other stages in one run without inheriting their encoder)."""
        log.warning("direct: not initialising from %s; the direct-regression control trains from scratch",
                    checkpoint_path)  # fmt: skip
