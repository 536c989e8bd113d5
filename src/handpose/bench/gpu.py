"""GPU mode (``python -m handpose.bench --gpu``, ``benchmarks/gpu_paper_config.sh``): the paper configuration on one
GPU — ResNet-50 at 224 px, batch 64, bf16 autocast (``budget=paper``; the embedded hand model instead of the
licensed MANO file, whose arrays have the same sizes) — in a few minutes.

* ``gpu.train.<stage>``: training images/s through ``Trainer.fit`` vs the plain PyTorch loop on the same module
  and in-memory batches (as ``framework.*``, on the GPU; each reading after ``torch.cuda.synchronize``).
* ``gpu.loader``: data-loader headroom — the training loader's steady-state images/s with the configured workers
  (``budget=paper``: 8) against stage I's training images/s, measured interleaved (> 1: the loader keeps up).
* ``gpu.wait.prior``: the share of stage I's training step spent waiting for the loader in a real ``Trainer.fit``.

The synthetic split is kept small (``data.num_samples``) so that rendering it on a fresh machine takes seconds.
``--device cpu`` runs the same code on the CPU (to check the script where there is no GPU; give it small sizes).
"""

from __future__ import annotations

import os
from typing import Any

import torch

from handpose.bench import common, data
from handpose.bench.core import Context, Unit, figure, interleave, median, side, skipped

#: The paper configuration, for the GPU mode (``ctx.overrides`` there).
PAPER = ["budget=paper", "hand_model=embedded", "data.num_samples={train:1024,val:64,test:64}"]
TARGET = (">=", round(1 / 1.05, 3))


def no_device(ctx: Context) -> str | None:
    if ctx.device == "cuda" and not torch.cuda.is_available():
        return "not run: no CUDA device on this machine (run benchmarks/gpu_paper_config.sh on a GPU machine)"
    return None


#: ``--device cpu``: the paper config's trainer on the CPU.
CPU_TRAINER = ("trainer.accelerator=cpu",)


def _cfg(ctx: Context) -> Any:
    return common.ctx_config(ctx, *(CPU_TRAINER if ctx.device == "cpu" else ()))


def run_train(ctx: Context, stage: str) -> list[dict[str, Any]]:
    fig_id, title = f"gpu.train.{stage}", f"GPU, paper configuration, stage {stage}: Lightning vs plain loop img/s"
    reason = no_device(ctx)
    if reason:
        return [skipped(ctx, fig_id, title, reason, unit_id=fig_id, gpu=True)]
    cfg = _cfg(ctx)
    device = torch.device(ctx.device)
    steps, repeats, warmup = ctx.pick(6, 22, 22), ctx.pick(2, 5, 5), 1
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    precision = common.precision_of(cfg, stage)
    with common.quiet():
        module = common.build_stage(cfg, stage)
    loop = common.PlainLoop(module, precision, device)
    root = str(ctx.work_dir / f"gpu-{stage}")
    times = interleave(
        {
            "lightning": lambda: common.lightning_block(cfg, stage, module, batches, steps, root),
            "plain": lambda: common.plain_block(loop, batches, steps),
        },
        repeats,
        warmup,
    )
    bs = common.batch_size(batches[0])
    rate = {k: [common.images_per_second(bs, t) for t in v] for k, v in times.items()}
    name = torch.cuda.get_device_name() if device.type == "cuda" else "cpu"
    settings = {
        "stage": stage,
        "device": name,
        "batch": bs,
        "image_size": int(cfg.data.image_size),
        "backbone": str(cfg.model.backbone),
        "precision": precision,
        "steps_per_repeat": steps - 2,
    }
    return [
        figure(
            ctx,
            fig_id,
            title,
            side(
                "Lightning Trainer.fit",
                median(rate["lightning"]),
                "img/s",
                rate["lightning"],
                step_ms=median(times["lightning"]),
            ),
            side("plain PyTorch loop", median(rate["plain"]), "img/s", rate["plain"], step_ms=median(times["plain"])),
            repeats,
            "Lightning img/s / plain-loop img/s",
            "higher",
            TARGET,
            settings,
            unit_id=fig_id,
            warmup=warmup,
            gpu=True,
        )
    ]


def run_loader(ctx: Context) -> list[dict[str, Any]]:
    fig_id, title = "gpu.loader", "GPU, paper configuration: data-loader img/s vs stage I training img/s (headroom)"
    reason = no_device(ctx)
    if reason:
        return [skipped(ctx, fig_id, title, reason, unit_id=fig_id, gpu=True)]
    cfg = _cfg(ctx)
    workers = int(cfg.data.num_workers)
    dm = ctx.cached(f"dm:{id(cfg)}", lambda: common.datamodule(cfg))
    loader = data._loader_with(dm.train_dataloader(), workers)
    timed = min(ctx.pick(3, 16, 16), len(loader) - 2 * workers - 1)
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    with common.quiet():
        module = common.build_stage(cfg, "prior")
    steps, repeats = ctx.pick(6, 22, 22), ctx.pick(2, 4, 4)
    root = str(ctx.work_dir / "gpu-loader")
    bs = common.batch_size(batches[0])
    values = interleave(
        {
            "loader": lambda: data.loader_images_per_s(loader, workers, timed),
            "train": lambda: common.images_per_second(
                bs, median(common.lightning_block(cfg, "prior", module, batches, steps, root))
            ),
        },
        repeats,
        warmup=1,
    )
    settings = {
        "num_workers": workers,
        "batch": bs,
        "image_size": int(cfg.data.image_size),
        "timed_batches": timed,
        "cpu_count": os.cpu_count(),
    }
    return [
        figure(
            ctx,
            fig_id,
            title,
            side(f"training loader, {workers} workers", median(values["loader"]), "img/s", values["loader"]),
            side("stage I Trainer.fit on in-memory batches", median(values["train"]), "img/s", values["train"]),
            repeats,
            "loader img/s / training img/s (> 1: the loader keeps up)",
            "higher",
            (">=", 1.0),
            settings,
            unit_id=fig_id,
            warmup=1,
            gpu=True,
        )
    ]


def run_wait(ctx: Context) -> list[dict[str, Any]]:
    fig_id = "gpu.wait.prior"
    reason = no_device(ctx)
    if reason:
        return [
            skipped(
                ctx,
                fig_id,
                "GPU, paper configuration: share of the stage I step spent waiting for data",
                reason,
                unit_id=fig_id,
                gpu=True,
            )
        ]
    figs = data.run_wait(ctx, "prior", CPU_TRAINER if ctx.device == "cpu" else ())
    for f in figs:
        f["id"], f["group"], f["title"] = fig_id, "gpu", "GPU, paper configuration: " + f["title"]
        f["command"] = ctx.command(fig_id, gpu=True)
    return figs


UNITS = [
    *[
        Unit(f"gpu.train.{s}", lambda ctx, s=s: run_train(ctx, s), f"GPU: stage {s} Lightning vs plain img/s", gpu=True)
        for s in common.STAGES
    ],
    Unit("gpu.loader", run_loader, "GPU: data-loader headroom", gpu=True),
    Unit("gpu.wait.prior", run_wait, "GPU: data wait in stage I's step", gpu=True),
]
