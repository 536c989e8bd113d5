"""Data: the project's sample pipeline vs torchvision.transforms.v2, loader throughput vs ``num_workers``, and the
share of each training step spent waiting for data.

* ``data.pipeline``: :class:`~handpose.data.sample.SampleBuilder` (one ``cv2.warpAffine`` of the original image
  onto the crop, colour jitter on the crop in numpy/OpenCV, normalisation) against :class:`TorchvisionPipeline`,
  the same work written with ``torchvision.transforms.v2.functional`` (one ``affine`` onto a canvas + ``center_crop``,
  ``adjust_brightness/contrast/saturation/hue``, ``gaussian_blur``, ``to_dtype`` + ``normalize``; the joints as
  ``tv_tensors.KeyPoints`` through the same ops), on the same decoded training images with the same random draws
  (so the geometry and the colour factors agree; how well the outputs agree is reported).
* ``data.loader``: the training loader of the run's data module (its dataset, seeded sampler and batch size) with
  ``num_workers`` = 0, 1, ... ``os.cpu_count()``: images per second in steady state (fresh workers every repeat; the
  batches that arrive while the workers start are not counted).
* ``data.wait.<stage>``: ``Trainer.fit`` on the run's data module as configured; the time Lightning spends in the
  loader's ``__next__`` (its ``train_dataloader_next`` profiler action) over the whole step time, in the same steps.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave, timed_side

# ----------------------------------------------------------------------------------------------------------------
# The torchvision pipeline
# ----------------------------------------------------------------------------------------------------------------


class TorchvisionPipeline:
    """A :class:`~handpose.data.sample.SampleBuilder`'s training sample built with ``torchvision.transforms.v2``.

    Same draws from ``rng`` in the same order (rotation, scale, shift, then brightness, contrast, saturation, hue,
    blur, σ) and the same geometry: mirror left hands, rotate about the principal point, a square crop of side
    ``scale_factor`` × the rotated joints' box around its (jittered) centre. Returns ``image (3, S, S)`` float32
    normalised, ``joints2d (21, 2)`` crop px and ``joints3d (21, 3)`` mm root-relative in the rotated frame.
    """

    def __init__(self, builder: Any) -> None:
        from torchvision import tv_tensors
        from torchvision.transforms.v2 import functional as F

        self.F, self.tv = F, tv_tensors
        self.size = builder.image_size
        self.scale_factor = builder.scale_factor
        self.augment = builder.augment
        self.mean, self.std = list(builder.mean), list(builder.std)

    def __call__(self, record: Any, image: np.ndarray, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        from handpose.data.sample import rotation_z

        F, aug, S = self.F, self.augment, self.size
        theta = math.radians(float(rng.uniform(-aug.rotation_deg, aug.rotation_deg)))
        scale = float(rng.uniform(*aug.scale_range))
        shift = rng.uniform(-aug.translation, aug.translation, size=2)

        img = torch.from_numpy(image).permute(2, 0, 1)  # (3, H, W) uint8, a view
        height, width = img.shape[-2:]
        kp = self.tv.KeyPoints(torch.as_tensor(record.joints2d, dtype=torch.float32), canvas_size=(height, width))
        cx, cy = float(record.K[0, 2]), float(record.K[1, 2])
        joints3d = np.asarray(record.joints3d, dtype=np.float64)
        if record.is_left:
            img, kp = F.horizontal_flip(img), F.horizontal_flip(kp)
            cx = (width - 1.0) - cx
            joints3d = joints3d * np.array([-1.0, 1.0, 1.0])
        # crop placement from the joints rotated about the principal point (as the builder places it)
        c, s = math.cos(theta), math.sin(theta)
        pts = np.asarray(kp, dtype=np.float64) - (cx, cy)
        rotated = pts @ np.array([[c, s], [-s, c]]) + (cx, cy)
        lo, hi = rotated.min(axis=0), rotated.max(axis=0)
        side_px = max(float((hi - lo).max()), 1.0) * self.scale_factor * scale
        centre = 0.5 * (lo + hi) + shift * side_px
        # the original-image point that lands on the crop centre, then one affine (rotation + scale about it, and a
        # translation onto the canvas centre) and a centre crop
        back = (centre - (cx, cy)) @ np.array([[c, -s], [s, c]]) + (cx, cy)
        top, left = int(round((height - S) / 2.0)), int(round((width - S) / 2.0))
        target = np.array([left + (S - 1) / 2.0, top + (S - 1) / 2.0])
        args = dict(
            angle=math.degrees(theta),
            translate=list(target - back),
            scale=S / side_px,
            shear=[0.0, 0.0],
            center=list(back),
        )
        img = F.center_crop(F.affine(img, interpolation=F.InterpolationMode.BILINEAR, **args), [S, S])
        kp = F.center_crop(F.affine(kp, **args), [S, S])

        b, ct, sat, h = aug.color_jitter
        fb = float(rng.uniform(max(0.0, 1.0 - b), 1.0 + b))
        fc = float(rng.uniform(max(0.0, 1.0 - ct), 1.0 + ct))
        fs = float(rng.uniform(max(0.0, 1.0 - sat), 1.0 + sat))
        dh = float(rng.uniform(-h, h))
        blur = rng.random() < aug.blur_prob
        sigma = float(rng.uniform(0.5, 1.5))
        img = F.adjust_saturation(F.adjust_contrast(F.adjust_brightness(img, fb), fc), fs)
        if dh != 0.0:
            img = F.adjust_hue(img, dh)
        if blur:
            k = 2 * math.ceil(3 * sigma) + 1
            img = F.gaussian_blur(img, [k, k], [sigma, sigma])
        img = F.normalize(F.to_dtype(img, torch.float32, scale=True), self.mean, self.std)

        rotated3d = joints3d @ rotation_z(theta).T
        return {
            "image": img.contiguous(),
            "joints2d": kp.as_subclass(torch.Tensor).float(),
            "joints3d": torch.as_tensor(rotated3d - rotated3d[0], dtype=torch.float32),
        }


def run_pipeline(ctx: Context) -> list[dict[str, Any]]:
    from handpose.data.image_io import load_image
    from handpose.data.sample import AugmentConfig, SampleBuilder, denormalize_image
    from handpose.data.sampler import sample_rng

    cfg = common.ctx_config(ctx)
    dm = ctx.cached(f"dm:{id(cfg)}", lambda: common.datamodule(cfg))
    records = dm.datasets["train"].records
    n = min(len(records), ctx.pick(8, 64, 64))
    repeats, warmup = ctx.pick(2, 4, 7), ctx.pick(0, 1, 1)
    builder = SampleBuilder(
        image_size=int(cfg.data.image_size),
        scale_factor=float(cfg.data.scale_factor),
        augment=AugmentConfig(**OmegaConf.to_container(cfg.data.augment)),
    )
    tv = TorchvisionPipeline(builder)
    images = [load_image(r.image_path) for r in records[:n]]  # decoded once: both sides start from the same arrays

    batch = max(1, int(cfg.data.batch_size))

    def builder_side() -> float:  # as the training loader does it: a batch at a time
        t0 = time.perf_counter()
        for start in range(0, n, batch):
            idx = range(start, min(n, start + batch))
            builder.batch([records[i] for i in idx], [images[i] for i in idx], [sample_rng(0, 0, i) for i in idx])
        return (time.perf_counter() - t0) * 1e3 / n

    def tv_side() -> float:
        t0 = time.perf_counter()
        for i in range(n):
            tv(records[i], images[i], sample_rng(0, 0, i))
        return (time.perf_counter() - t0) * 1e3 / n

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in a data-loader worker (PyTorch sets one thread there)
    try:
        with torch.no_grad():
            times = interleave({"builder": builder_side, "torchvision": tv_side}, repeats, warmup)
            # how close the two outputs are (same draws): joints in crop px, pixels in 8-bit levels
            d2, dpx = [], []
            for i in range(min(n, 16)):
                a, b = (
                    builder(records[i], images[i], sample_rng(0, 0, i)),
                    tv(records[i], images[i], sample_rng(0, 0, i)),
                )
                d2.append(float((a["joints2d"] - b["joints2d"]).norm(dim=-1).mean()))
                dpx.append(
                    float(
                        np.abs(
                            denormalize_image(a["image"]).astype(np.float32)
                            - denormalize_image(b["image"]).astype(np.float32)
                        ).mean()
                    )
                )
    finally:
        torch.set_num_threads(threads)
    settings = {
        "image_size": builder.image_size,
        "samples_per_repeat": n,
        "builder_batch": batch,
        "augment": OmegaConf.to_container(cfg.data.augment),
        "source_size": list(images[0].shape[:2]),
    }
    notes = [
        f"agreement on the same draws: joints2d {np.mean(d2):.2f} px apart on average, pixels {np.mean(dpx):.1f} "
        "of 255 (interpolation and colour-space details differ)",
        "one torch thread, as in a data-loader worker; image decoding (the same for both) is not timed; the builder "
        "also computes M, M_inv, K_crop and the visibility flags",
        f"the builder side runs as the training loader does: batches of {batch} built at once (SampleBuilder.batch: "
        "the geometry in array operations, one warp per image, the pixels finished as one stack, the batch collated); "
        "torchvision's side one sample at a time, not collated",
    ]
    return [
        figure(
            ctx,
            "data.pipeline",
            "sample pipeline: SampleBuilder vs torchvision.transforms.v2 (same work)",
            timed_side("handpose SampleBuilder (cv2 + numpy)", times["builder"], "ms/sample"),
            timed_side("torchvision.transforms.v2 functionals", times["torchvision"], "ms/sample"),
            repeats,
            "SampleBuilder time / torchvision time per augmented training sample",
            "lower",
            settings=settings,
            notes=notes,
            warmup=warmup,
        )
    ]


# ----------------------------------------------------------------------------------------------------------------
# Loader throughput
# ----------------------------------------------------------------------------------------------------------------


def _loader_with(loader: Any, workers: int) -> Any:
    """The training loader's dataset, sampler and batch size with ``workers`` processes (not persistent)."""
    return torch.utils.data.DataLoader(
        loader.dataset,
        batch_size=loader.batch_size,
        sampler=loader.sampler,
        num_workers=workers,
        persistent_workers=False,
        pin_memory=loader.pin_memory,
        drop_last=loader.drop_last,
        collate_fn=loader.collate_fn,
    )


