"""Precision and layout per stage: bf16 autocast vs fp32, channels-last vs contiguous (NCHW) encoder input,
``torch.compile`` of the encoder vs eager, the small-map weight gradient as one matrix product vs the library's
kernel, and the prior's global rotation from read-out joints vs the regressor's 6D output — each with the validation
EPE after the same short training.

Six copies of the stage start from the same seed (the same initial weights) and train in lockstep on the same
batches of the synthetic training set, one step each per batch in rotating order, with the plain PyTorch loop
(:class:`~handpose.bench.common.PlainLoop`); every step is timed, the first ``warmup`` steps (which include
compilation for the compiled copy) are not counted. Then each copy is evaluated on the validation split in its own
precision (root-relative EPE, mm), so a speed-up that costs accuracy shows next to it. The copies vary one setting
each around the stage's ``trainer.precision`` — by default what it resolves to on this machine
(:func:`handpose.utils.hardware.auto_precision`), or a ``trainer.precision=`` override given to the benchmark:

* ``base``: the default (``bf16-mixed`` where bf16 is native, else ``32-true``; channels-last encoder, eager);
* ``other``: the other precision;
* ``nchw``: the default precision, contiguous encoder input and weights (``channels_last=False``);
* ``compiled``: the default with the encoder ``nn.Module.compile()``-d (inductor). Evaluated eagerly (the same
  weights; compiling the eval-mode graph again would take as long as the first compile);
* ``library_wgrad``: the default with ``small_map_wgrad=0``: every convolution's weight gradient from the library's
  kernel (:mod:`handpose.models.conv`; the default takes it as one matrix product on maps of ≤ 4 positions, in fp32
  only, so under bf16 the two copies compute alike);
* ``other_rotation``: the default with the other ``model.rotation`` (``6d`` where the config reads the rotation out,
  as the CPU default does; ``readout`` where it is ``6d``): what the read-out layer and the palm-frame rotation cost
  a step, and what they change in a short training.

Where bf16 is emulated (a CPU without AMX or AVX-512 BF16, where a bf16 step takes about ten times an fp32 one), the
bf16 copy is timed over its first :data:`EMULATED_STEPS` steps only and not evaluated: its figure keeps the step-time
ratio and says why it has no EPE.

Generator and adversarial copies start from random weights (not from a trained stage I): the comparison is between
the copies, not with a full run.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import torch

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, skipped, timed_side

#: Steps the bf16 copy is timed for where bf16 is emulated (then dropped: its EPE is not measured).
EMULATED_STEPS = 8


def variants(default: str, rotation: str) -> dict[str, dict[str, Any]]:
    """The six copies around the machine's default precision ``default`` (``bf16-mixed`` or ``32-true``) and the
    configured ``model.rotation``; ``small_map_wgrad`` and ``rotation`` None keep the configured value."""
    other = "32-true" if default == "bf16-mixed" else "bf16-mixed"
    same = {"channels_last": True, "compile": False, "small_map_wgrad": None, "rotation": None}
    return {
        "base": {"precision": default, **same},
        "other": {"precision": other, **same},
        "nchw": {"precision": default, **same, "channels_last": False},
        "compiled": {"precision": default, **same, "compile": True},
        "library_wgrad": {"precision": default, **same, "small_map_wgrad": 0},
        "other_rotation": {"precision": default, **same, "rotation": "6d" if rotation == "readout" else "readout"},
    }


def comparisons(default: str, rotation: str) -> list[tuple[str, str, str, str, str]]:
    """(figure suffix, title, side a, side b, what the ratio means) for the copies of :func:`variants`."""
    bf16, fp32 = ("base", "other") if default == "bf16-mixed" else ("other", "base")
    readout, six_d = ("base", "other_rotation") if rotation == "readout" else ("other_rotation", "base")
    short = "bf16" if default == "bf16-mixed" else "fp32"
    return [
        ("bf16_vs_fp32", "bf16 autocast vs fp32", bf16, fp32, "bf16 step time / fp32 step time"),
        (
            "channels_last",
            "channels-last vs contiguous (NCHW) encoder",
            "base",
            "nchw",
            f"channels-last step time / NCHW step time (both {short})",
        ),
        (
            "compile",
            "torch.compile(encoder) vs eager",
            "compiled",
            "base",
            f"compiled step time / eager step time (both {short})",
        ),
        (
            "small_map_wgrad",
            "small-map weight gradient as one matrix product vs the library's kernel",
            "base",
            "library_wgrad",
            f"step time with / without the matrix-product weight gradient on small maps (both {short})",
        ),
        (
            "readout_rotation",
            "global rotation from read-out joints vs the regressor's 6D output",
            readout,
            six_d,
            f"step time with the read-out rotation / with the 6D output (both {short})",
        ),
    ]


def compile_skipped(ctx: Context) -> str | None:
    """Why the compiled copy is left out, or None where it is measured: compiling the encoder takes about a minute
    per stage on a 2-core CPU, longer than the rest of a stage's standard-size run (about 40 s), so only ``--full``
    measures it (where it has been 0.995-1.04 times the eager step so far: ``docs/performance.md``)."""
    if ctx.size == "full":
        return None
    flag = "under --quick" if ctx.quick else "at the standard size"
    return f"skipped {flag}: compiling the encoder takes about a minute per stage on a 2-core CPU; --full measures it"


def _evaluate(module: Any, loop: common.PlainLoop, loader: Any, limit: int | None) -> float:
    """Root-relative validation EPE (mm) of ``module`` in ``loop``'s precision."""
    module.eval()
    metric = module.val_metric
    metric.reset()
    with torch.no_grad(), loop.autocast():
        for batch in itertools.islice(loader, limit):
            pred3d, pred2d = module.predict_joints(batch)
            metric.update(pred3d, pred2d, batch)
    epe = float(metric.compute()[module.headline]["epe_mean"])
    metric.reset()
    module.train()
    return epe


