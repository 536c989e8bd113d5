"""Building what the benchmarks time: the project's composed config, its stage modules and data, a plain PyTorch
training loop for each stage, and one block of Lightning training steps.

The configs are composed the way the tests compose them (Hydra's compose API on ``conf/train.yaml``), and a stage
module is ``hydra.utils.instantiate(cfg.stage.<name>.module)`` exactly as :mod:`handpose.train` builds it.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import logging
import time
import warnings
from collections.abc import Iterator
from typing import Any

import lightning as L
import torch
from torch import Tensor

from handpose.bench.core import Context

log = logging.getLogger("handpose.bench")

#: The three training stages of the paper, in order.
STAGES = ("prior", "generator", "adversarial")


# ----------------------------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------------------------


def compose(overrides: list[str], output_dir: str, cache_dir: str | None = None) -> Any:
    """``conf/train.yaml`` with ``overrides`` (:func:`handpose.utils.config.compose_run`), the run folder set to
    ``output_dir`` and the run index below it (never the checkout's ``outputs/``), the render cache to ``cache_dir``."""
    from handpose.utils.config import compose_run

    return compose_run(overrides, output_dir=output_dir, cache_dir=cache_dir, log_dir=f"{output_dir}/.logs")


def ctx_config(ctx: Context, *more: str) -> Any:
    """The context's configuration (``ctx.overrides`` + ``more``), composed once per distinct override list."""
    overrides = ctx.all_overrides(*more)
    key = "cfg:" + "\x00".join(overrides)
    return ctx.cached(key, lambda: compose(overrides, output_dir=str(ctx.work_dir / "cfg"), cache_dir=ctx.cache_dir))


def trainer_config(cfg: Any, stage: str) -> dict[str, Any]:
    """The trainer settings of ``stage`` (``trainer`` with ``stage.<name>.trainer`` merged on), as a plain dict."""
    from omegaconf import OmegaConf

    from handpose.train import _stage_trainer_cfg

    return OmegaConf.to_container(_stage_trainer_cfg(cfg, stage), resolve=True)  # type: ignore[return-value]


def precision_of(cfg: Any, stage: str) -> str:
    return str(trainer_config(cfg, stage).get("precision", "32-true"))


def build_stage(cfg: Any, stage: str, seed: int | None = None, **module_overrides: Any) -> Any:
    """``hydra.utils.instantiate(cfg.stage.<stage>.module)`` after seeding (same seed → same initial weights)."""
    import hydra

    L.seed_everything(int(cfg.seed if seed is None else seed), verbose=False)
    return hydra.utils.instantiate(cfg.stage[stage].module, _convert_="all", **module_overrides)


def datamodule(cfg: Any, stage: str | None = "fit", **overrides: Any) -> Any:
    """The run's data module, its data prepared (rendered on first use) and set up for ``stage``."""
    import hydra

    dm = hydra.utils.instantiate(cfg.data, _convert_="all", **overrides)
    with _quiet():
        dm.prepare_data()
    dm.setup(stage)
    return dm


def training_batches(ctx: Context, cfg: Any, count: int, key: str = "") -> list[dict[str, Any]]:
    """``count`` training batches of the run's data module (its loader, augmentation and batch size), kept in memory
    so every side of a figure sees the same batches."""

    def build() -> list[dict[str, Any]]:
        dm = datamodule(cfg)
        loader = dm.train_dataloader()
        out = list(itertools.islice(cycle(loader), count))
        return out

    return ctx.cached(f"batches:{key}:{id(cfg)}:{count}", build)


def cycle(loader: Any) -> Iterator[Any]:
    """The loader's batches, epoch after epoch."""
    while True:
        yielded = False
        for batch in loader:
            yielded = True
            yield batch
        if not yielded:
            raise RuntimeError("the training loader is empty")


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}


def batch_size(batch: dict[str, Any]) -> int:
    return int(batch["image"].shape[0])


def sync_for(device: torch.device) -> Any:
    """A function that waits for the device (None on the CPU, where every op is synchronous)."""
    return torch.cuda.synchronize if device.type == "cuda" else None


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """No progress bars or prints from the library code inside (the benchmark prints its own lines)."""
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


quiet = _quiet