def loader_images_per_s(loader: Any, workers: int, batches: int) -> float:
    """Steady-state images/s: a fresh iterator, ``2·workers + 1`` batches let through untimed (the workers start
    and fill their prefetch queues), then ``batches`` timed."""
    it = iter(loader)
    for _ in range(2 * workers + 1):
        next(it)
    t0 = time.perf_counter()
    images = 0
    for _ in range(batches):
        images += int(next(it)["image"].shape[0])
    seconds = time.perf_counter() - t0
    del it
    return images / seconds


def run_loader(ctx: Context) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    dm = ctx.cached(f"dm:{id(cfg)}", lambda: common.datamodule(cfg))
    base = dm.train_dataloader()
    counts = list(range(0, (os.cpu_count() or 1) + 1))
    timed = ctx.pick(2, 8, 12)
    need = 2 * counts[-1] + 1 + timed
    if len(base) < need:
        timed = max(1, len(base) - 2 * counts[-1] - 1)
    repeats, warmup = ctx.pick(1, 3, 5), 0
    loaders = {n: _loader_with(base, n) for n in counts}
    with common.quiet():
        rates = interleave(
            {f"w{n}": (lambda n=n: loader_images_per_s(loaders[n], n, timed)) for n in counts}, repeats, warmup
        )
    settings = {
        "batch": int(base.batch_size),
        "image_size": int(cfg.data.image_size),
        "timed_batches": timed,
        "configured_num_workers": int(cfg.data.num_workers),
        "cpu_count": os.cpu_count(),
    }
    b = timed_side("num_workers=0 (in the training process)", rates["w0"], "img/s")
    out = []
    for n in counts[1:]:
        out.append(
            figure(
                ctx,
                f"data.loader.workers_{n}",
                f"training loader: num_workers={n} vs 0",
                timed_side(f"num_workers={n}", rates[f"w{n}"], "img/s"),
                b,
                repeats,
                f"images/s with {n} worker{'s' if n > 1 else ''} / images/s with none",
                "higher",
                settings=settings,
                unit_id="data.loader",
                warmup=warmup,
                notes=[] if n <= (os.cpu_count() or 1) else ["more workers than cores"],
            )
        )
    return out


