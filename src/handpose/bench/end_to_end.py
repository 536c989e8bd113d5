"""End to end: the default run's training images/s through :func:`handpose.train.run` vs the in-memory plain loop.

One side is a real run of the entry point's code (``handpose.train.run`` on the composed config with
``stages=[<stage>]``, ``stage.<stage>.max_batches=N``, ``test=false``, CSV logs; its data module, loader workers,
callbacks, checkpoint callbacks and loggers as configured), timed from inside by a callback added to its callbacks
(``+callbacks.bench_step_timer``), so the run's set-up and its final checkpoint are outside the measured steps. The
other side is :class:`~handpose.bench.common.PlainLoop` on batches already in memory: the ceiling for this model on
this machine. Target: ≥ 0.9× the plain loop.

With an in-process loader (``data.num_workers=0``, this project's setting on a 2-core CPU) the two sides run in step:
:class:`~handpose.bench.common.PairedStepTimer` makes one plain step of a twin of the module on the same batch before
each of the run's steps, so every pair of steps is measured within a second and the figure's spread is that of the
per-step ratios (``settings.pairing: "step"``). With loader workers that would hide part of the run's data wait, so
there one run of ``N`` batches alternates with a block of ``N`` plain steps, repeated (``"block"``).
"""

from __future__ import annotations

from typing import Any

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave, median, side

TARGET = (">=", 0.9)
TIMER = "+callbacks.bench_step_timer._target_=handpose.bench.common.{}"


def _run(ctx: Context, stage: str, steps: int, tag: str, timer: str) -> Any:
    """One ``handpose.train.run`` of ``stage`` for ``steps`` batches with the callback ``timer`` (a class of
    :mod:`handpose.bench.common`) among its callbacks; returns that callback."""
    from handpose.train import run

    out_dir = ctx.work_dir / f"e2e-{stage}-{tag}"
    overrides = ctx.all_overrides(
        f"stages=[{stage}]",
        "test=false",
        "report_mean_pose_baseline=false",
        f"stage.{stage}.max_batches={steps}",
        "logger=csv",
        TIMER.format(timer),
    )
    cfg = common.compose(overrides, output_dir=str(out_dir), cache_dir=ctx.cache_dir)
    common.StepTimer.instances.clear()
    with common.quiet():
        run(cfg)
    found = common.StepTimer.instances[-1]
    common.StepTimer.instances.clear()
    return found


def train_run_steps(ctx: Context, stage: str, steps: int, tag: str) -> list[float]:
    """Step times (ms) of one ``handpose.train.run`` of ``stage`` for ``steps`` batches."""
    return _run(ctx, stage, steps, tag, "StepTimer").intervals_ms(skip=1)


def paired_run_steps(ctx: Context, stage: str, steps: int, tag: str) -> tuple[list[float], list[float]]:
    """``(run, plain)`` step times (ms) of one ``handpose.train.run`` of ``stage`` for ``steps`` batches, each of its
    steps paired with a plain step of a twin on the same batch (:class:`~handpose.bench.common.PairedStepTimer`);
    the first two pairs dropped (the run's first steps warm its caches)."""
    return _run(ctx, stage, steps, tag, "PairedStepTimer").pairs_ms(skip=2)


def run_stage(ctx: Context, stage: str) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    precision = common.precision_of(cfg, stage)
    workers = int(cfg.data.num_workers)
    settings = {
        "stage": stage,
        "image_size": int(cfg.data.image_size),
        "num_workers": workers,
        "precision": precision,
        "backbone": str(cfg.model.backbone),
    }
    if workers == 0:
        # one or two runs of a few dozen batches (within the first epoch: no validation between two steps)
        steps, runs = ctx.pick(5, 14, 36), ctx.pick(1, 1, 2)
        count = iter(range(runs))
        run_ms, plain_ms = common.joined_pairs(
            runs, lambda: paired_run_steps(ctx, stage, steps, f"paired{next(count)}")
        )
        bs = int(cfg.data.batch_size)
        times = {"train": run_ms, "plain": plain_ms}
        repeats = len(run_ms)
        settings.update(pairing="step", runs=runs, steps_per_run=steps)
        note = (
            f"{runs} run(s) of {steps} batches, each of the run's steps right after one plain step of a twin of the "
            "module on the same batch (PairedStepTimer); a sample is one step, the spread that of the per-step "
            "ratios, the ratio their median (the first two and the last step of a run not counted)"
        )
    else:
        steps, repeats = ctx.pick(4, 12, 24), ctx.pick(1, 2, 6)  # six: one block's ratio varies by 10-30 % here
        batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
        bs = common.batch_size(batches[0])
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
        settings.update(pairing="block", steps_per_repeat=steps - 2)
        note = (
            f"each repeat: one run of {steps} batches (validation, test and the final checkpoint outside the measured "
            "steps) and one block of the same number of plain steps (loader workers: no step-by-step pairing, as a "
            "twin's step would give the workers time the run does not have)"
        )
    settings["batch"] = bs
    rate = {k: [common.images_per_second(bs, t) for t in v] for k, v in times.items()}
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
            notes=[note],
            warmup=0,
            paired=settings["pairing"] == "step",
        )
    ]


UNITS = [
    Unit(f"end_to_end.{s}", lambda ctx, s=s: run_stage(ctx, s), f"stage {s}: handpose.train.run img/s vs plain loop")
    for s in common.STAGES
]