# ----------------------------------------------------------------------------------------------------------------
# A plain PyTorch training loop
# ----------------------------------------------------------------------------------------------------------------


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a Lightning precision setting (None: full fp32), one the plain loop can run."""
    from handpose.utils.hardware import autocast_dtype as dtype_of

    dtype = dtype_of(precision)
    if dtype is torch.bfloat16 or (dtype is None and str(precision) in ("32", "32-true", "64", "64-true")):
        return dtype
    raise ValueError(f"handpose.bench: precision {precision!r} has no plain-loop equivalent here (bf16-mixed, 32-true)")


class PlainLoop:
    """A stage's training step written as a plain PyTorch loop on the same module: no Trainer, no logging.

    Stages I and II: the forward → the stage's ``supervised_terms`` → ``backward`` → Adam step (the optimiser the
    stage's ``configure_optimizers`` builds; the cosine schedule steps per epoch, so no per-step work is left out).
    Stage III (manual optimisation, :class:`~handpose.stages.AdversarialStage`) has no automatic step to call: its
    ``training_step`` fetches ``self.optimizers()`` and steps through ``manual_backward`` and ``clip_gradients``,
    which need a Trainer. The plain loop therefore repeats what ``critic_update`` and ``generator_update`` do: one
    forward, ``n_critic`` critic steps on real (complete ground-truth poses) vs fake (the detached refined pose),
    both given the detached image feature, in fp32; then one generator step on the supervised loss +
    ``λ_wass·(−D(fake))`` with the critic frozen; gradients clipped to ``gradient_clip`` (L2 norm) before each step,
    a non-finite loss skipping its step — as the stage does.

    Under ``precision="bf16-mixed"`` the forward pass and losses run in ``torch.autocast(bfloat16)``, as Lightning's
    precision plugin runs ``training_step``.
    """

    def __init__(self, module: Any, precision: str, device: torch.device | str = "cpu") -> None:
        from handpose.stages import AdversarialStage

        self.module = module.to(device)
        self.device = torch.device(device)
        self.dtype = autocast_dtype(precision)  # (raises for a precision the plain loop does not run)
        self.precision = precision
        self.adversarial = isinstance(module, AdversarialStage)
        module.precision_without_trainer = precision  # the optimisers the run would build (handpose.stages.base.adam)
        gen = module._generator_optimizer()
        if self.adversarial:
            crit = module._critic_optimizer()
            self.optimizers: tuple[torch.optim.Optimizer, ...] = (gen, crit)
        else:
            self.optimizers = (gen,)

    def autocast(self) -> Any:
        from handpose.utils.hardware import autocast_for

        return autocast_for(self.precision, self.device.type)

    def step(self, batch: dict[str, Any], batch_idx: int = 0) -> None:
        batch = to_device(batch, self.device)
        if self.adversarial:
            with self.autocast():
                pred = self.module(self.module._image(batch))
                self.critic_update(pred, batch)
                self.generator_update(pred, batch)
            return
        m = self.module
        with self.autocast():
            loss = m.supervised_terms(m(m._image(batch)), batch)["loss"]
        m._guard_finite(loss, batch_idx)
        opt = self.optimizers[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    # -- stage III, step by step (the stage's own critic_update / generator_update without a Trainer) -------------
    def _clip_and_step(self, opt: torch.optim.Optimizer, loss: Tensor) -> None:
        opt.zero_grad(set_to_none=True)
        loss.backward()
        clip = float(self.module.hparams.gradient_clip)
        if clip > 0:
            params = [p for g in opt.param_groups for p in g["params"]]
            torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()

    def critic_update(self, pred: Any, batch: dict[str, Any]) -> None:
        from handpose.losses import wasserstein_critic_loss
        from handpose.stages.adversarial import real_pose_mask

        m = self.module
        complete, has3d = real_pose_mask(batch), batch["has3d"].bool()
        if not complete.any():
            return
        features = pred.prior.features.detach()
        real, real_features = batch["joints3d"].float()[complete], features[complete]
        fake, fake_features = pred.joints3d.detach()[has3d].float(), features[has3d]
        with torch.autocast(device_type=self.device.type, enabled=False):
            for _ in range(int(m.hparams.n_critic)):
                loss = wasserstein_critic_loss(m.critic(real, real_features), m.critic(fake, fake_features))
                if torch.isfinite(loss):
                    self._clip_and_step(self.optimizers[1], loss)

    def generator_update(self, pred: Any, batch: dict[str, Any]) -> None:
        m = self.module
        loss, _, _ = m.generator_loss(pred, batch)  # the stage's own loss; only the stepping is plain PyTorch
        if torch.isfinite(loss):
            m.critic.requires_grad_(False)
            try:
                self._clip_and_step(self.optimizers[0], loss)
            finally:
                m.critic.requires_grad_(True)


def block_loader(batches: list[dict[str, Any]], steps: int) -> torch.utils.data.DataLoader:
    """``steps`` of the ready-made ``batches`` (cycled) through a ``DataLoader`` that serves them as they are."""
    items = [batches[i % len(batches)] for i in range(steps)]
    return torch.utils.data.DataLoader(ListDataset(items), batch_size=None, shuffle=False)


def pass_ms(loop: PlainLoop, batches: list[dict[str, Any]]) -> float:
    """Mean milliseconds a step of one pass of ``loop`` over ``batches`` (in training mode): one block of the
    benchmark scripts' interleaved comparisons (:func:`handpose.bench.core.interleave`)."""
    loop.module.train()
    start = time.perf_counter()
    for i, batch in enumerate(batches):
        loop.step(batch, i)
    return (time.perf_counter() - start) * 1e3 / len(batches)


