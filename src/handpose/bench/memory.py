"""Memory: the peak resident memory of a short default-configuration training run, and each stage's checkpoint
size against its parameter bytes.

* ``memory.peak_rss``: ``python -m handpose.train`` as a child process (all three stages, ``max_batches`` each,
  no test, CSV logs, its own run folder) and, interleaved with it, a child that only imports what training imports;
  each child's ``ru_maxrss`` from ``os.wait4`` (through a small launcher process, see :data:`LAUNCHER`). That is the
  largest resident set of the child process itself (data-loader workers are processes of their own and are not
  added to it).
* ``memory.checkpoint.<stage>``: the file ``Trainer.save_checkpoint(weights_only=True)`` writes for the stage (what a
  finished stage keeps with ``keep_checkpoints=selected``) after one training step, vs the bytes of the stage's
  parameters. Buffers (the hand model's arrays, BatchNorm statistics) and the hyper-parameters account for the rest.
"""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import torch

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, median, side

IMPORTS = "import torch, torchvision, lightning, hydra, handpose.train, handpose.stages"


#: A small launcher process: starts the measured child, waits for it with ``os.wait4`` and prints its ``ru_maxrss``
#: (kB) and exit status. Measuring from this benchmark's own process would not do: Linux carries the high-water mark
#: of the address space a child was forked from through its ``exec``, so every child of a process that already
#: holds gigabytes would report at least that much. The launcher's own address space is small.
LAUNCHER = (
    "import os, subprocess, sys\n"
    "log = open(os.environ['HANDPOSE_BENCH_LOG'], 'w')\n"
    "p = subprocess.Popen(sys.argv[1:], stdout=log, stderr=subprocess.STDOUT)\n"
    "_, status, usage = os.wait4(p.pid, 0)\n"
    "print(usage.ru_maxrss, os.waitstatus_to_exitcode(status))\n"
)


def child_peak_rss_mb(argv: list[str], env: dict[str, str], log_path: str) -> float:
    """Run ``argv`` (through :data:`LAUNCHER`); its peak resident set in MB (``resource``-style ``ru_maxrss`` from
    ``os.wait4``). Raises if it fails."""
    done = subprocess.run(
        [sys.executable, "-c", LAUNCHER, *argv],
        env={**env, "HANDPOSE_BENCH_LOG": log_path},
        capture_output=True,
        text=True,
    )
    fields = done.stdout.split()
    if done.returncode != 0 or len(fields) != 2 or fields[1] != "0":
        tail = open(log_path).read()[-1500:] if os.path.exists(log_path) else done.stderr[-1500:]
        raise RuntimeError(f"child {' '.join(argv[:4])} ... failed (status {fields[1:] or done.returncode}):\n{tail}")
    return int(fields[0]) / 1024.0  # kB on Linux


def run_peak_rss(ctx: Context) -> list[dict[str, Any]]:
    steps = ctx.pick(1, 6, 20)
    env = {**os.environ, "WANDB_MODE": "disabled"}
    if ctx.cache_dir:
        env["HANDPOSE_CACHE"] = ctx.cache_dir
    repeats = ctx.pick(1, 1, 2)
    counter = iter(range(100))

    def train_child() -> float:
        run_dir = ctx.work_dir / f"rss-run-{next(counter)}"
        argv = [
            sys.executable,
            "-m",
            "handpose.train",
            *ctx.all_overrides(),
            "stages=[prior,generator,adversarial]",
            *[f"stage.{s}.max_batches={steps}" for s in common.STAGES],
            "test=false",
            "report_mean_pose_baseline=false",
            "logger=csv",
            f"hydra.run.dir={run_dir}",
        ]
        return child_peak_rss_mb(argv, env, str(ctx.work_dir / "rss-train.log"))

    def import_child() -> float:
        return child_peak_rss_mb([sys.executable, "-c", IMPORTS], env, str(ctx.work_dir / "rss-import.log"))

    values: dict[str, list[float]] = {"train": [], "import": []}
    for i in range(repeats):
        order = [("train", train_child), ("import", import_child)]
        for name, fn in order if i % 2 == 0 else order[::-1]:
            values[name].append(fn())
    cfg = common.ctx_config(ctx)
    settings = {
        "stages": list(common.STAGES),
        "max_batches_per_stage": steps,
        "batch": int(cfg.data.batch_size),
        "image_size": int(cfg.data.image_size),
        "num_workers": int(cfg.data.num_workers),
        "backbone": str(cfg.model.backbone),
    }
    return [
        figure(
            ctx,
            "memory.peak_rss",
            "peak resident memory: a short default-configuration run vs importing the same code",
            side("python -m handpose.train (3 stages, short)", median(values["train"]), "MB", values["train"]),
            side(f"python -c '{IMPORTS}'", median(values["import"]), "MB", values["import"]),
            repeats,
            "peak RSS of the training run / peak RSS of the imports alone",
            "lower",
            settings=settings,
            notes=["ru_maxrss of each child process (os.wait4); data-loader worker processes are not added"],
            warmup=0,
        )
    ]


def run_checkpoint(ctx: Context) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    out = []
    for stage in common.STAGES:
        with common.quiet():
            module = common.build_stage(cfg, stage)
        root = ctx.work_dir / f"ckpt-{stage}"
        trainer = common.make_trainer(cfg, stage, str(root), [], 1)
        loader = torch.utils.data.DataLoader(common.ListDataset(batches[:1]), batch_size=None)
        with common.quiet():
            trainer.fit(module, train_dataloaders=loader)
        path = root / "weights.ckpt"
        trainer.save_checkpoint(path, weights_only=True)
        size = path.stat().st_size
        params, buffers = common.parameter_bytes(module), common.buffer_bytes(module)
        mb = 1024.0 * 1024.0
        out.append(
            figure(
                ctx,
                f"memory.checkpoint.{stage}",
                f"stage {stage}: weights-only checkpoint file vs parameter bytes",
                side("Trainer.save_checkpoint(weights_only=True)", size / mb, "MB"),
                side(
                    f"{sum(p.numel() for p in module.parameters()):,} parameters (fp32)",
                    params / mb,
                    "MB",
                    buffer_mb=buffers / mb,
                ),
                1,
                "file size / parameter bytes",
                "lower",
                settings={"stage": stage, "backbone": str(cfg.model.backbone)},
                notes=[f"buffers: {buffers / mb:.2f} MB (hand-model arrays, BatchNorm statistics)"],
                unit_id="memory.checkpoint",
                warmup=0,
            )
        )
    return out


UNITS = [
    Unit("memory.peak_rss", run_peak_rss, "peak RSS of a short training run vs the imports alone (child processes)"),
    Unit("memory.checkpoint", run_checkpoint, "weights-only checkpoint size per stage vs parameter bytes"),
]
