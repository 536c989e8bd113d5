"""Stages II and III: the prior at step 0, optimiser isolation in the WGAN, and resuming stage III exactly."""

from __future__ import annotations

import copy

import lightning as L
import pytest
import torch

from handpose.stages import AdversarialStage, GeneratorStage
from handpose.stages.base import adam
from tests.helpers import random_batch

SMALL = {"image_size": 64, "deformation_options": {"hidden": 32, "num_blocks": 2, "feature_reduce": 16}}


def _batch(size: int = 4, image_size: int = 64, seed: int = 0) -> dict[str, torch.Tensor]:
    return random_batch(size, image_size, seed)


def test_generator_returns_the_prior_at_step_zero():
    stage = GeneratorStage(**SMALL).eval()
    with torch.no_grad():
        pred = stage(_batch()["image"])
    assert torch.equal(pred.joints3d, pred.prior.joints3d)
    assert torch.equal(pred.joints2d, pred.prior.joints2d)


class _FixedOffset(torch.nn.Module):
    """A deformation that returns one fixed offset per joint, whatever its input (records the input it saw)."""

    def __init__(self, offset: torch.Tensor) -> None:
        super().__init__()
        self.offset = offset

    def forward(self, joints: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        self.seen = joints
        return self.offset.expand_as(joints)


@pytest.mark.parametrize("frame", ["camera", "hand"])
def test_deformation_frame_turns_the_offset_with_the_hand(frame):
    """``deformation_frame=hand``: the deformation sees P̃ R (the hand in its own frame, where the prior's hand is the
    hand model's un-rotated output) and its Δ is turned back by Rᵀ; ``camera``: P̃ and Δ as they are."""
    stage = GeneratorStage(**SMALL, deformation_frame=frame).eval()
    offset = torch.randn(1, 21, 3, generator=torch.Generator().manual_seed(0)) * 10.0
    stage.deform = _FixedOffset(offset)
    with torch.no_grad():
        pred = stage(_batch()["image"])
        prior = pred.prior
        rot = prior.global_orient
        assert not torch.allclose(rot, torch.eye(3).expand_as(rot), atol=1e-3)  # the hands are turned
        want_in = prior.joints3d @ rot if frame == "hand" else prior.joints3d
        delta = offset @ rot.mT if frame == "hand" else offset.expand_as(prior.joints3d)
        torch.testing.assert_close(stage.deform.seen, want_in)
        want = prior.joints3d + delta
        torch.testing.assert_close(pred.joints3d, want - want[:, :1], atol=1e-4, rtol=1e-5)
        if frame == "hand":  # in its own frame the prior's hand is the model's hand with no global rotation
            rest = stage.prior.hand_model(torch.eye(3).expand_as(rot), prior.hand_pose, prior.betas).joints
            torch.testing.assert_close(stage.deform.seen, rest - rest[:, :1], atol=1e-3, rtol=1e-4)


def test_an_unknown_deformation_frame_is_named():
    from handpose.errors import ConfigError

    with pytest.raises(ConfigError, match=r"deformation_frame='world'.*\['camera', 'hand'\]"):
        GeneratorStage(**SMALL, deformation_frame="world")


def test_freeze_prior_trains_only_the_deformation():
    stage = GeneratorStage(**SMALL, freeze_prior=True)
    names = {id(p) for p in stage.generator_parameters()}
    assert names == {id(p) for p in stage.deform.parameters()}


def _bind_without_trainer(stage: AdversarialStage) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
    """Run the stage's own update methods with plain optimisers (no Trainer): backward is plain autograd."""
    gen, crit = torch.optim.Adam(stage.generator_parameters(), lr=1e-2), torch.optim.Adam(stage.critic.parameters(), lr=1e-2)
    stage.manual_backward = lambda loss: loss.backward()  # type: ignore[method-assign]
    stage.clip_gradients = lambda *a, **k: None  # type: ignore[method-assign]
    stage.log = lambda *a, **k: None  # type: ignore[method-assign]
    stage.log_dict = lambda *a, **k: None  # type: ignore[method-assign]
    return gen, crit


def _snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.named_parameters()}


