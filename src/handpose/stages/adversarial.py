"""Stage III (``adversarial``): generator + conditional multi-source critic, a spectrally normalised WGAN.

Read ``training_step`` top to bottom: per batch the critic takes ``n_critic`` steps on (real = ground-truth pose
with its image feature, for samples annotated at all 21 joints; fake = detached refined pose with its image
feature), then the generator takes one step on supervised loss + λ_wass·(−D(fake)). Lightning counts every optimiser step in ``global_step`` (``n_critic + 1`` per
batch here), so the stage budget is given in batches (``max_batches``) and the entry point converts it to
``Trainer.max_steps``; logging intervals in Lightning already count batches.

Image features given to the critic are detached: the critic judges a pose *given* the image, it must not teach the
encoder to hide evidence from it.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from torch import Tensor

from handpose.losses import wasserstein_critic_loss, wasserstein_generator_loss
from handpose.models.critic import build_critic
from handpose.stages.base import Prediction, adam
from handpose.stages.generator import GeneratorStage

log = logging.getLogger(__name__)


def real_pose_mask(batch: dict[str, Tensor]) -> Tensor:
    """``(B,)`` bool: samples whose 3D pose is annotated at all 21 joints (the only valid "real" critic inputs)."""
    return batch["has3d"].bool() & batch["valid3d"].bool().all(dim=1)


class AdversarialStage(GeneratorStage):
    """Stage III of the paper (Adam 1e-4 for both; critic betas (0.5, 0.9) by default).

    Args (beyond :class:`~handpose.stages.generator.GeneratorStage`):
        critic: ``"multi"`` (image feature + pose + KCS, the paper's critic) or ``"single"`` (pose only, ablation).
        critic_options: keyword arguments of the critic (``hidden``, ``kcs_hidden``, ...).
        lambda_wass: weight of the generator's adversarial term.
        critic_lr, critic_betas: the critic's Adam.
        n_critic: critic steps per generator step (per batch).
        gradient_clip: max gradient norm for both optimisers (0 disables), applied before every step (:meth:`_clip`).
        max_bad_steps: consecutive non-finite losses of one optimiser that are tolerated (that optimiser's step is
            skipped); the next one stops training with a ``FloatingPointError``. The critic and the generator count
            separately: a finite critic loss does not excuse a generator that only produces non-finite losses.
    """

    stage_name = "adversarial"

    def __init__(
        self,
        *args: Any,
        critic: str = "multi",
        critic_options: dict[str, Any] | None = None,
        lambda_wass: float = 0.01,
        critic_lr: float = 1e-4,
        critic_betas: tuple[float, float] = (0.5, 0.9),
        n_critic: int = 1,
        gradient_clip: float = 10.0,
        max_bad_steps: int = 10,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.save_hyperparameters()
        if n_critic < 1:
            raise ValueError(f"n_critic must be ≥ 1, got {n_critic}")
        self.automatic_optimization = False
        self.critic = build_critic(
            critic, self.prior.feature_dim, options_key=f"stage.{self.stage_name}.module.critic_options",
            **(critic_options or {}),
        )  # fmt: skip
        # Schedule state, saved in checkpoints so a resumed run continues the same critic schedule.
        self.critic_steps = 0
        self.generator_steps = 0
        # Consecutive non-finite losses, one counter per optimiser (see _finite).
        self.bad_steps_by_optimizer = {name: 0 for name in self.OPTIMIZERS}

    #: The optimisers, in the order of ``configure_optimizers`` (and of their schedulers).
    OPTIMIZERS = ("generator", "critic")

    @property
    def bad_steps(self) -> int:
        """The longest current run of non-finite losses over both optimisers."""
        return max(self.bad_steps_by_optimizer.values())

    def _critic_optimizer(self) -> torch.optim.Optimizer:
        return adam(self.critic.parameters(), self.scaled_gradients(), lr=self.hparams.critic_lr,
                    betas=tuple(self.hparams.critic_betas))  # fmt: skip

    def configure_optimizers(self) -> Any:
        gen = self._generator_optimizer()
        crit = self._critic_optimizer()
        # The order is part of the checkpoint format (states are restored by position): never change it.
        # A budget in steps gives each optimiser a cosine over its own steps: 1 generator + n_critic critic per batch.
        scheds = self._cosine_schedulers([gen, crit], steps_per_batch=[1, self.hparams.n_critic])
        return ([gen, crit], scheds) if scheds else [gen, crit]

    def _finite(self, loss: Tensor, what: str, batch_idx: int) -> bool:
        """True for a finite loss (resets ``what``'s counter); False for a non-finite one, whose step is skipped,
        until ``what`` (``"generator"`` or ``"critic"``) has had more than ``max_bad_steps`` of them in a row."""
        if torch.isfinite(loss):
            self.bad_steps_by_optimizer[what] = 0
            return True
        count = self.bad_steps_by_optimizer[what] = self.bad_steps_by_optimizer[what] + 1
        limit = self.hparams.max_bad_steps
        log.warning("non-finite %s loss at epoch %d batch %d: %s step skipped (%d in a row, max_bad_steps=%d)", what,
                    self.current_epoch, batch_idx, what, count, limit)  # fmt: skip
        if count > limit:
            rates = "critic_lr" if what == "critic" else "lr or lambda_wass"
            raise FloatingPointError(
                f"stage {self.stage_name}: {count} non-finite {what} losses in a row (the {what} optimiser's steps "
                f"were skipped; max_bad_steps={limit} are tolerated), the last at epoch {self.current_epoch} batch "
                f"{batch_idx}; lower stage.{self.stage_name}.module.{rates} (the last checkpoint is kept)"
            )
        return False

    def _step(self, opt: Any, loss: Tensor, which: str) -> None:
        """One step of optimiser ``which`` (``"generator"`` or ``"critic"``), and of its per-step LR schedule."""
        opt.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        if self.hparams.gradient_clip > 0:
            self._clip(opt)
        opt.step()
        if self.lr_interval == "step":
            scheds = self._schedulers()
            if scheds:
                scheds[self.OPTIMIZERS.index(which)].step()

    def _clip(self, opt: Any) -> None:
        """Clip ``opt``'s gradients to an L2 norm of ``gradient_clip``. With loss-scaled gradients (``16-mixed``)
        through Lightning's ``clip_gradients``; otherwise with ``torch.nn.utils.clip_grad_norm_`` on the optimiser's
        parameters — what Lightning's clipping does without a scaler, but also for the fused Adam update, which
        Lightning's ``bf16-mixed`` plugin refuses to clip for although it scales nothing (:func:`adam`)."""
        if self.scaled_gradients():
            self.clip_gradients(opt, gradient_clip_val=self.hparams.gradient_clip, gradient_clip_algorithm="norm")
        else:
            params = [p for g in opt.param_groups for p in g["params"]]
            torch.nn.utils.clip_grad_norm_(params, self.hparams.gradient_clip)

    def _schedulers(self) -> list[Any]:
        try:
            sched = self.lr_schedulers()
        except Exception:  # noqa: BLE001 - not attached to a trainer (unit tests drive the updates directly)
            return []
        if sched is None:
            return []
        return list(sched) if isinstance(sched, list) else [sched]

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        gen_opt, critic_opt = self.optimizers()
        pred = self(self._image(batch))
        self.critic_update(pred, batch, critic_opt, batch_idx)
        self.generator_update(pred, batch, gen_opt, batch_idx)

    def critic_update(self, pred: Prediction, batch: dict[str, Tensor], critic_opt: Any, batch_idx: int = 0) -> Tensor | None:
        """``n_critic`` critic steps: real = ground truth given its image feature, fake = the detached refined pose."""
        # Real samples are complete annotated poses only: a pose with unannotated joints (zeros in the target) is
        # left out of the critic batch, never shown as "real" with joints collapsed onto the wrist.
        complete = real_pose_mask(batch)
        has3d = batch["has3d"].bool()
        if not complete.any():
            return None
        features = pred.prior.features.detach()
        real, real_features = batch["joints3d"].float()[complete], features[complete]
        fake, fake_features = pred.joints3d.detach()[has3d].float(), features[has3d]
        with torch.autocast(device_type=self.device.type, enabled=False):
            for _ in range(self.hparams.n_critic):
                loss = wasserstein_critic_loss(self.critic(real, real_features), self.critic(fake, fake_features))
                if self._finite(loss, "critic", batch_idx):
                    self._step(critic_opt, loss, "critic")
                    self.critic_steps += 1
        self.log("train/critic_loss", loss.detach(), on_step=True, on_epoch=True, batch_size=len(real))
        self.log("train/wasserstein", -loss.detach(), on_step=True, on_epoch=True, prog_bar=True, batch_size=len(real))
        return loss.detach()

    def generator_loss(self, pred: Prediction, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        """The generator's loss: supervised terms + λ_wass·(−D(fake)) on the 3D-labelled hands; ``(loss, terms, adv)``."""
        has3d = batch["has3d"].bool()
        terms = self.supervised_terms(pred, batch)
        if has3d.any():
            features = pred.prior.features.detach()[has3d]
            with torch.autocast(device_type=self.device.type, enabled=False):
                adv = wasserstein_generator_loss(self.critic(pred.joints3d[has3d].float(), features))
        else:
            adv = terms["loss"].new_zeros(())
        return terms["loss"] + self.hparams.lambda_wass * adv, terms, adv

    def generator_update(self, pred: Prediction, batch: dict[str, Tensor], gen_opt: Any, batch_idx: int = 0) -> Tensor:
        """One generator step on supervised loss + λ_wass·(−D(fake)); the critic is read, not trained."""
        loss, terms, adv = self.generator_loss(pred, batch)
        if self._finite(loss, "generator", batch_idx):
            self.critic.requires_grad_(False)  # no wasted critic gradients; its optimiser would not use them anyway
            try:
                self._step(gen_opt, loss, "generator")
            finally:
                self.critic.requires_grad_(True)
            self.generator_steps += 1
        size = batch["image"].shape[0]
        self.log_dict({f"train/{k}": v.detach() for k, v in terms.items()}, on_step=True, on_epoch=True, batch_size=size)
        self.log("train/adv", adv.detach(), on_step=True, on_epoch=True, batch_size=size)
        return loss.detach()

    def on_train_epoch_end(self) -> None:
        if self.lr_interval == "epoch":  # per-step schedules are stepped with their optimiser (_step)
            for s in self._schedulers():
                s.step()

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(checkpoint)
        checkpoint["critic_schedule"] = {"critic_steps": self.critic_steps, "generator_steps": self.generator_steps, "bad_steps": self.bad_steps}
        checkpoint["non_finite_steps"] = dict(self.bad_steps_by_optimizer)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get("critic_schedule", {})
        self.critic_steps = int(state.get("critic_steps", 0))
        self.generator_steps = int(state.get("generator_steps", 0))
        # checkpoints written before the per-optimiser counters hold one shared count: it applies to both
        shared = int(state.get("bad_steps", 0))
        counts = checkpoint.get("non_finite_steps") or {}
        self.bad_steps_by_optimizer = {name: int(counts.get(name, shared)) for name in self.OPTIMIZERS}

    @staticmethod
    def optimizer_steps_per_batch(n_critic: int) -> int:
        """``global_step`` increments per batch: ``n_critic`` critic steps + 1 generator step."""
        return n_critic + 1
