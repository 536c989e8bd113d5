"""Stage II (``generator``): prior + residual graph deformation, P̂ = P̃ + Δ(P̃ ⊕ F), trained end to end."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from handpose.errors import ConfigError
from handpose.models.backbone import MAP_CHANNELS, MAP_LAYERS
from handpose.models.deformation import build_deformation, sample_at_joints
from handpose.models.prior import weak_perspective
from handpose.stages.base import EvalMetrics, HandPoseStage, Prediction, adam

#: Frames the deformation can work in (``model.deformation_frame``).
DEFORMATION_FRAMES = ("camera", "hand")


class GeneratorStage(HandPoseStage):
    """Stage II of the paper (Adam 1e-4, initialised from stage I with ``init_from``).

    The refined 2D joints use the prior's weak-perspective camera on the refined 3D joints, so L_proj supervises the
    deformation too. The deformation's last layer starts at zero: at step 0 the stage returns the stage-I prior exactly.

    Args (beyond :class:`~handpose.stages.base.HandPoseStage`):
        deformation: ``"gcn"`` (the paper's residual GCN) or ``"fc"`` (the fully connected ablation).
        deformation_options: keyword arguments of the deformation module (``hidden``, ``num_blocks``, ``norm``...);
            a key that neither deformation kind takes is a :class:`~handpose.errors.ConfigError` (keys of the other
            kind only are ignored, so one config serves both sides of the ablation).
        freeze_prior: train the deformation only, keeping the stage-I network exactly as loaded: its parameters get
            no gradients and no optimiser slot, and it stays in eval mode throughout training (BatchNorm normalises
            with, and never updates, its running statistics; dropout is off), see :meth:`train`.
        detach_prior: stop gradients from the deformation's input into the prior (the prior still learns from
            the loss through the residual sum P̃ + Δ).
        deformation_lr: learning rate of the deformation network (None: ``lr``, as in the paper, which trains the
            whole generator at one rate). The deformation starts from zero while the prior is already trained, so
            a higher rate lets it learn within a short budget.
        deformation_frame: the frame the deformation works in. ``"camera"``: P̃ as the prior returns it (root-relative
            in the crop's camera frame) in, Δ in the same frame out. ``"hand"``: P̃ turned into the hand's own frame
            by the prior's global rotation R (P̃ R), Δ computed there and turned back (Δ Rᵀ): an offset fixed on the
            hand (a keypoint convention, a bone's proportion) is then the same numbers for every view, and the
            deformation need not infer the hand's orientation to make it. The paper does not say which frame its
            GCN works in.
        joint_features: encoder stages (``"layer1"`` … ``"layer4"``, ``model.joint_features``) whose output maps are
            sampled where the prior puts each joint (its 2D joints in the crop, bilinear:
            :func:`~handpose.models.deformation.sample_at_joints`) and given to the deformation beside the global
            feature: each node then sees the image around its own joint. Not in the paper, whose Eq. 5 gives every
            node the same global feature F; pixel-aligned features of this kind are how later refinement networks
            read local evidence (PyMAF's mesh-aligned features, Zhang et al., ICCV 2021; HandOccNet, Park et al.,
            CVPR 2022). Empty (the default): the paper's input.
    """

    stage_name = "generator"

    def __init__(
        self,
        *args: Any,
        deformation: str = "gcn",
        deformation_options: dict[str, Any] | None = None,
        freeze_prior: bool = False,
        detach_prior: bool = False,
        deformation_lr: float | None = None,
        deformation_frame: str = "camera",
        joint_features: list[str] | tuple[str, ...] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        if deformation_frame not in DEFORMATION_FRAMES:
            raise ConfigError(
                f"stage.{self.stage_name}.module.deformation_frame={deformation_frame!r}: expected one of "
                f"{list(DEFORMATION_FRAMES)} (set it with model.deformation_frame)"
            )
        layers = tuple(joint_features or ())
        unknown = [name for name in layers if name not in MAP_LAYERS]
        if unknown or len(set(layers)) != len(layers):
            raise ConfigError(
                f"stage.{self.stage_name}.module.joint_features={list(layers)}: expected distinct names from "
                f"{list(MAP_LAYERS)} (the encoder's residual stages; set it with model.joint_features, [] for none)"
            )
        self.save_hyperparameters()
        self.prior.map_layers = layers
        joint_dim = sum(MAP_CHANNELS[self.prior.encoder.name][name] for name in layers)
        key = f"stage.{self.stage_name}.module.deformation_options"
        if "joint_feature_dim" in (deformation_options or {}):
            raise ConfigError(
                f"{key}.joint_feature_dim: the stage sets it from the encoder stages of model.joint_features; remove it "
                "and name the stages there (e.g. model.joint_features=[layer3])"
            )
        self.deform = build_deformation(
            deformation,
            self.prior.feature_dim,
            options_key=key,
            joint_feature_dim=joint_dim,
            **(deformation_options or {}),
        )
        if freeze_prior:
            self.prior.requires_grad_(False)  # and so out of generator_parameters(), i.e. out of the optimiser
            self.prior.eval()

    def train(self, mode: bool = True) -> "GeneratorStage":
        """``nn.Module.train``, except that a frozen prior (``freeze_prior=True``) stays in eval mode.

        Lightning (an ``on_validation_model_train`` hook, older versions at the start of fitting) and user code call
        ``model.train()`` on the whole module; without this the prior's BatchNorm layers would go back to batch
        statistics and keep updating their running statistics, so the "frozen" stage-I network would still change.
        """
        super().train(mode)
        if self.hparams.get("freeze_prior", False):
            self.prior.eval()
        return self

    def configure_evaluation(
        self, headline: str, protocols: Any, thresholds: Any = None, thresholds_2d: Any = None, count: str = "annotated"
    ) -> None:
        super().configure_evaluation(headline, protocols, thresholds, thresholds_2d, count)
        self.val_prior_metric = EvalMetrics([headline], thresholds, thresholds_2d, track_median=False, count=count)
        self.test_prior_metric = EvalMetrics([headline], thresholds, thresholds_2d, track_median=False, count=count)

    def forward(self, image: Tensor) -> Prediction:
        prior = self.prior(image)
        p = prior.joints3d.detach() if self.hparams.detach_prior else prior.joints3d
        local: tuple[Tensor, ...] = ()  # the per-joint features, when the deformation reads any
        if self.prior.map_layers:
            maps = [prior.feature_maps[name] for name in self.prior.map_layers]
            local = (sample_at_joints(maps, prior.joints2d, self.prior.image_size),)
        if self.hparams.get("deformation_frame", "camera") == "hand":
            rot = prior.global_orient.detach() if self.hparams.detach_prior else prior.global_orient
            rot = rot.to(p.dtype)
            delta = self.deform(p @ rot, prior.features, *local).to(p.dtype) @ rot.mT
        else:
            delta = self.deform(p, prior.features, *local)
        joints3d = prior.joints3d + delta.float()
        joints3d = joints3d - joints3d[:, :1]  # stays root-relative even if Δ moves the wrist
        return Prediction(joints3d, weak_perspective(joints3d, prior.camera), prior)

    def generator_parameters(self) -> list[torch.nn.Parameter]:
        return super().generator_parameters() + list(self.deform.parameters())

    def _generator_optimizer(self) -> torch.optim.Optimizer:
        hp = self.hparams
        prior = super().generator_parameters()
        groups = [{"params": prior}] if prior else []
        groups.append({"params": list(self.deform.parameters()), "lr": hp.deformation_lr or hp.lr})
        return adam(groups, self.scaled_gradients(), lr=hp.lr, betas=tuple(hp.betas), weight_decay=hp.weight_decay)

    # Report the prior next to the refinement, so each run shows what the deformation adds.
    def _evaluate_batch(self, metric: EvalMetrics, batch: dict[str, Tensor], pred: Prediction) -> None:
        super()._evaluate_batch(metric, batch, pred)
        prior_metric = self.val_prior_metric if metric is self.val_metric else self.test_prior_metric
        prior_metric.update(pred.prior.joints3d, pred.prior.joints2d, batch)

    def on_validation_epoch_end(self) -> None:
        prior = self.val_prior_metric.compute()[self.headline]
        self.log("val/epe_prior", prior["epe_mean"])
        self.val_prior_metric.reset()
        super().on_validation_epoch_end()

    def on_test_epoch_end(self) -> None:
        prior = self.test_prior_metric.compute()[self.headline]
        self.log_dict({"test/epe_prior": prior["epe_mean"], "test/auc_prior": prior["auc"]})
        self.test_prior_metric.reset()
        super().on_test_epoch_end()
        self.test_results["prior/" + self.headline] = {k: v.tolist() for k, v in prior.items()}