def plain_block(loop: PlainLoop, batches: list[dict[str, Any]], steps: int, skip: int = 1) -> list[float]:
    """``steps`` plain training steps on ``batches`` (cycled, through the same kind of ``DataLoader`` the Lightning
    side gets): the milliseconds between consecutive step starts, the first ``skip`` dropped (the measured steps
    are ``skip .. steps - 2``, as in :func:`lightning_block`)."""
    loop.module.to(loop.device).train()  # (Trainer.fit hands the module back on the CPU)
    sync = sync_for(loop.device)
    stamps = []
    for i, batch in enumerate(block_loader(batches, steps)):
        if sync:
            sync()
        stamps.append(time.perf_counter())
        loop.step(batch, i)
    return [(b - a) * 1e3 for a, b in zip(stamps, stamps[1:])][skip:]


# ----------------------------------------------------------------------------------------------------------------
# Lightning
# ----------------------------------------------------------------------------------------------------------------


class StepTimer(L.Callback):
    """Callback: the time at the start of every training batch, so the interval between two starts is one whole
    step as the Trainer runs it (fetching the batch, moving it to the device, ``training_step``, the optimiser, the
    logging and every other callback). On a GPU the device is synchronised before each reading.

    Every instance is also appended to :attr:`instances`, so a run built from the config
    (``+callbacks.bench_step_timer._target_=handpose.bench.common.StepTimer``) can be read afterwards.
    """

    instances: list["StepTimer"] = []

    def __init__(self) -> None:
        super().__init__()
        self.stamps: list[float] = []
        self.batch_sizes: list[int] = []
        StepTimer.instances.append(self)

    def on_train_batch_start(self, trainer: Any, pl_module: Any, batch: Any, batch_idx: int) -> None:
        if pl_module.device.type == "cuda":
            torch.cuda.synchronize()
        self.stamps.append(time.perf_counter())
        image = batch.get("image") if isinstance(batch, dict) else None
        self.batch_sizes.append(int(image.shape[0]) if image is not None else 0)

    def intervals_ms(self, skip: int = 1) -> list[float]:
        """Milliseconds between consecutive batch starts, the first ``skip`` dropped."""
        return [(b - a) * 1e3 for a, b in zip(self.stamps, self.stamps[1:])][skip:]


