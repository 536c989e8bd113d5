"""Framework overhead: each stage's Lightning training step vs a plain PyTorch loop on the same module and batches.

One or two runs of ``steps`` training steps through ``Trainer.fit`` (the stage's trainer settings: device,
precision, clipping, logging interval; no loggers, checkpoints or validation) on in-memory batches, each Lightning
step right after one :class:`~handpose.bench.common.PlainLoop` step of a twin of the module (a copy taken when
training starts, with its own optimiser) on the same batch (:class:`~handpose.bench.common.PairedStepTimer`). A
Lightning step is the interval from the end of the twin's step to the next batch start, so Lightning's per-step work
(batch transfer, hooks, ``self.log``, the optimiser closure) is inside it; the Trainer's set-up is not. Every pair is
measured within a second, so the figure's spread is that of the per-step ratios, not of this host's speed drifting
between blocks. Target: Lightning ≤ 1.05× the plain loop.

``framework.pairing_control`` is the method's own control: a plain loop paired with its twin the same way (the same
code on both sides), whose ratio should be 1 and whose spread is what the pairing resolves.
"""

from __future__ import annotations

from typing import Any

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, timed_side

TARGET = ("<=", 1.05)


def _settings(cfg: Any, stage: str, batch: int, precision: str, runs: int, steps: int) -> dict[str, Any]:
    return {
        "stage": stage,
        "batch": batch,
        "image_size": int(cfg.data.image_size),
        "backbone": str(cfg.model.backbone),
        "precision": precision,
        "pairing": "step",
        "runs": runs,
        "steps_per_run": steps,
        "device": "cpu",
    }


def run_stage(ctx: Context, stage: str) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    steps = ctx.pick(5, 14, 36)
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    precision = common.precision_of(cfg, stage)
    with common.quiet():
        module = common.build_stage(cfg, stage)
    root = str(ctx.work_dir / f"framework-{stage}")
    runs = ctx.pick(1, 1, 2)
    lightning, plain = common.joined_pairs(
        runs, lambda: common.paired_lightning_block(cfg, stage, module, batches, steps, root)
    )
    bs = common.batch_size(batches[0])
    return [
        figure(
            ctx,
            f"framework.{stage}",
            f"stage {stage}: Lightning training step vs plain PyTorch loop",
            timed_side("Lightning Trainer.fit", lightning, "ms/step"),
            timed_side("plain PyTorch loop (a twin of the module, in step)", plain, "ms/step"),
            len(lightning),
            "Lightning time / plain-loop time per training step",
            "lower",
            TARGET,
            _settings(cfg, stage, bs, precision, runs, steps),
            notes=[
                (
                    f"{runs} Trainer.fit run(s) of {steps} steps on in-memory batches, each Lightning step right after "
                    "the twin's plain step on the same batch; a sample is one step (the first two and the last of a "
                    "run not counted); the ratio is the median of the per-step ratios"
                )
            ],
            warmup=2,
            paired=True,
        )
    ]


def pairing_control(ctx: Context) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    stage = "prior"
    steps = ctx.pick(5, 14, 36)
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    precision = common.precision_of(cfg, stage)
    with common.quiet():
        module = common.build_stage(cfg, stage)
    loop = common.PlainLoop(module, precision)
    runs = ctx.pick(1, 1, 2)
    host, twin = common.joined_pairs(runs, lambda: common.paired_plain_block(loop, batches, steps))
    return [
        figure(
            ctx,
            "framework.pairing_control",
            "the pairing's control: a plain loop vs its twin stepping before it (the same code on both sides)",
            timed_side("plain loop (the host)", host, "ms/step"),
            timed_side("plain loop (the twin, one step before each of the host's)", twin, "ms/step"),
            len(host),
            "host time / twin time per training step (1 if the pairing is fair)",
            "none",
            None,
            _settings(cfg, stage, common.batch_size(batches[0]), precision, runs, steps),
            notes=[
                (
                    "what the framework and end-to-end figures' step-by-step pairing resolves: its ratio's distance "
                    "from 1 is a bias of the position in a pair, its spread the noise left in one pair"
                )
            ],
            warmup=2,
            paired=True,
        )
    ]


UNITS = [
    Unit(f"framework.{s}", lambda ctx, s=s: run_stage(ctx, s), f"stage {s}: Lightning vs plain loop")
    for s in common.STAGES
]
UNITS.append(Unit("framework.pairing_control", pairing_control, "the pairing's control: a plain loop vs its twin"))
