"""What every training stage shares: the prior network, the supervised losses, evaluation and optimisers.

A stage's hyper-parameters are primitives only (numbers, strings, lists, dicts), so checkpoints load with
``torch.load(weights_only=True)`` and the same class serves Hydra and the Lightning CLI.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from dataclasses import dataclass
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import Tensor

from handpose.hand.hand_model import HandModel
from handpose.losses import pose_loss, supervised_losses
from handpose.data.sample import joints3d_to_camera, to_original_image
from handpose.metrics.keypoint import MultiProtocolMetric, flatten_scalars
from handpose.metrics.protocols import PROTOCOLS, applicable_protocols
from handpose.models.conv import DEFAULT_MAX_POSITIONS
from handpose.models.prior import PriorNet, PriorOutput, mean_hand_joints
from handpose.models.rotation import mean_orientation

log = logging.getLogger(__name__)


#: Device types whose parameters get Adam's fused update (one kernel over every tensor); others the multi-tensor one.
FUSED_DEVICES = ("cpu", "cuda")

#: Adam's state tensors that are updated element by element beside the parameter (and so must share its layout).
_ADAM_STATE = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq")


def adam(params: Any, scaled_gradients: bool = False, **kwargs: Any) -> torch.optim.Adam:
    """``torch.optim.Adam`` with its fused update (one kernel over all tensors, the same values as the per-parameter
    loop to float rounding; tested) where every parameter is on a CPU or CUDA device and the gradients are not
    scaled, its multi-tensor (``foreach``) update otherwise — PyTorch itself would pick the per-parameter loop on the
    CPU, and on the CPU the multi-tensor update is that loop too (one kernel per tensor and operation: about twice
    the fused update's time for the default encoder; ``python -m handpose.bench --only pieces.adam``).

    ``scaled_gradients``: the stage trains under Lightning's ``16-mixed`` plugin, whose ``GradScaler`` unscales the
    gradients before the step and whose clipping refuses an optimiser that unscales them itself ("does not allow
    for gradient clipping because it performs unscaling of gradients internally"), as the fused one does; so the
    update is the multi-tensor one there. ``bf16-mixed`` scales nothing, so it keeps the fused update (stage III
    clips its gradients itself there, :meth:`handpose.stages.AdversarialStage._clip`).

    In torch 2.14 the fused CPU kernel updates the wrong elements when a gradient's memory layout differs from its
    parameter's (measured: a channels-last weight with a contiguous gradient gets steps of the wrong sign, silently,
    where older releases refused the case, pytorch/pytorch#106951). Autograd normally gives a gradient its
    parameter's layout, but not always (a gradient set or accumulated by hand, state loaded from a checkpoint of the
    other layout): a step pre-hook (:func:`match_layouts`) copies any gradient or state tensor whose storage order
    differs from its parameter's into the parameter's layout before every step."""
    params = list(params)
    tensors = [p for g in params for p in (g["params"] if isinstance(g, dict) else [g])]
    fused = not scaled_gradients and bool(tensors)
    fused = fused and all(p.device.type in FUSED_DEVICES and p.is_floating_point() for p in tensors)
    opt = (_MemoryOrderAdam(params, fused=True, **kwargs) if fused else torch.optim.Adam(params, foreach=True, **kwargs))
    if fused:
        opt.register_step_pre_hook(match_layouts)
    return opt


class _MemoryOrderAdam(torch.optim.Adam):
    """``torch.optim.Adam(fused=True)`` that hands the fused kernel each channels-last parameter, its gradient and
    its state as views in memory order (``permute(0, 2, 3, 1)``: contiguous, the same storage), so the update stays
    element-wise over the same memory. The torch 2.14 CPU kernel calls ``grad.contiguous()``, which for a
    channels-last gradient is a reordering copy on every step, and its update then walks the operands in different
    orders: on a 512 × 512 × 3 × 3 weight the step took 2.4 × as long as on a contiguous one (5.0 vs 2.1 ms), and the
    encoder's channels-last weights made Adam 7–9 % of a default stage-I step. Requires what :func:`match_layouts`
    (a step pre-hook, run before this) guarantees: every gradient and state tensor in its parameter's layout.
    It overrides ``Adam._init_group``, which gathers those tensors — a private method of the pinned torch 2.14
    (``tests/test_stages.py`` checks the values against the per-parameter loop and that no copy is made, so a torch
    whose method differs fails there, not silently)."""

    def _init_group(self, group, params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, state_steps):  # type: ignore[no-untyped-def, override]
        has_complex = super()._init_group(group, params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, state_steps)
        for tensors in (params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs):
            tensors[:] = [_memory_order(t) for t in tensors]
        return has_complex


def _memory_order(t: Tensor) -> Tensor:
    """A channels-last 4-D tensor as its contiguous memory-order view (N, H, W, C); any other tensor as it is."""
    if t.dim() == 4 and not t.is_contiguous() and t.is_contiguous(memory_format=torch.channels_last):
        return t.permute(0, 2, 3, 1)
    return t


def match_layouts(optimizer: torch.optim.Optimizer, *_: Any) -> None:
    """Give every gradient and Adam state tensor of ``optimizer`` its parameter's memory layout (strides), copying
    only those that differ; see :func:`adam`. A step pre-hook (``register_step_pre_hook``)."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            if p.grad is not None and not _same_layout(p.grad, p):
                p.grad = torch.empty_like(p).copy_(p.grad)
            state = optimizer.state.get(p)
            for key in _ADAM_STATE if state else ():
                value = state.get(key)
                if value is not None and not _same_layout(value, p):
                    state[key] = torch.empty_like(p).copy_(value)


def _same_layout(a: Tensor, b: Tensor) -> bool:
    """Whether ``a`` and ``b`` (same shape) hold their elements in the same storage order: equal strides on every
    dimension longer than one (a dimension of length one has no order, and its stride is arbitrary)."""
    return all(sa == sb for sa, sb, n in zip(a.stride(), b.stride(), b.shape) if n > 1)


@dataclass
class Prediction:
    """A stage's output: final ``joints3d`` (B, 21, 3) mm root-relative and ``joints2d`` (B, 21, 2) crop px, plus the
    prior network's full output (MANO parameters, mesh, image features)."""

    joints3d: Tensor
    joints2d: Tensor
    prior: PriorOutput

#: The protocol whose EPE/AUC is logged as ``val/epe`` and ``test/epe`` (checkpoint selection, sweep objective).
DEFAULT_HEADLINE = "root_relative"


#: What :class:`EvalMetrics` counts in the error (``data.eval_count``): every annotated joint, or only the annotated
#: joints that are also visible (RHD's standard protocol, Zimmermann & Brox 2017).
EVAL_COUNTS = ("annotated", "visible")


class EvalMetrics(torch.nn.Module):
    """3D protocols on root-relative mm (crop camera frame; every protocol is invariant to the crop's rotation and
    mirroring) and 2D protocols on original-image pixels (predictions mapped back through the crop and the mirror).

    The annotated joints (``valid3d`` & ``has3d``, ``valid2d``) always drive the alignment (root, scale bone,
    Procrustes fit, tip centroid). ``count`` says which of them are counted in the error: ``"annotated"`` all of them,
    ``"visible"`` only those the batch's ``visible`` ``(B, 21)`` flags mark visible (a batch without ``visible``
    counts the annotated joints).
    """

    def __init__(
        self, protocols: list[str], thresholds: Any, thresholds_2d: Any, track_median: bool, count: str = "annotated"
    ) -> None:
        super().__init__()
        unknown = [p for p in protocols if p not in PROTOCOLS]
        if unknown:
            raise ValueError(f"eval_protocols: unknown protocol(s) {unknown}; choose from {sorted(PROTOCOLS)}")
        if count not in EVAL_COUNTS:
            raise ValueError(
                f"data.eval_count must be one of {list(EVAL_COUNTS)} (which joints the error counts: every annotated "
                f"joint, or only the visible ones), got {count!r}"
            )
        self.count = count
        p3 = [p for p in protocols if PROTOCOLS[p].dim == 3]
        p2 = [p for p in protocols if PROTOCOLS[p].dim == 2]
        self.m3 = MultiProtocolMetric(p3, thresholds=thresholds, dim=3, track_median=track_median) if p3 else None
        self.m2 = MultiProtocolMetric(p2, thresholds=thresholds_2d, dim=2, track_median=track_median) if p2 else None
        self.protocols = protocols

    def update(self, pred3d: Tensor, pred2d: Tensor, batch: dict[str, Tensor]) -> None:
        # Metrics in full precision even inside a bf16 autocast region (bf16 keeps ~3 significant digits).
        with torch.autocast(device_type=pred3d.device.type, enabled=False):
            self._update(pred3d.float(), pred2d.float(), batch)

    def _counted(self, valid: Tensor, batch: dict[str, Tensor]) -> Tensor | None:
        """The counted mask for ``valid``: None (= the annotated joints) unless counting visible joints only."""
        if self.count != "visible" or batch.get("visible") is None:
            return None
        return valid & torch.as_tensor(batch["visible"], device=valid.device).bool()

    def _update(self, pred3d: Tensor, pred2d: Tensor, batch: dict[str, Tensor]) -> None:
        if self.m3 is not None:
            valid3d = batch["valid3d"].bool() & batch["has3d"].bool()[:, None]
            self.m3.update(pred3d, batch["joints3d"].float(), valid3d, self._counted(valid3d, batch))
        if self.m2 is not None:
            m_inv = batch["M_inv"].float()
            gt = to_original_image(batch["joints2d"].float(), m_inv)
            valid2d = batch["valid2d"].bool()
            self.m2.update(to_original_image(pred2d, m_inv), gt, valid2d, self._counted(valid2d, batch))

    def compute(self) -> dict[str, dict[str, Tensor]]:
        out: dict[str, dict[str, Tensor]] = {}
        for m in (self.m3, self.m2):
            if m is not None:
                out.update(m.compute())
        return {p: out[p] for p in self.protocols}

    def thresholds(self, protocol: str) -> list[float]:
        m = self.m3 if PROTOCOLS[protocol].dim == 3 else self.m2
        return m.metrics[protocol].thresholds.tolist()

    def reset(self) -> None:
        for m in (self.m3, self.m2):
            if m is not None:
                m.reset()


class HandPoseStage(L.LightningModule):
    """Base LightningModule: prior network, supervised loss, multi-protocol evaluation.

    Args:
        hand_model: :class:`~handpose.hand.hand_model.HandModel` arguments (``source``, ``path``, ``num_pca_comps``...).
        backbone, weights, head_hidden, dropout: the encoder and MANO regressor (see :class:`PriorNet`).
        image_size, scale_factor: the crop the data module produces (sets the weak-perspective camera's scale prior).
        lambda_pose, lambda_proj, lambda_len, lambda_dir: supervised loss weights (mm and crop-pixel units).
        lr, weight_decay, betas: Adam; ``scheduler``: ``"none"`` or ``"cosine"`` (per epoch, over ``max_epochs``).
        warmup_epochs: with ``scheduler="cosine"``, a linear warm-up of the learning rate over this many epochs'
            worth of optimiser steps before the cosine (which then steps per optimiser step); 0: none.
        eval_protocols: protocols reported at test time (None: every protocol that applies to 3D data); the
            headline ``val/epe``/``test/epe`` use ``headline_protocol``.
        thresholds: 3D PCK thresholds (list in mm, or a preset name such as ``"zimmermann"``; None: 20–50 mm).
        thresholds_2d: 2D PCK thresholds in px (None: 0–30 px).
        channels_last: run the encoder in channels-last memory format (faster on CPU with bf16).
        small_map_wgrad: encoder convolutions whose output map has at most this many positions compute their weight
            gradient as one matrix product on the CPU in fp32 (:mod:`handpose.models.conv`; the same gradient, faster
            than oneDNN's kernel on small maps); 0: the library's kernel everywhere.
        init_rotation: where the regressor's global rotation starts when the stage trains from scratch:
            ``"identity"`` (the hand model's own frame) or ``"data"`` (the mean orientation of the training set's
            3D hands, computed when fitting starts: :meth:`start_at_data_orientation`). A stage initialised from a
            checkpoint (``init_from``, ``resume``) keeps the checkpoint's weights.
        rotation: how the MANO regressor makes the global rotation: ``"6d"`` (its 6D output) or ``"readout"`` (fitted
            to the palm of 21 joints it also reads out directly; :class:`~handpose.models.prior.ManoRegressor`; not in
            the paper).
        lambda_readout: with ``rotation="readout"``, the weight of L_pose on the read-out joints, added to every
            supervised loss of the stage (training and validation); 0 trains the read-out only through the rotation.
    """

    def __init__(
        self,
        hand_model: dict[str, Any] | None = None,
        backbone: str = "resnet18",
        weights: str | None = None,
        head_hidden: int = 512,
        dropout: float = 0.0,
        image_size: int = 128,
        scale_factor: float = 2.2,
        lambda_pose: float = 1.0,
        lambda_proj: float = 0.1,
        lambda_len: float = 0.01,
        lambda_dir: float = 0.1,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        betas: tuple[float, float] = (0.9, 0.999),
        scheduler: str = "none",
        warmup_epochs: float = 0.0,
        eval_protocols: list[str] | None = None,
        headline_protocol: str = DEFAULT_HEADLINE,
        thresholds: list[float] | str | None = None,
        thresholds_2d: list[float] | str | None = None,
        channels_last: bool = True,
        small_map_wgrad: int = DEFAULT_MAX_POSITIONS,
        init_rotation: str = "identity",
        rotation: str = "6d",
        lambda_readout: float = 1.0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if not lambda_readout >= 0:
            raise ValueError(f"lambda_readout must be >= 0, got {lambda_readout!r}")
        if init_rotation not in INIT_ROTATIONS:
            raise ValueError(f"init_rotation must be one of {INIT_ROTATIONS}, got {init_rotation!r}")
        # True once load_weights_from copied a checkpoint's tensors in (init_rotation then leaves them alone)
        self.initialised_from_weights = False
        if scheduler not in ("none", "cosine"):
            raise ValueError(f"scheduler must be 'none' or 'cosine', got {scheduler!r}")
        if not warmup_epochs >= 0:
            raise ValueError(f"warmup_epochs must be >= 0, got {warmup_epochs!r}")
        # Camera scale prior: crop px per mm for a ~150 mm hand box enlarged by scale_factor to fill the crop.
        camera_scale = image_size / (scale_factor * 150.0)
        self.prior = PriorNet(
            HandModel(**(hand_model or {})), backbone, weights, head_hidden, image_size, camera_scale, dropout, small_map_wgrad,
            rotation,
        )
        if channels_last:
            self.prior.encoder.to(memory_format=torch.channels_last)
        self.configure_evaluation(headline_protocol, eval_protocols, thresholds, thresholds_2d)
        self.test_results: dict[str, dict[str, Any]] = {}
        # Set by the evaluation CLI: keep per-sample test predictions (image space) for the report pictures.
        self.keep_test_predictions = False
        self.test_predictions: list[dict[str, Any]] = []

    def configure_evaluation(
        self,
        headline: str,
        protocols: list[str] | None,
        thresholds: Any = None,
        thresholds_2d: Any = None,
        count: str = "annotated",
    ) -> None:
        """(Re)build the metrics: ``headline`` drives ``val/epe``/``test/epe``; ``protocols`` are all reported;
        ``count`` (``"annotated"`` | ``"visible"``) is which annotated joints the error counts (see
        :class:`EvalMetrics`)."""
        protocols = list(protocols) if protocols else applicable_protocols(3, tips_only=False) + ["pixel2d"]
        if headline not in protocols:
            protocols.insert(0, headline)
        self.headline = headline
        self.val_metric = EvalMetrics([headline], thresholds, thresholds_2d, track_median=False, count=count)
        self.test_metric = EvalMetrics(protocols, thresholds, thresholds_2d, track_median=True, count=count)

    def setup(self, stage: str) -> None:
        # The data module says how its dataset is evaluated (evaluating a checkpoint on another dataset takes that
        # dataset's protocols, not the ones the model was trained with).
        hp = getattr(getattr(self.trainer, "datamodule", None), "hparams", None)
        if hp is not None and hp.get("image_size") not in (None, self.hparams.image_size):
            raise ValueError(
                f"data.image_size={hp.image_size} but this model works on {self.hparams.image_size} px crops (its camera "
                f"and features are sized for them); set data.image_size={self.hparams.image_size}"
            )
        if hp is not None and hp.get("protocol"):
            self.configure_evaluation(
                hp.protocol,
                hp.get("eval_protocols"),
                hp.get("thresholds"),
                hp.get("thresholds_2d"),
                hp.get("eval_count") or "annotated",
            )
        if stage == "fit" and self.hparams.get("init_rotation", "identity") == "data" and not self.initialised_from_weights:
            # (a resumed fit restores its checkpoint after this hook, so it overwrites what is set here)
            self.start_at_data_orientation(getattr(self.trainer, "datamodule", None))

    def start_at_data_orientation(self, datamodule: Any) -> np.ndarray | None:
        """Start the global rotation at the training set's mean orientation (``init_rotation="data"``).

        The rotation is the chordal mean of the per-hand least-squares rotations of the hand model's starting pose
        (its mean pose, what the untrained regressor outputs) onto each complete 3D-annotated training hand,
        root-relative, left hands mirrored as the crops are (:func:`~handpose.models.rotation.mean_orientation`).
        Returns it ``(3, 3)``, or None (nothing changed) where the training split has no complete 3D hand.
        """
        poses = _training_poses(datamodule)
        if poses is None:
            log.warning("init_rotation=data: the training split has no complete 3D hand; the rotation starts at the "
                        "identity")  # fmt: skip
            return None
        rotation = mean_orientation(self.start_pose().cpu().numpy(), poses)
        self.set_start_rotation(torch.as_tensor(rotation, dtype=torch.float32))
        angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(rotation)) - 1.0) / 2.0))))
        log.info("stage %s: global rotation starts at the mean orientation of %d training hands (%.0f° from the hand "
                 "model's frame)", getattr(self, "stage_name", type(self).__name__), len(poses), angle)  # fmt: skip
        return rotation

    @torch.no_grad()
    def start_pose(self, rotation: Tensor | None = None) -> Tensor:
        """``(21, 3)`` mm root-relative: the hand model's mean pose (zero pose coefficients and shape), turned by
        ``rotation`` (identity if None): what the untrained regressor outputs."""
        return mean_hand_joints(self.prior.hand_model, rotation, self.device)

    def set_start_rotation(self, rotation: Tensor) -> None:
        """Make the untrained model's output start at ``rotation`` ``(3, 3)``."""
        self.prior.regressor.set_start_rotation(rotation)

    # -- model -----------------------------------------------------------------------------------------------
    def _image(self, batch: dict[str, Tensor]) -> Tensor:
        image = batch["image"]
        return image.contiguous(memory_format=torch.channels_last) if self.hparams.channels_last else image

    def forward(self, image: Tensor) -> Prediction:
        """``(B, 3, H, W)`` normalised crop → the stage's :class:`Prediction` (root-relative mm, crop px)."""
        prior = self.prior(image)
        return Prediction(prior.joints3d, prior.joints2d, prior)

    def predict_joints(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The stage's final prediction: ``(B, 21, 3)`` mm root-relative and ``(B, 21, 2)`` crop px."""
        pred = self(self._image(batch))
        return pred.joints3d, pred.joints2d

    def loss_weights(self) -> dict[str, float]:
        hp = self.hparams
        return {"lambda_pose": hp.lambda_pose, "lambda_proj": hp.lambda_proj, "lambda_len": hp.lambda_len, "lambda_dir": hp.lambda_dir}

    def supervised_terms(self, pred: Prediction, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """:func:`~handpose.losses.supervised_losses` of the stage's prediction, plus (``rotation="readout"``) the
        read-out joints' L_pose as ``readout``, weighted by ``lambda_readout`` into ``loss``."""
        terms = supervised_losses(pred.joints3d, pred.joints2d, batch, **self.loss_weights())
        if pred.prior.readout is not None:
            terms["readout"] = pose_loss(pred.prior.readout, batch["joints3d"], batch["valid3d"].bool(), batch["has3d"].bool())
            terms["loss"] = terms["loss"] + self.hparams.get("lambda_readout", 1.0) * terms["readout"]
        return terms

    # -- training ----------------------------------------------------------------------------------------------
    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        terms = self.supervised_terms(self(self._image(batch)), batch)
        self._guard_finite(terms["loss"], batch_idx)
        self.log_dict({f"train/{k}": v.detach() for k, v in terms.items()}, prog_bar=False, on_step=True, on_epoch=True,
                      batch_size=batch["image"].shape[0])  # fmt: skip
        return terms["loss"]

    def _guard_finite(self, loss: Tensor, batch_idx: int) -> None:
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"stage {getattr(self, 'stage_name', type(self).__name__)}: non-finite loss {loss.item()} at epoch "
                f"{self.current_epoch}, batch {batch_idx}; lower the learning rate or check the input data (the last "
                "checkpoint is kept)"
            )

    # -- evaluation --------------------------------------------------------------------------------------------
    def _evaluate_batch(self, metric: "EvalMetrics", batch: dict[str, Tensor], pred: Prediction) -> None:
        metric.update(pred.joints3d, pred.joints2d, batch)

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        pred = self(self._image(batch))
        terms = self.supervised_terms(pred, batch)
        self.log("val/loss", terms["loss"], batch_size=batch["image"].shape[0])
        self._evaluate_batch(self.val_metric, batch, pred)

    def on_validation_epoch_end(self) -> None:
        result = self.val_metric.compute()[self.headline]
        self.log_dict({"val/epe": result["epe_mean"], "val/auc": result["auc"]}, prog_bar=True)
        self.val_metric.reset()

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        pred = self(self._image(batch))
        self._evaluate_batch(self.test_metric, batch, pred)
        if self.keep_test_predictions:
            self.test_predictions.append(self._to_image_space(batch, pred, with_gt=True))

    def predict_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> dict[str, Any]:
        """Per hand: ``joints2d`` (B, 21, 2) px in the original image, ``joints3d`` (B, 21, 3) mm root-relative in
        the original camera frame (crop rotation and left-hand mirroring undone), plus ``image_path``, ``is_left``."""
        return self._to_image_space(batch, self(self._image(batch)), with_gt=False)

    @staticmethod
    @torch.autocast(device_type="cpu", enabled=False)
    @torch.autocast(device_type="cuda", enabled=False)
    def _to_image_space(batch: dict[str, Any], pred: Prediction, with_gt: bool) -> dict[str, Any]:
        m_inv, rot, left = batch["M_inv"].float(), batch["rotation"].float(), batch["is_left"].bool()
        out = {
            "image_path": list(batch["image_path"]),
            "is_left": left.cpu(),
            "joints2d": to_original_image(pred.joints2d.float(), m_inv).detach().cpu(),
            "joints3d": joints3d_to_camera(pred.joints3d.float(), rot, left).detach().cpu(),
        }
        if with_gt:
            out.update(
                gt2d=to_original_image(batch["joints2d"].float(), m_inv).cpu(),
                gt3d=joints3d_to_camera(batch["joints3d"].float(), rot, left).cpu(),
                valid2d=batch["valid2d"].bool().cpu(),
                valid3d=(batch["valid3d"].bool() & batch["has3d"].bool()[:, None]).cpu(),
            )
        return out

    def on_test_epoch_end(self) -> None:
        results = self.test_metric.compute()
        headline = results[self.headline]
        scalars = {k: v.float() for k, v in flatten_scalars(results, prefix="test/").items()}
        scalars.update({"test/epe": headline["epe_mean"], "test/auc": headline["auc"]})
        self.log_dict(scalars)
        self.test_results = {p: {k: v.tolist() for k, v in r.items()} for p, r in results.items()}
        for p, r in self.test_results.items():
            r["thresholds"] = self.test_metric.thresholds(p)
        self.test_metric.reset()

    # -- optimisation ------------------------------------------------------------------------------------------
    def generator_parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in self.prior.parameters() if p.requires_grad]

    def configure_optimizers(self) -> Any:
        opt = self._generator_optimizer()
        scheds = self._cosine_schedulers([opt])
        if not scheds:
            return opt
        # "step": Lightning steps it after every optimiser step (a budget in steps); "epoch": after every epoch.
        return {"optimizer": opt, "lr_scheduler": {"scheduler": scheds[0], "interval": self.lr_interval}}

    def _generator_optimizer(self) -> torch.optim.Optimizer:
        hp = self.hparams
        return adam(self.generator_parameters(), self.scaled_gradients(), lr=hp.lr, betas=tuple(hp.betas),
                    weight_decay=hp.weight_decay)  # fmt: skip

    #: The precision the optimisers are built for when no Trainer is attached (the benchmarks' plain loop sets it).
    precision_without_trainer: str = "32-true"

    def training_precision(self) -> str:
        """The precision this stage trains in: its Trainer's, or :attr:`precision_without_trainer` without one."""
        try:
            return str(self.trainer.precision)
        except RuntimeError:  # not attached to a Trainer
            return self.precision_without_trainer

    def scaled_gradients(self) -> bool:
        """Whether this stage's gradients are loss-scaled (Lightning's ``16-mixed`` and its ``GradScaler``; not
        ``bf16-mixed``, which needs no scaling). Decides the optimisers' update (:func:`adam`)."""
        return self.training_precision().startswith("16")

    #: How the cosine schedule steps: ``"epoch"`` (over ``max_epochs``) or ``"step"`` (over the optimiser steps of a
    #: budget in steps, ``trainer.max_steps``); set by :meth:`_cosine_schedulers`.
    lr_interval: str = "epoch"

    #: Where the cosine schedule ends, as a fraction of each optimiser's learning rate.
    COSINE_FLOOR = 0.02

    def _cosine_schedulers(
        self, optimizers: list[torch.optim.Optimizer], steps_per_batch: list[int] | None = None
    ) -> list[Any]:
        """Cosine decay of each optimiser's LR to 2 % of it; ``[]`` for ``scheduler=none``.

        With a budget in epochs, one step per epoch over ``max_epochs`` (``lr_interval="epoch"``). With a budget in
        steps (``trainer.max_steps > 0``, what ``stage.<name>.max_batches`` sets), one step per optimiser step of that
        optimiser, over the steps that optimiser takes within the budget (``lr_interval="step"``): ``global_step``,
        which ``max_steps`` counts, advances by ``sum(steps_per_batch)`` per batch when the stage steps several
        optimisers itself (stage III: 1 generator + ``n_critic`` critic steps), so optimiser ``i`` gets
        ``budget · steps_per_batch[i] / sum(steps_per_batch)`` steps. A step past the end (a skipped step of another
        optimiser lengthens the run) stays at the 2 % floor.
        """
        if self.hparams.scheduler == "none":
            return []
        trainer = self.trainer
        floor = self.COSINE_FLOOR
        max_steps = int(getattr(trainer, "max_steps", -1) or -1)
        warmup = float(self.hparams.get("warmup_epochs", 0.0) or 0.0)
        epochs = int(trainer.max_epochs or -1)
        if max_steps > 0 or (warmup > 0 and epochs > 0):
            per_batch = [int(n) for n in (steps_per_batch or [1] * len(optimizers))]
            total = self._optimizer_step_budget(max_steps if max_steps > 0 else sys.maxsize, sum(per_batch))
            batches = self._optimizer_batches_per_epoch() if warmup > 0 else 0.0
            self.lr_interval = "step"
            scheds = []
            for o, n in zip(optimizers, per_batch):
                steps = max(1, round(total * n / sum(per_batch)))
                warm = min(steps - 1, round(warmup * batches * n))  # 0 without a warm-up
                scheds.append(torch.optim.lr_scheduler.LambdaLR(o, _cosine_factor(steps, floor, warm)))
            return scheds
        if epochs < 1:  # no budget at all (max_epochs=-1 without max_steps): nothing to decay over
            log.warning("scheduler=cosine needs max_epochs or max_steps; training with a constant learning rate")
            return []
        self.lr_interval = "epoch"
        return [
            torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=epochs, eta_min=o.param_groups[0]["lr"] * floor)
            for o in optimizers
        ]

    def _optimizer_batches_per_epoch(self) -> float:
        """Batches per epoch that step the optimisers (training batches / gradient accumulation)."""
        trainer = self.trainer
        _ = trainer.estimated_stepping_batches  # loads the training data when it is not loaded yet
        batches = float(trainer.num_training_batches)
        if not math.isfinite(batches):
            raise ValueError("warmup_epochs needs a training loader with a length (use a budget in batches)")
        return batches / max(1, int(getattr(trainer, "accumulate_grad_batches", 1) or 1))

    def _optimizer_step_budget(self, max_steps: int, steps_in_a_batch: int) -> int:
        """The ``global_step`` count training will reach: ``max_steps``, or fewer when ``max_epochs`` ends it first."""
        trainer = self.trainer
        if self.automatic_optimization:
            # Lightning's own estimate: min(max_steps, batches per epoch / accumulation × max_epochs)
            return int(min(max_steps, trainer.estimated_stepping_batches))
        epochs = trainer.max_epochs
        if epochs is None or epochs < 1:
            return max_steps
        _ = trainer.estimated_stepping_batches  # loads the training data when it is not loaded yet
        batches = trainer.num_training_batches
        if not math.isfinite(batches):
            return max_steps
        return int(min(max_steps, int(batches) * epochs * steps_in_a_batch))

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Lets the evaluation CLI and the exporter pick the right class without guessing from hyper-parameters.
        checkpoint["handpose_stage"] = getattr(self, "stage_name", type(self).__name__)

    # -- initialisation from an earlier stage --------------------------------------------------------------------
    def load_weights_from(self, checkpoint_path: str) -> None:
        """Initialise from another stage's checkpoint (``init_from``): every parameter whose name and shape match is
        copied; the parts this stage adds (the deformation, the critic) keep their initialisation.

        Raises:
            MissingCheckpointError: no file at ``checkpoint_path`` (an :class:`~handpose.errors.InputFileError` and a
                ``FileNotFoundError``).
            CheckpointError: the file is not a readable Lightning checkpoint.
            ConfigError: the checkpoint is of another architecture: tensors of a submodule both have differ in shape
                or in name (the first few are listed, with the checkpoint's and this module's architecture).
        """
        from handpose.errors import ConfigError, InputFileError

        try:  # the checkpoint errors of the evaluation CLI, where the package has them
            from handpose.stages import CheckpointError, MissingCheckpointError
        except ImportError:
            CheckpointError = MissingCheckpointError = InputFileError  # noqa: N806

        key = f"init_from={checkpoint_path!r}"
        hint = (
            "point init_from at a stage checkpoint of an earlier run (e.g. RUN/prior/checkpoints/best.ckpt) or set "
            "init_from=null"
        )
        if not os.path.isfile(checkpoint_path):
            what = "is a directory" if os.path.isdir(checkpoint_path) else "does not exist"
            raise MissingCheckpointError(f"{key}: the file {what}; {hint}")
        try:
            ckpt = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - pickle, zip and torch errors alike: not a readable checkpoint
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise CheckpointError(f"{key} is not a readable PyTorch checkpoint ({first}); {hint}") from exc
        if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
            raise CheckpointError(f"{key} is not a Lightning checkpoint (it has no 'state_dict'); {hint}")
        state, own = ckpt["state_dict"], self.state_dict()
        problem = _architecture_mismatch(state, own, dict(ckpt.get("hyper_parameters") or {}), dict(self.hparams))
        if problem:
            raise ConfigError(f"{key} does not fit this {type(self).__name__}: {problem}")
        matched = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        if not any(k.startswith("prior.") for k in matched):
            raise ConfigError(f"{key}: no prior-network weights match this stage's model (no 'prior.*' tensors); "
                              f"{hint}")  # fmt: skip
        self.load_state_dict(matched, strict=False)
        self.initialised_from_weights = True
        log.info("initialised %d/%d tensors from %s", len(matched), len(own), checkpoint_path)


