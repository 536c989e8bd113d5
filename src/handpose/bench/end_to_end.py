"""End to end: the default run's training images/s through :func:`handpose.train.run` vs the in-memory plain loop.

One side is a real run of the entry point's code (``handpose.train.run`` on the composed config with
``stages=[<stage>]``, ``stage.<stage>.max_batches=N``, ``test=false``, CSV logs; its data module, loader workers,
callbacks, checkpoint callbacks and loggers as configured), timed from inside by a
:class:`~handpose.bench.common.StepTimer` added to its callbacks (``+callbacks.bench_step_timer``), so the run's
set-up and its final checkpoint are outside the measured steps. The other side is
:class:`~handpose.bench.common.PlainLoop` on batches already in memory: the ceiling for this model on this machine.
Target: ≥ 0.9× the plain loop.
"""

from __future__ import annotations

from typing import Any

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave, median, side

TARGET = (">=", 0.9)
TIMER = "+callbacks.bench_step_timer._target_=handpose.bench.common.StepTimer"


def train_run_steps(ctx: Context, stage: str, steps: int, tag: str) -> list[float]:
    """Step times (ms) of one ``handpose.train.run`` of ``stage`` for ``steps`` batches."""
    from handpose.train import run

    out_dir = ctx.work_dir / f"e2e-{stage}-{tag}"
    overrides = ctx.all_overrides(
        f"stages=[{stage}]",
        "test=false",
        "report_mean_pose_baseline=false",
        f"stage.{stage}.max_batches={steps}",
        "logger=csv",
        TIMER,
    )
    cfg = common.compose(overrides, output_dir=str(out_dir), cache_dir=ctx.cache_dir)
    common.StepTimer.instances.clear()
    with common.quiet():
        run(cfg)
    timer = common.StepTimer.instances[-1]
    common.StepTimer.instances.clear()
    return timer.intervals_ms(skip=1)


def run_stage(ctx: Context, stage: str) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    steps = ctx.pick(4, 12, 24)
    repeats = ctx.pick(1, 2, 6)  # --full: six, as one repeat's ratio varies by 10-30 % on a shared 2-vCPU host
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    bs = common.batch_size(batches[0])
    precision = common.precision_of(cfg, stage)
    with common.quiet():
        module = common.build_stage(cfg, stage)
    loop = common.PlainLoop(module, precision)
    count = iter(range(1000))
    times = interleave(
        {
            "train": lambda: train_run_steps(ctx, stage, steps, str(next(count))),
            "plain": lambda: common.plain_block(loop, batches, steps),
        },
        repeats,
        warmup=0,
    )
    rate = {k: [common.images_per_second(bs, t) for t in v] for k, v in times.items()}
    settings = {
        "stage": stage,
        "batch": bs,
        "image_size": int(cfg.data.image_size),
        "num_workers": int(cfg.data.num_workers),
        "precision": precision,
        "steps_per_repeat": steps - 2,
        "backbone": str(cfg.model.backbone),
    }
    return [
        figure(
            ctx,
            f"end_to_end.{stage}",
            f"stage {stage}: training img/s of the default run vs the in-memory plain loop",
            side(
                "handpose.train.run (data module, workers, callbacks, CSV logs)",
                median(rate["train"]),
                "img/s",
                rate["train"],
                step_ms=median(times["train"]),
            ),
            side(
                "plain loop on in-memory batches",
                median(rate["plain"]),
                "img/s",
                rate["plain"],
                step_ms=median(times["plain"]),
            ),
            repeats,
            "run img/s / plain-loop img/s",
            "higher",
            TARGET,
            settings,
            notes=[
                f"each repeat: one run of {steps} batches (validation, test and the final checkpoint outside the "
                "measured steps) and one block of the same number of plain steps"
            ],
            warmup=0,
        )
    ]


UNITS = [
    Unit(f"end_to_end.{s}", lambda ctx, s=s: run_stage(ctx, s), f"stage {s}: handpose.train.run img/s vs plain loop")
    for s in common.STAGES
]