def _changed(before: dict[str, torch.Tensor], module: torch.nn.Module) -> set[str]:
    return {k for k, v in module.named_parameters() if not torch.equal(v.detach(), before[k])}


@pytest.mark.parametrize("critic", ["multi", "single"])
def test_critic_step_changes_only_critic_and_generator_step_only_generator(critic):
    stage = AdversarialStage(**SMALL, critic=critic, critic_options={"hidden": 32, "kcs_hidden": 32, "feature_hidden": 32}, n_critic=2)
    gen, crit = _bind_without_trainer(stage)
    batch = _batch()
    before = _snapshot(stage)
    pred = stage(batch["image"])
    stage.critic_update(pred, batch, crit)
    changed = _changed(before, stage)
    assert changed and all(k.startswith("critic.") for k in changed), sorted(changed)[:5]
    assert stage.critic_steps == 2

    before = _snapshot(stage)
    stage.generator_update(pred, batch, gen)
    changed = _changed(before, stage)
    assert changed and not any(k.startswith("critic.") for k in changed)
    assert any(k.startswith("deform.") for k in changed) and any(k.startswith("prior.") for k in changed)
    assert all(p.requires_grad for p in stage.critic.parameters())  # restored after the generator step


def test_critic_learns_to_separate_real_from_fake():
    stage = AdversarialStage(**SMALL, critic_options={"hidden": 32, "kcs_hidden": 32, "feature_hidden": 32}, critic_lr=1e-3)
    _, crit = _bind_without_trainer(stage)
    batch = _batch(size=8)
    with torch.no_grad():
        pred = stage(batch["image"])
    losses = [float(stage.critic_update(pred, batch, crit)) for _ in range(40)]
    # the Wasserstein estimate E[D(real)] − E[D(fake)] = −loss grows while the generator is fixed
    assert losses[-1] < losses[0] - 0.1


class _TinyData(L.LightningDataModule):
    def __init__(self, n: int = 4) -> None:
        super().__init__()
        self.batches = [_batch(seed=i) for i in range(n)]

    def train_dataloader(self):
        return torch.utils.data.DataLoader(self.batches, batch_size=None)

    def val_dataloader(self):
        return torch.utils.data.DataLoader(self.batches[:1], batch_size=None)


def _trainer(tmp_path, max_epochs: int, callbacks=()) -> L.Trainer:
    ckpt = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path, save_top_k=-1, every_n_epochs=1, filename="{epoch}")
    return L.Trainer(
        accelerator="cpu", max_epochs=max_epochs, logger=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[ckpt, *callbacks], num_sanity_val_steps=0, default_root_dir=tmp_path,
    )  # fmt: skip


def test_stage3_resume_restores_both_optimisers_and_the_schedule(tmp_path):
    torch.manual_seed(0)
    options = dict(SMALL, critic_options={"hidden": 32, "kcs_hidden": 32, "feature_hidden": 32}, n_critic=2, scheduler="cosine")
    stage = AdversarialStage(**options)
    _trainer(tmp_path, max_epochs=1).fit(stage, datamodule=_TinyData())
    ckpt_path = tmp_path / "epoch=0.ckpt"
    saved = torch.load(ckpt_path, weights_only=True)
    # 4 batches × (2 critic + 1 generator) optimiser steps
    assert saved["global_step"] == 12 and saved["critic_schedule"] == {"critic_steps": 8, "generator_steps": 4, "bad_steps": 0}
    assert len(saved["optimizer_states"]) == 2 and len(saved["lr_schedulers"]) == 2

    seen = {}

    class Capture(L.Callback):
        def on_train_start(self, trainer, module):
            # deep copies: state_dict() hands out the live tensors, which training then updates in place
            seen["optim"] = [copy.deepcopy(o.state_dict()) for o in trainer.optimizers]
            seen["sched"] = [copy.deepcopy(s.scheduler.state_dict()) for s in trainer.lr_scheduler_configs]
            seen["schedule"] = (module.critic_steps, module.generator_steps, trainer.global_step, trainer.current_epoch)

    resumed = AdversarialStage(**options)
    _trainer(tmp_path / "resumed", max_epochs=2, callbacks=[Capture()]).fit(resumed, datamodule=_TinyData(), ckpt_path=ckpt_path)
    for got, want in zip(seen["optim"], saved["optimizer_states"]):
        assert got["param_groups"] == want["param_groups"]
        assert got["state"].keys() == want["state"].keys()
        for k in want["state"]:
            for name, value in want["state"][k].items():
                torch.testing.assert_close(got["state"][k][name], value)
    assert seen["sched"] == saved["lr_schedulers"]
    assert seen["schedule"] == (8, 4, 12, 1)
    # and it carries on: one more epoch of the same schedule
    assert (resumed.critic_steps, resumed.generator_steps) == (16, 8)