def run_stage(ctx: Context, stage: str) -> list[dict[str, Any]]:
    from handpose.utils.hardware import auto_precision, cpu_has_native_bf16

    cfg = common.ctx_config(ctx)
    steps = max(2, ctx.steps or ctx.pick(4, 40, 200))
    warmup = min(ctx.pick(1, 5, 5), steps - 1)  # the first step of the compiled copy compiles: never timed
    default = common.precision_of(cfg, stage)  # the machine's choice unless trainer.precision= says otherwise
    if default not in ("bf16-mixed", "32-true"):
        default = auto_precision("cpu")
    emulated = not cpu_has_native_bf16()
    rotation = str(cfg.model.rotation)
    copies = variants(default, rotation)
    compile_note = compile_skipped(ctx)
    names = [n for n in copies if not (compile_note and copies[n]["compile"])]
    modules, loops = {}, {}
    with common.quiet():
        for name in names:
            v = copies[name]
            extra = {} if v["small_map_wgrad"] is None else {"small_map_wgrad": v["small_map_wgrad"]}
            if v["rotation"] is not None:
                extra["rotation"] = v["rotation"]
            modules[name] = common.build_stage(cfg, stage, channels_last=v["channels_last"], **extra)
            if v["compile"]:
                modules[name].prior.encoder.compile()
            loops[name] = common.PlainLoop(modules[name], v["precision"])
    dm = ctx.cached(f"dm:{id(cfg)}", lambda: common.datamodule(cfg))
    batches = common.cycle(dm.train_dataloader())
    times: dict[str, list[float]] = {n: [] for n in names}
    bf16_copy = next(n for n in names if copies[n]["precision"] == "bf16-mixed")
    dropped: set[str] = set()
    for i in range(steps):
        if emulated and i == warmup + EMULATED_STEPS and bf16_copy in loops:
            loops.pop(bf16_copy), dropped.add(bf16_copy)  # timed enough; training it to the end would take hours
        batch = next(batches)
        k = i % len(names)
        for name in list(names[k:] + names[:k]):
            if name not in loops:
                continue
            t0 = time.perf_counter()
            try:
                loops[name].step(batch, i)
            except Exception as e:  # noqa: BLE001 - a compile failure must not stop the other variants
                if not copies[name]["compile"]:
                    raise
                compile_note = (
                    f"torch.compile failed on this machine ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
                )
                loops.pop(name), modules.pop(name)
                continue
            if i >= warmup:
                times[name].append((time.perf_counter() - t0) * 1e3)
    val_limit = ctx.pick(2, None, None)
    epe: dict[str, float | None] = {name: None for name in dropped}
    for name, module in modules.items():
        if name in dropped:
            continue
        if copies[name]["compile"]:
            module.prior.encoder._compiled_call_impl = None  # eager evaluation of the same weights
        epe[name] = _evaluate(module, loops[name], dm.val_dataloader(), val_limit)
    bs = int(cfg.data.batch_size)
    settings = {
        "stage": stage,
        "batch": bs,
        "image_size": int(cfg.data.image_size),
        "backbone": str(cfg.model.backbone),
        "training_steps": steps,
        "timed_steps": steps - warmup,
        "seed": int(cfg.seed),
        "val_batches": "all" if val_limit is None else val_limit,
        "default_precision": default,
        "rotation": rotation,
        "bf16_native": not emulated,
    }
    out = []
    for suffix, title, a, b, meaning in comparisons(default, rotation):
        fig_id = f"precision.{stage}.{suffix}"
        if a not in times or b not in times or not times[a] or not times[b]:
            out.append(skipped(ctx, fig_id, f"stage {stage}: {title}", compile_note or "not measured"))
            continue

        def side(name: str, suffix: str = suffix) -> dict[str, Any]:
            v = copies[name]
            label = (
                f"{v['precision']}, {'channels-last' if v['channels_last'] else 'NCHW'}"
                + (", compiled" if v["compile"] else "")
                + (", library weight gradient" if v["small_map_wgrad"] == 0 else "")
                + (f", rotation {v['rotation'] or rotation}" if suffix == "readout_rotation" else "")
            )
            return timed_side(label, times[name], "ms/step", epe_mm=epe[name])

        def epe_text(name: str) -> str:
            return "not measured" if epe[name] is None else f"{epe[name]:.2f} mm"

        notes = [
            f"validation EPE after {steps} steps: {epe_text(a)} ({a}) vs {epe_text(b)} ({b}); "
            f"the median step of {len(times[a])} (a) and {len(times[b])} (b) timed steps"
        ]
        if a in dropped or b in dropped:
            notes.append(
                f"bf16 is emulated on this CPU (no AMX or AVX-512 BF16): the bf16 copy was timed over its first "
                f"{EMULATED_STEPS} steps and not trained further, so it has no EPE"
            )
        out.append(
            figure(
                ctx,
                fig_id,
                f"stage {stage}: {title}",
                side(a),
                side(b),
                min(len(times[a]), len(times[b])),
                meaning,
                "lower",
                settings=settings,
                notes=notes,
                unit_id=f"precision.{stage}",
                warmup=warmup,
            )
        )
    return out


UNITS = [
    Unit(f"precision.{s}", lambda ctx, s=s: run_stage(ctx, s), f"stage {s}: bf16/fp32, channels-last, compile + EPE")
    for s in common.STAGES
]