# ----------------------------------------------------------------------------------------------------------------
# Waiting for data inside the training step
# ----------------------------------------------------------------------------------------------------------------


def _fetch_profiler() -> Any:
    from lightning.pytorch.profilers import Profiler

    class FetchProfiler(Profiler):
        """Records only Lightning's ``train_dataloader_next`` action: (start time, seconds) per fetch."""

        def __init__(self) -> None:
            super().__init__()
            self.fetches: list[tuple[float, float]] = []
            self._open: dict[str, float] = {}

        def start(self, action_name: str) -> None:
            if action_name.endswith("train_dataloader_next"):
                self._open[action_name] = time.perf_counter()

        def stop(self, action_name: str) -> None:
            t0 = self._open.pop(action_name, None)
            if t0 is not None:
                self.fetches.append((t0, time.perf_counter() - t0))

        def summary(self) -> str:
            return ""

    return FetchProfiler()


def data_wait(cfg: Any, stage: str, module: Any, dm: Any, steps: int, root: str) -> tuple[float, float]:
    """One ``Trainer.fit`` of ``steps`` batches on ``dm``: (ms waiting for data, ms in total) over the steps between
    the second and the last batch start."""
    timer, profiler = common.StepTimer(), _fetch_profiler()
    common.StepTimer.instances.remove(timer)
    trainer = common.make_trainer(cfg, stage, root, [timer], steps, profiler=profiler)
    with common.quiet():
        trainer.fit(module, datamodule=dm)
    start, end = timer.stamps[1], timer.stamps[-1]
    waited = sum(d for t, d in profiler.fetches if start <= t < end)
    return waited * 1e3, (end - start) * 1e3