@pytest.mark.parametrize("precision", ["32-true", "bf16-mixed"])
def test_stage3_fits_in_each_precision_with_the_fused_update_and_its_gradients_clipped(tmp_path, precision):
    """Stage III clips its gradients every step. Lightning's ``bf16-mixed`` plugin refuses to clip for a fused
    optimiser (for fear of a scaler that bf16 does not have), so the stage clips them itself: the fused update in
    both precisions, and every step's gradients within ``gradient_clip`` when the optimiser reads them."""
    torch.manual_seed(0)
    clip = 1e-3  # far below the gradients' norm, so every step is clipped
    stage = AdversarialStage(**SMALL, gradient_clip=clip, critic_options={"hidden": 32, "kcs_hidden": 32, "feature_hidden": 32})
    norms: list[float] = []

    def record(optimizer, *_):
        grads = [p.grad for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        norms.append(float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))))

    class Hook(L.Callback):
        def on_train_start(self, trainer, pl_module):
            for opt in trainer.optimizers:
                opt.register_step_pre_hook(record)

    trainer = L.Trainer(accelerator="cpu", max_steps=4, precision=precision, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, num_sanity_val_steps=0,
                        limit_val_batches=0, default_root_dir=tmp_path, callbacks=[Hook()])  # fmt: skip
    trainer.fit(stage, datamodule=_TinyData(n=2))
    assert [bool(o.defaults["fused"]) for o in trainer.optimizers] == [True, True]
    assert stage.generator_steps == 2 and stage.critic_steps == 2 * stage.hparams.n_critic
    assert len(norms) == stage.generator_steps + stage.critic_steps
    assert max(norms) <= clip * (1 + 1e-4) and min(norms) > 0.5 * clip  # clipped, to the norm asked for


def test_loss_scaled_training_keeps_the_update_lightning_can_unscale_and_clip():
    """Under ``16-mixed`` (a ``GradScaler``) the stages build the multi-tensor update, which Lightning's plugin
    unscales and clips; every other precision gets the fused one."""
    stage = AdversarialStage(**SMALL)
    built = {}
    for precision in ("16-mixed", "bf16-mixed", "32-true"):
        stage.precision_without_trainer = precision
        built[precision] = [bool(o.defaults["fused"]) for o in (stage._generator_optimizer(), stage._critic_optimizer())]
    assert built == {"16-mixed": [False, False], "bf16-mixed": [True, True], "32-true": [True, True]}


def test_nan_loss_is_skipped_then_fatal():
    stage = AdversarialStage(**SMALL, max_bad_steps=2)
    nan = torch.tensor(float("nan"))
    assert not stage._finite(nan, "critic", 0) and not stage._finite(nan, "critic", 1)
    with pytest.raises(FloatingPointError, match="non-finite"):
        stage._finite(nan, "critic", 2)
    assert stage._finite(torch.tensor(1.0), "critic", 3) and stage.bad_steps == 0


class _PriorMode(L.Callback):
    """Records whether the prior is in training mode at every training batch."""

    def __init__(self) -> None:
        self.modes: list[bool] = []

    def on_train_batch_start(self, trainer, module, batch, batch_idx) -> None:
        self.modes.append(module.prior.training)