class PairedStepTimer(StepTimer):
    """:class:`StepTimer` that measures a plain loop in step with the run: at every batch start, before the run's own
    step, one :class:`PlainLoop` step of a *twin* of the module (a copy taken at ``on_train_start``, with its own
    optimiser) on a copy of the same batch, already in memory.

    A run's step and a plain step then alternate one by one, each pair measured within a second, so the ratio of a
    pair is free of this host's speed drifting between blocks of steps (on a shared 2-vCPU host it moves by a third
    between runs minutes apart, and by 10–30 % between blocks seconds apart). The run itself is unchanged: the
    twin's step saves and restores the random-number state, and the run's step is timed from the end of the twin's
    step to the next batch start, so the twin's time is never inside the run's.

    Only meaningful with an in-process loader (``num_workers=0``): loader workers would prepare the next batch while
    the twin steps, hiding a data wait the run has without it. :func:`handpose.bench.end_to_end.run_stage` pairs only
    then.

    ``precision`` is the Trainer's (the twin's autocast); ``None`` reads it from the Trainer.
    """

    def __init__(self, precision: str | None = None) -> None:
        super().__init__()
        self.precision = precision
        self.loop: PlainLoop | None = None
        self.resumed: list[float] = []
        self.plain: list[float] = []

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        import copy

        twin = copy.deepcopy(pl_module)  # (LightningModule.__getstate__ leaves the Trainer out of the copy)
        self.loop = PlainLoop(twin, self.precision or str(trainer.precision), pl_module.device)
        twin.train()

    def on_train_batch_start(self, trainer: Any, pl_module: Any, batch: Any, batch_idx: int) -> None:
        super().on_train_batch_start(trainer, pl_module, batch, batch_idx)
        assert self.loop is not None, "PairedStepTimer: on_train_start was not called"
        ms, end = twin_step(self.loop, batch, batch_idx)
        self.plain.append(ms)
        self.resumed.append(end)

    def pairs_ms(self, skip: int = 1) -> tuple[list[float], list[float]]:
        """``(run, plain)`` milliseconds per step, paired: the run's i-th step (from the end of the twin's step to the
        next batch start) and the twin's step just before it; the first ``skip`` pairs dropped, and the last batch
        (no next start to end it)."""
        run = [(b - a) * 1e3 for a, b in zip(self.resumed, self.stamps[1:])]
        return run[skip:], self.plain[: len(run)][skip:]


def twin_step(loop: PlainLoop, batch: dict[str, Any], batch_idx: int) -> tuple[float, float]:
    """One step of ``loop`` (a twin of the measured module) on a copy of ``batch``, leaving the random-number state
    as it found it: ``(milliseconds, perf_counter at its end)``, the device synchronised before the end is read."""
    copied = {k: v.clone() if isinstance(v, Tensor) else v for k, v in batch.items()}
    sync = sync_for(loop.device)
    cpu_rng = torch.get_rng_state()
    cuda_rng = torch.cuda.get_rng_state_all() if loop.device.type == "cuda" else None
    start = time.perf_counter()
    loop.step(copied, batch_idx)
    if sync:
        sync()
    end = time.perf_counter()
    torch.set_rng_state(cpu_rng)
    if cuda_rng is not None:
        torch.cuda.set_rng_state_all(cuda_rng)
    return (end - start) * 1e3, end


class ListDataset(torch.utils.data.Dataset):
    """Ready-made batches served as they are (``DataLoader(ListDataset(batches), batch_size=None)``)."""

    def __init__(self, items: list[Any]) -> None:
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Any:
        return self.items[i]


#: Trainer keys the benchmark sets itself (a block of steps without loggers, checkpoints or validation).
_OWN_KEYS = {
    "_target_",
    "max_epochs",
    "max_steps",
    "logger",
    "callbacks",
    "enable_checkpointing",
    "enable_progress_bar",
    "enable_model_summary",
    "limit_train_batches",
    "limit_val_batches",
    "num_sanity_val_steps",
    "default_root_dir",
    "profiler",
}


def make_trainer(
    cfg: Any, stage: str, root: str, callbacks: list[Any], steps: int, profiler: Any = None, **extra: Any
) -> Any:
    """A Trainer with ``stage``'s settings (device, precision, clipping, logging interval...) for ``steps`` batches of
    one epoch, without loggers, checkpoints, progress bar or validation."""
    kwargs = {k: v for k, v in trainer_config(cfg, stage).items() if k not in _OWN_KEYS}
    kwargs.update(extra)
    return L.Trainer(
        **kwargs,
        max_epochs=1,
        limit_train_batches=steps,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=callbacks,
        default_root_dir=root,
        profiler=profiler,
    )