def run_wait(ctx: Context, stage: str, more: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx, *more)
    dm = common.datamodule(cfg)
    steps = ctx.pick(4, 12, 24)
    steps = min(steps, len(dm.train_dataloader()))
    repeats = ctx.pick(1, 2, 3)
    with common.quiet():
        module = common.build_stage(cfg, stage)
    root = str(ctx.work_dir / f"wait-{stage}")
    waits, totals = [], []
    for _ in range(repeats):
        w, t = data_wait(cfg, stage, module, dm, steps, root)
        waits.append(w / (steps - 2))
        totals.append(t / (steps - 2))
    fractions = [w / t for w, t in zip(waits, totals)]
    settings = {
        "stage": stage,
        "batch": int(cfg.data.batch_size),
        "num_workers": int(cfg.data.num_workers),
        "image_size": int(cfg.data.image_size),
        "steps_per_repeat": steps - 2,
        "precision": common.precision_of(cfg, stage),
    }
    fig = figure(
        ctx,
        f"data.wait.{stage}",
        f"stage {stage}: share of the training step spent waiting for data",
        timed_side("waiting for the next batch", waits, "ms/step"),
        timed_side("whole training step", totals, "ms/step"),
        repeats,
        "data wait / step time (the fraction of the step the model waits for the loader)",
        "lower",
        settings=settings,
        notes=[f"fraction per repeat: {', '.join(f'{f:.3f}' for f in fractions)}"],
        unit_id=f"data.wait.{stage}",
        warmup=0,
    )
    return [fig]


UNITS = [
    Unit("data.pipeline", run_pipeline, "SampleBuilder vs torchvision.transforms.v2"),
    Unit("data.loader", run_loader, "loader throughput vs num_workers"),
    *[
        Unit(f"data.wait.{s}", lambda ctx, s=s: run_wait(ctx, s), f"stage {s}: fraction of the step waiting for data")
        for s in common.STAGES
    ],
]