@pytest.mark.parametrize("freeze", [True, False])
def test_freeze_prior_keeps_the_prior_bit_identical_through_a_fit(tmp_path, freeze):
    torch.manual_seed(0)
    stage = GeneratorStage(**SMALL, freeze_prior=freeze, lr=1e-2)
    probe = _batch(seed=99)["image"]

    def prior_output() -> torch.Tensor:
        mode = stage.prior.training
        stage.prior.eval()
        with torch.no_grad():
            out = stage.prior(probe).joints3d.clone()
        stage.prior.train(mode)
        return out

    before = prior_output()
    buffers = {k: v.clone() for k, v in stage.prior.named_buffers()}
    params = _snapshot(stage.prior)
    deform = _snapshot(stage.deform)
    stage.train()  # what Lightning and user code do: a frozen prior must stay in eval mode
    assert stage.deform.training and stage.prior.training is (not freeze)
    modes = _PriorMode()
    trainer = _trainer(tmp_path, max_epochs=2, callbacks=[modes])  # validation in between: model.train() again
    trainer.fit(stage, datamodule=_TinyData())
    assert _changed(deform, stage.deform)  # the deformation trained in both cases
    optimised = {id(p) for group in trainer.optimizers[0].param_groups for p in group["params"]}
    prior_ids = {id(p) for p in stage.prior.parameters()}
    bn_stats = [k for k in buffers if "running_" in k]
    assert bn_stats  # the encoder has BatchNorm: the frozen check below is not vacuous
    if freeze:
        assert modes.modes and not any(modes.modes)  # eval mode at every training step
        assert not optimised & prior_ids and all(not p.requires_grad for p in stage.prior.parameters())
        assert torch.equal(prior_output(), before)
        assert not _changed(params, stage.prior)
        assert all(torch.equal(v, buffers[k]) for k, v in stage.prior.named_buffers())
    else:  # the control: the same fit without the freeze changes the prior
        assert modes.modes and all(modes.modes)
        assert prior_ids <= optimised
        assert not torch.equal(prior_output(), before)
        assert not all(torch.equal(buffers[k], v) for k, v in stage.prior.named_buffers() if k in bn_stats)


@pytest.mark.parametrize("channels_last", [False, True])
def test_the_stages_adam_gives_the_per_parameter_loops_values(channels_last):
    """The stages build Adam with its fused update (``handpose.stages.base.adam``) for speed on the CPU; on the same
    gradients its steps equal the default per-parameter loop's to float rounding (a wrong element or sign would be
    off by about the learning rate, 1e-3), for both parameter groups of stage II (the deformation at its own rate),
    with weight decay, for channels-last encoder weights, and for the critic's optimiser."""
    stage = AdversarialStage(**SMALL, deformation_lr=3e-3, weight_decay=1e-4,
                             critic_options={"hidden": 32, "kcs_hidden": 32, "feature_hidden": 32})  # fmt: skip
    if channels_last:
        stage.prior = stage.prior.to(memory_format=torch.channels_last)
    twin = copy.deepcopy(stage)
    mine = [stage._generator_optimizer(), stage._critic_optimizer()]
    assert all(opt.defaults["fused"] is True for opt in mine)
    loops = []
    for opt, params in zip(mine, (twin.generator_parameters(), list(twin.critic.parameters()))):
        groups = [{**{k: v for k, v in g.items() if k != "params"}, "foreach": False, "fused": False}
                  for g in opt.param_groups]
        if len(groups) == 2:  # stage II's two groups: the prior's parameters first, then the deformation's
            n = len(opt.param_groups[0]["params"])
            groups[0]["params"], groups[1]["params"] = params[:n], params[n:]
        else:
            groups[0]["params"] = params
        loops.append(torch.optim.Adam(groups))
    pairs = list(zip(stage.named_parameters(), twin.parameters()))
    for step in range(3):
        # Both sides step on the same gradients (the stage's own), so the comparison is of the updates alone: fed
        # back through their own forward passes, rounding-level differences would grow step by step (Adam turns a
        # near-zero gradient's sign into a step of about the learning rate).
        for opt in mine + loops:
            opt.zero_grad()
        batch = _batch(seed=step)
        pred = stage(batch["image"])
        score = stage.critic(pred.joints3d, pred.prior.features.detach())
        ((pred.joints3d - batch["joints3d"]).square().mean() + score.mean()).backward()
        for (_, a), b in pairs:
            b.grad = None if a.grad is None else a.grad.clone()
        for opt in mine + loops:
            opt.step()
        for (name, a), b in pairs:
            assert a.stride() == b.stride(), name
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7, msg=f"{name} after step {step}")