def lightning_block(
    cfg: Any, stage: str, module: Any, batches: list[dict[str, Any]], steps: int, root: str, skip: int = 1
) -> list[float]:
    """``steps`` training steps of ``module`` through ``Trainer.fit`` on ``batches`` (in memory, cycled): the
    milliseconds between consecutive batch starts, the first ``skip`` dropped. The Trainer's set-up (before the first
    batch) and tear-down (after the last batch starts) are outside the measured steps."""
    return _fit_block(cfg, stage, module, batches, steps, root, StepTimer()).intervals_ms(skip)


def _fit_block(
    cfg: Any, stage: str, module: Any, batches: list[dict[str, Any]], steps: int, root: str, timer: Any
) -> Any:
    """``Trainer.fit`` of ``module`` for ``steps`` of ``batches`` with ``timer`` (a :class:`StepTimer`, kept out of
    :attr:`StepTimer.instances`) as its one callback; returns the timer."""
    StepTimer.instances.remove(timer)
    trainer = make_trainer(cfg, stage, root, [timer], steps)
    with _quiet():
        trainer.fit(module, train_dataloaders=block_loader(batches, steps))
    return timer


def paired_lightning_block(
    cfg: Any, stage: str, module: Any, batches: list[dict[str, Any]], steps: int, root: str, skip: int = 2
) -> tuple[list[float], list[float]]:
    """:func:`lightning_block` with a :class:`PairedStepTimer`: ``(lightning, plain)`` milliseconds per step, each
    Lightning step paired with the plain step of a twin of ``module`` on the same batch just before it."""
    timer = PairedStepTimer(precision_of(cfg, stage))
    return _fit_block(cfg, stage, module, batches, steps, root, timer).pairs_ms(skip)


def paired_plain_block(
    loop: PlainLoop, batches: list[dict[str, Any]], steps: int, skip: int = 2
) -> tuple[list[float], list[float]]:
    """The pairing's own control: ``loop`` on ``batches`` with a twin's plain step (:func:`twin_step`) before each
    of its steps, timed as :class:`PairedStepTimer` times a run. Both sides run the same code, so their per-step ratio is 1 up to what
    the pairing itself resolves. Returns ``(host, twin)`` milliseconds per step, ``skip`` leading pairs dropped."""
    import copy

    loop.module.to(loop.device).train()
    twin = PlainLoop(copy.deepcopy(loop.module), loop.precision, loop.device)
    twin.module.train()
    sync = sync_for(loop.device)
    host_ms: list[float] = []
    twin_ms: list[float] = []
    for i, batch in enumerate(block_loader(batches, steps)):
        ms, middle = twin_step(twin, batch, i)
        loop.step(batch, i)
        if sync:
            sync()
        host_ms.append((time.perf_counter() - middle) * 1e3)
        twin_ms.append(ms)
    return host_ms[skip:], twin_ms[skip:]


def joined_pairs(runs: int, block: Any) -> tuple[list[float], list[float]]:
    """``block()`` → ``(a_ms, b_ms)`` pairs of one run, ``runs`` times, the runs' pairs joined in order."""
    a: list[float] = []
    b: list[float] = []
    for _ in range(runs):
        x, y = block()
        a += x
        b += y
    return a, b


def write_script_json(path: Any, overrides: list[str], results: dict[str, Any], **settings: Any) -> None:
    """Write a benchmark script's ``results`` to ``path`` as JSON beside what they were measured with (torch
    version, threads, whether bf16 is native, the Hydra overrides and the script's ``settings``)."""
    import json
    from pathlib import Path

    from handpose.utils.hardware import cpu_has_native_bf16

    info = {"torch": torch.__version__, "threads": torch.get_num_threads(), "native_bf16": cpu_has_native_bf16(),
            "overrides": list(overrides), **settings}  # fmt: skip
    Path(path).write_text(json.dumps({"info": info, "results": results}, indent=2))


def images_per_second(batch: int, step_ms: float) -> float:
    return batch / (step_ms / 1e3) if step_ms and step_ms > 0 else float("nan")


def parameter_bytes(module: torch.nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in module.parameters())


def buffer_bytes(module: torch.nn.Module) -> int:
    return sum(b.numel() * b.element_size() for b in module.buffers())
