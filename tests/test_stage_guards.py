"""Stage guards: stage III's per-optimiser non-finite counters, the cosine schedule over a step budget (and after a
warm-up), and the errors of ``init_from`` (a missing file, a checkpoint of another architecture)."""

from __future__ import annotations

import math

import lightning as L
import pytest
import torch

from handpose.errors import ConfigError, InputFileError
from handpose.stages import AdversarialStage, GeneratorStage, PriorStage
from handpose.stages import adversarial as adversarial_module
from tests.helpers import random_batch

# 32 px crops in batches of 2 (the smallest the encoder trains on: a 1×1 last feature map, two values per channel);
# channels-last BatchNorm is slow on small CPU tensors
SIZE = 32
SMALL = {
    "image_size": SIZE,
    "channels_last": False,
    "deformation_options": {"hidden": 16, "num_blocks": 1, "feature_reduce": 8},
}
CRITIC = {"critic_options": {"hidden": 16, "kcs_hidden": 16, "feature_hidden": 16}}


class _Batches(L.LightningDataModule):
    """A few random batches (already collated), cycled by the trainer."""

    def __init__(self, n: int = 2, size: int = 2) -> None:
        super().__init__()
        self.batches = [random_batch(size, SIZE, seed=i) for i in range(n)]

    def train_dataloader(self):
        return torch.utils.data.DataLoader(self.batches, batch_size=None)


def _fit(module: L.LightningModule, max_steps: int, callbacks=()) -> L.Trainer:
    trainer = L.Trainer(
        max_steps=max_steps, max_epochs=-1, accelerator="cpu", logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0, num_sanity_val_steps=0,
        callbacks=list(callbacks),
    )  # fmt: skip
    trainer.fit(module, datamodule=_Batches())
    return trainer


# -- stage III: one non-finite counter per optimiser -------------------------------------------------------------------


def test_a_generator_that_only_produces_nan_stops_after_max_bad_steps(monkeypatch):
    torch.manual_seed(0)
    stage = AdversarialStage(**SMALL, **CRITIC, max_bad_steps=3, scheduler="none", freeze_prior=True)
    # the generator's adversarial term is NaN, the critic's loss stays finite (and used to reset the shared counter)
    monkeypatch.setattr(adversarial_module, "wasserstein_generator_loss", lambda score: score.mean() * float("nan"))
    with pytest.raises(FloatingPointError) as info:
        _fit(stage, max_steps=100)
    message = str(info.value)
    assert "stage adversarial" in message and "4 non-finite generator losses in a row" in message
    assert "max_bad_steps=3" in message
    # three generator steps skipped, the fourth stops; the critic trained on every one of those batches
    assert stage.generator_steps == 0 and stage.critic_steps == 4
    assert stage.bad_steps_by_optimizer == {"generator": 4, "critic": 0}


def test_finite_critic_losses_do_not_reset_the_generator_counter():
    stage = AdversarialStage(**SMALL, **CRITIC, max_bad_steps=1)
    nan, one = torch.tensor(float("nan")), torch.tensor(1.0)
    assert not stage._finite(nan, "generator", 0)
    assert stage._finite(one, "critic", 1)  # resets the critic's counter only
    with pytest.raises(FloatingPointError, match=r"2 non-finite generator losses.*max_bad_steps=1"):
        stage._finite(nan, "generator", 1)
    assert stage.bad_steps_by_optimizer["critic"] == 0


# -- cosine over a step budget -----------------------------------------------------------------------------------------


class _LRs(L.Callback):
    """Every optimiser's LR after each training batch (and before it: `used`)."""

    def __init__(self) -> None:
        self.lrs: list[list[float]] = []
        self.used: list[list[float]] = []  # and before each batch: the LR its step runs at

    def on_train_batch_start(self, trainer, module, batch, batch_idx) -> None:
        self.used.append([o.param_groups[0]["lr"] for o in trainer.optimizers])

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        self.lrs.append([o.param_groups[0]["lr"] for o in trainer.optimizers])


def _decreasing(values: list[float]) -> bool:
    return all(b < a for a, b in zip(values, values[1:]))


def test_cosine_follows_a_step_budget():
    torch.manual_seed(0)
    # automatic optimisation (stages I, II); freeze_prior keeps the optimiser small (a fast test, the same schedule)
    stage = GeneratorStage(**SMALL, lr=1e-3, scheduler="cosine", freeze_prior=True)
    lrs = _LRs()
    _fit(stage, max_steps=3, callbacks=[lrs])
    seq = [1e-3] + [row[0] for row in lrs.lrs]
    assert len(seq) == 4 and _decreasing(seq)
    assert seq[-1] == pytest.approx(0.02 * 1e-3, rel=1e-6)  # the per-epoch schedule's end point