def test_the_fused_adam_steps_channels_last_weights_in_place_without_a_reordering_copy():
    """torch 2.14's fused CPU kernel reorders a channels-last gradient into a contiguous copy on every step; the
    stages' ``adam`` hands it memory-order views instead, so a step copies nothing — and changes nothing else: its
    steps are torch's own fused steps bit for bit (so an fp32 run's numbers do not move), and the per-parameter
    loop's to rounding (``test_the_stages_adam_gives_the_per_parameter_loops_values``)."""
    from torch.profiler import ProfilerActivity, profile

    gen = torch.Generator().manual_seed(0)
    start = torch.randn(8, 4, 3, 3, generator=gen).contiguous(memory_format=torch.channels_last)
    grads = [torch.randn(8, 4, 3, 3, generator=gen).contiguous(memory_format=torch.channels_last) for _ in range(3)]
    weights = {}
    for ours in (False, True):
        weight = torch.nn.Parameter(start.clone())
        # the control: the library's own fused Adam on the same weight and gradients
        opt = adam([weight], lr=0.1) if ours else torch.optim.Adam([weight], lr=0.1, fused=True)
        storage = weight.untyped_storage().data_ptr()
        for i, g in enumerate(grads):
            weight.grad = g.clone()
            if i < 2:
                opt.step()
                continue
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                opt.step()
            ops = [e.name for e in prof.events()]
            assert "aten::_fused_adam_" in ops
            assert ("aten::clone" in ops) != ours, ops  # the library's kernel copies the gradient; ours copies nothing
        assert weight.untyped_storage().data_ptr() == storage and weight.is_contiguous(memory_format=torch.channels_last)
        weights[ours] = weight.detach()
    assert not torch.equal(weights[True], start) and torch.equal(weights[True], weights[False])


def test_the_fused_adam_steps_right_when_a_gradient_or_state_has_another_layout():
    """The fused CPU kernel of torch 2.14 steps a channels-last weight with a contiguous gradient (or with Adam state
    loaded in the other layout) wrongly; the stages' ``adam`` copies such tensors into the parameter's layout first.
    Checked against the per-parameter loop."""
    gen = torch.Generator().manual_seed(0)
    weight = torch.randn(8, 4, 3, 3, generator=gen).contiguous(memory_format=torch.channels_last)
    grads = [torch.randn(8, 4, 3, 3, generator=gen) for _ in range(3)]
    mine, ref = torch.nn.Parameter(weight.clone()), torch.nn.Parameter(weight.clone())
    opt, loop = adam([mine], lr=0.1), torch.optim.Adam([ref], lr=0.1, foreach=False)
    assert opt.defaults["fused"] is True
    for i, g in enumerate(grads):
        mine.grad, ref.grad = g.contiguous(), g.clone()
        assert mine.grad.stride() != mine.stride()  # the case that went wrong: the layouts really differ
        if i == 1:  # state as a checkpoint of the other layout would load it
            for key in ("exp_avg", "exp_avg_sq"):
                opt.state[mine][key] = opt.state[mine][key].contiguous()
                assert opt.state[mine][key].stride() != mine.stride()
        opt.step()
        loop.step()
        torch.testing.assert_close(mine.detach(), ref.detach(), rtol=1e-5, atol=1e-6)
    assert mine.stride() == weight.stride()  # the parameter keeps its own layout


def test_the_stages_adam_falls_back_to_the_multi_tensor_update_off_cpu_and_cuda():
    """A device the fused kernel does not cover (the meta device stands in for one) gets the multi-tensor update."""
    param = torch.nn.Parameter(torch.empty(4, 3, device="meta"))
    opt = adam([param], lr=1e-3)
    assert opt.defaults["foreach"] is True and not opt.defaults["fused"]