#: Hyper-parameters that decide a stage's tensors, compared when a checkpoint does not fit (``init_from``).
ARCHITECTURE_KEYS = (
    "backbone", "head_hidden", "hand_model", "rotation", "deformation", "deformation_options", "critic",
    "critic_options",
)  # fmt: skip


def _architecture_mismatch(
    state: dict[str, Any], own: dict[str, Tensor], ckpt_hparams: dict[str, Any], hparams: dict[str, Any], shown: int = 5
) -> str | None:
    """Why checkpoint tensors ``state`` do not fit a module with tensors ``own``, or None when they do.

    They do not when a tensor both have differs in shape, when the checkpoint's backbone differs, or when a submodule
    both have (``prior``, ``deform``, ``critic``) has tensors in the checkpoint that the module lacks (another
    architecture of it). Submodules only one side has are fine: stage I initialises stage II's prior, and the
    deformation starts from its own initialisation.
    """

    def shape(t: Any) -> tuple[int, ...]:
        return tuple(getattr(t, "shape", ()))

    differ = [(k, shape(v), shape(own[k])) for k, v in state.items() if k in own and shape(own[k]) != shape(v)]
    shared = {k.split(".")[0] for k in state} & {k.split(".")[0] for k in own}
    only_ckpt = [k for k in state if k not in own and k.split(".")[0] in shared]
    only_model = [k for k in own if k not in state and k.split(".")[0] in shared]
    arch = [
        f"{k}={ckpt_hparams[k]!r} in the checkpoint vs {hparams.get(k)!r} here"
        for k in ARCHITECTURE_KEYS
        if k in ckpt_hparams and k in hparams and ckpt_hparams[k] != hparams[k]
    ]
    backbone_differs = "backbone" in ckpt_hparams and ckpt_hparams.get("backbone") != hparams.get("backbone")
    if not (differ or only_ckpt or backbone_differs):
        return None
    parts = []
    if differ:
        listed = "; ".join(f"{k}: checkpoint {a} vs model {b}" for k, a, b in differ[:shown])
        more = f" (and {len(differ) - shown} more)" if len(differ) > shown else ""
        parts.append(f"{len(differ)} tensors differ in shape: {listed}{more}")
    if only_ckpt:
        more = f" (and {len(only_ckpt) - shown} more)" if len(only_ckpt) > shown else ""
        parts.append(f"{len(only_ckpt)} tensors are only in the checkpoint: {', '.join(only_ckpt[:shown])}{more}")
    if only_model and (differ or only_ckpt):
        parts.append(f"{len(only_model)} tensors of this model are not in the checkpoint")
    if arch:
        arch_text = "; ".join(arch)
    elif "backbone" in ckpt_hparams:
        arch_text = f"backbone={ckpt_hparams['backbone']!r} in the checkpoint vs {hparams.get('backbone')!r} here"
    else:
        arch_text = f"the checkpoint records no hyper-parameters; this module: backbone={hparams.get('backbone')!r}"
    return (
        ". ".join(parts) + f". Architectures: {arch_text}. Initialise from a checkpoint of the same architecture, or "
        "set this stage's model to the checkpoint's (e.g. model.backbone)"
    )


def _cosine_factor(total: int, floor: float, warmup: int = 0) -> Any:
    """``LambdaLR`` factor of a cosine from 1 at step ``warmup`` to ``floor`` at step ``total``, ``floor`` after it;
    before step ``warmup`` a linear ramp ``(step + 1) / warmup``."""

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        t = min(step - warmup, total - warmup) / max(1, total - warmup)
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t))

    return factor


#: Where the regressor's global rotation starts (``init_rotation``).
INIT_ROTATIONS = ("identity", "data")


def _training_poses(datamodule: Any) -> np.ndarray | None:
    """``(N, 21, 3)`` mm: the complete 3D-annotated hands of the data module's training split, root-relative, left
    hands mirrored to right ones (what the model sees); None where there are none (or no data module)."""
    dataset = getattr(datamodule, "datasets", {}).get("train") if datamodule is not None else None
    records = getattr(dataset, "records", None) or []
    poses = [r.root_relative_right() for r in records if r.joints3d is not None and bool(np.all(r.valid3d))]
    return np.stack(poses) if poses else None