def test_stage3_cosine_gives_each_optimiser_its_own_steps():
    torch.manual_seed(0)
    n_critic, batches = 2, 2
    # freeze_prior: the generator optimiser holds the small deformation only (a fast test; the schedule is the same)
    stage = AdversarialStage(**SMALL, **CRITIC, lr=1e-3, critic_lr=4e-4, n_critic=n_critic, scheduler="cosine",
                             freeze_prior=True)  # fmt: skip
    lrs = _LRs()
    # what the entry point sets for stage.adversarial.max_batches=2: global_step counts n_critic + 1 steps per batch
    _fit(stage, max_steps=batches * AdversarialStage.optimizer_steps_per_batch(n_critic), callbacks=[lrs])
    assert (stage.generator_steps, stage.critic_steps) == (batches, batches * n_critic)
    gen = [1e-3] + [row[0] for row in lrs.lrs]
    crit = [4e-4] + [row[1] for row in lrs.lrs]
    assert len(gen) == batches + 1 and _decreasing(gen) and _decreasing(crit)
    assert gen[-1] == pytest.approx(0.02 * 1e-3, rel=1e-6)
    assert crit[-1] == pytest.approx(0.02 * 4e-4, rel=1e-6)


def test_warmup_ramps_linearly_then_follows_the_cosine_per_step():
    torch.manual_seed(0)
    stage = GeneratorStage(**SMALL, lr=1e-3, scheduler="cosine", warmup_epochs=1.0, freeze_prior=True)
    lrs = _LRs()
    trainer = L.Trainer(
        max_epochs=3, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, limit_val_batches=0, num_sanity_val_steps=0, callbacks=[lrs],
    )  # fmt: skip
    trainer.fit(stage, datamodule=_Batches(n=2))  # 2 batches an epoch: 6 steps, the first 2 of them the warm-up
    assert stage.lr_interval == "step"
    used = [row[0] for row in lrs.used]  # the LR each of the 6 steps ran at
    # step 0 at 1/2 of the rate, step 1 at the full rate (the warm-up); then the cosine over the 4 steps left,
    # which ends at the floor once the last step is taken
    cosine = [1e-3 * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * k / 4))) for k in range(5)]
    assert used == pytest.approx([0.5e-3, 1e-3] + cosine[:4], rel=1e-6)
    assert lrs.lrs[-1][0] == pytest.approx(0.02 * 1e-3, rel=1e-6)


def test_warmup_must_not_be_negative():
    with pytest.raises(ValueError, match="warmup_epochs must be >= 0"):
        PriorStage(image_size=SIZE, scheduler="cosine", warmup_epochs=-1)


# -- init_from ---------------------------------------------------------------------------------------------------------


def test_init_from_a_missing_file_names_init_from(tmp_path):
    stage = PriorStage(image_size=SIZE)
    missing = tmp_path / "nope" / "best.ckpt"
    with pytest.raises(InputFileError, match=r"init_from='.*nope/best\.ckpt'.*does not exist") as info:
        stage.load_weights_from(str(missing))
    assert isinstance(info.value, FileNotFoundError)
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(InputFileError, match=r"init_from='.*garbage\.ckpt' is not a readable"):
        stage.load_weights_from(str(garbage))


def test_init_from_another_backbone_lists_the_mismatching_tensors(tmp_path):
    # a ResNet-50 stage I, built on the meta device: its checkpoint has every tensor's shape and no data
    with torch.device("meta"):
        resnet50 = PriorStage(image_size=SIZE, backbone="resnet50")
    path = tmp_path / "resnet50.ckpt"
    torch.save({"state_dict": resnet50.state_dict(), "hyper_parameters": dict(resnet50.hparams)}, path)
    stage = GeneratorStage(**SMALL)  # ResNet-18
    before = {k: v.clone() for k, v in stage.state_dict().items()}
    with pytest.raises(ConfigError) as info:
        stage.load_weights_from(str(path))
    message = str(info.value)
    assert f"init_from={str(path)!r}" in message
    assert "tensors differ in shape" in message and "checkpoint (64, 64, 1, 1) vs model (64, 64, 3, 3)" in message
    assert "backbone='resnet50' in the checkpoint vs 'resnet18' here" in message
    assert "and " in message and "more" in message  # the first few are listed, with the count
    assert all(torch.equal(v, before[k]) for k, v in stage.state_dict().items())  # nothing was loaded


def test_init_from_another_deformation_is_a_mismatch(tmp_path):
    gcn = GeneratorStage(**SMALL)
    path = tmp_path / "gcn.ckpt"
    torch.save({"state_dict": gcn.state_dict(), "hyper_parameters": dict(gcn.hparams)}, path)
    fc = GeneratorStage(image_size=SIZE, deformation="fc", deformation_options={"hidden": 16, "feature_reduce": 8})
    with pytest.raises(ConfigError, match=r"only in the checkpoint: deform\.blocks.*deformation='gcn' in the"):
        fc.load_weights_from(str(path))
    # stage I → stage II is no mismatch: the deformation is new, the prior loads
    prior = PriorStage(image_size=SIZE)
    torch.save({"state_dict": prior.state_dict(), "hyper_parameters": dict(prior.hparams)}, path)
    fc.load_weights_from(str(path))
    torch.testing.assert_close(fc.prior.encoder.net.conv1.weight, prior.prior.encoder.net.conv1.weight)
