"""Framework overhead: each stage's Lightning training step vs a plain PyTorch loop on the same module and batches.

Per repeat, one block of ``steps`` training steps through ``Trainer.fit`` (the stage's trainer settings: device,
precision, clipping, logging interval; no loggers, checkpoints or validation) and one block of the same steps in
:class:`~handpose.bench.common.PlainLoop`, on the same module and the same in-memory batches, the two blocks
interleaved with their order rotated. A step is the interval between two batch starts, so Lightning's per-step work
(batch transfer, hooks, ``self.log``, the optimiser closure) is inside it; the Trainer's set-up is not. Target:
Lightning ≤ 1.05× the plain loop.
"""

from __future__ import annotations

from typing import Any

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave, timed_side

TARGET = ("<=", 1.05)


def run_stage(ctx: Context, stage: str) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    steps = ctx.pick(4, 8, 12)
    repeats, warmup = ctx.pick(2, 4, 7), ctx.pick(0, 1, 1)
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    precision = common.precision_of(cfg, stage)
    with common.quiet():
        module = common.build_stage(cfg, stage)
    loop = common.PlainLoop(module, precision)
    root = str(ctx.work_dir / f"framework-{stage}")
    sides = {
        "lightning": lambda: common.lightning_block(cfg, stage, module, batches, steps, root),
        "plain": lambda: common.plain_block(loop, batches, steps),
    }
    times = interleave(sides, repeats, warmup)
    bs = common.batch_size(batches[0])
    settings = {
        "stage": stage,
        "batch": bs,
        "image_size": int(cfg.data.image_size),
        "backbone": str(cfg.model.backbone),
        "precision": precision,
        "steps_per_repeat": steps - 2,
        "device": "cpu",
    }
    return [
        figure(
            ctx,
            f"framework.{stage}",
            f"stage {stage}: Lightning training step vs plain PyTorch loop",
            timed_side("Lightning Trainer.fit", times["lightning"], "ms/step"),
            timed_side("plain PyTorch loop", times["plain"], "ms/step"),
            repeats,
            "Lightning time / plain-loop time per training step",
            "lower",
            TARGET,
            settings,
            notes=[
                "the same module and in-memory batches on both sides; each repeat's value is the median step of "
                f"a block of {steps} steps (its first and last step not counted)"
            ],
            warmup=warmup,
        )
    ]


UNITS = [
    Unit(f"framework.{s}", lambda ctx, s=s: run_stage(ctx, s), f"stage {s}: Lightning vs plain loop")
    for s in common.STAGES
]
