"""A stage's training step with the CPU paths it takes now vs the paths they replaced, side by side:
``python benchmarks/bench_step_paths.py``.

Three slow paths of PyTorch 2.14 on the CPU, found with ``torch.profiler`` on the default step, were removed on
2026-12-24: (1) under ``bf16-mixed`` the stages used Adam's multi-tensor update (Lightning's ``bf16-mixed`` plugin
refuses to clip a fused optimiser's gradients), which on the CPU is a loop of per-tensor kernels; (2) torch's fused
CPU kernel copies every channels-last gradient into contiguous order before its update (the stages now hand it
memory-order views, :func:`handpose.stages.base.adam`); (3) under bf16 autocast the encoder's convolutions on 2 × 2
maps took oneDNN's bf16 weight gradient, several times slower there than one bf16 matrix product
(:mod:`handpose.models.conv`, now also under bf16 autocast). For each stage (``--stages``) the script builds the
default configuration's module four times from the same seed — bf16 and fp32, each with the paths of now and of
before — and times their plain training steps (``handpose.bench.common.PlainLoop``: the stage's own forward, losses,
backward and Adam, no Trainer) on the same real training batches, in interleaved blocks after one warm-up block
each. "Before" is rebuilt in the same process: in bf16, the multi-tensor Adam and ``model.small_map_wgrad=0``
(under bf16 autocast the product path was not taken before, so the library's weight gradient everywhere is exactly
the old path); in fp32, torch's own fused Adam with the same layout guard. It prints the median step per side and
the ratios; no EPE (the values are those of the same arithmetic in another order: tests compare them).

    python benchmarks/bench_step_paths.py                              # all three stages, 5 blocks of 10 steps
    python benchmarks/bench_step_paths.py --stages prior --blocks 3 --steps 6 --json out.json

On a CPU without native bf16 the bf16 sides are emulated and ten times slower; ``--precisions 32-true`` skips them.
``HANDPOSE_CACHE`` moves the render cache.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from functools import partial
from pathlib import Path
from typing import Any

STAGES = ("prior", "generator", "adversarial")
PRECISIONS = ("bf16-mixed", "32-true")


def _before(loop: Any, precision: str) -> None:
    """Give ``loop`` the optimisers the stages built before: multi-tensor under bf16, torch's fused Adam in fp32
    (with the layout guard), on the same parameters (:func:`handpose.bench.pieces.with_update`)."""
    from handpose.bench.pieces import with_update

    update = "fused" if precision == "32-true" else "foreach"
    loop.optimizers = tuple(with_update(opt, update) for opt in loop.optimizers)


def measure(args: argparse.Namespace, overrides: list[str], cache_dir: str | None) -> dict[str, Any]:
    import itertools

    from handpose.bench.common import PlainLoop, build_stage, compose, cycle, datamodule, pass_ms
    from handpose.bench.core import interleave

    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose(overrides, output_dir=str(Path(tmp) / "cfg"), cache_dir=cache_dir)
        batches = list(itertools.islice(cycle(datamodule(cfg).train_dataloader()), args.steps))
        for stage in args.stages:
            loops = {}
            for precision in args.precisions:
                for paths in ("now", "before"):
                    extra = {"small_map_wgrad": 0} if (paths == "before" and precision != "32-true") else {}
                    loop = PlainLoop(build_stage(cfg, stage, **extra), precision)
                    if paths == "before":
                        _before(loop, precision)
                    loops[f"{precision}/{paths}"] = loop
            # block 0 a warm-up; the order rotates every block
            times = interleave({k: partial(pass_ms, loop, batches) for k, loop in loops.items()}, args.blocks, warmup=1)
            entry: dict[str, Any] = {"blocks_ms": times, "ms_per_step": {k: statistics.median(v) for k, v in times.items()}}
            ratios = {}
            for precision in args.precisions:
                now, before = times[f"{precision}/now"], times[f"{precision}/before"]
                ratios[f"{precision} now/before"] = statistics.median([a / b for a, b in zip(now, before)])
            if len(args.precisions) == 2:
                fp32, bf16 = times["32-true/now"], times["bf16-mixed/now"]
                fp32_old, bf16_old = times["32-true/before"], times["bf16-mixed/before"]
                ratios["bf16 speed-up over fp32, now"] = statistics.median([a / b for a, b in zip(fp32, bf16)])
                ratios["bf16 speed-up over fp32, before"] = statistics.median([a / b for a, b in zip(fp32_old, bf16_old)])
            entry["ratios"] = ratios  # each the median of the per-block ratios (a block's sides ran next to each other)
            results[stage] = entry
            print(f"{stage}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in entry["ms_per_step"].items()), flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("overrides", nargs="*", help="Hydra overrides of conf/train.yaml (KEY=VALUE)")
    p.add_argument("--stages", default=",".join(STAGES), help="comma-separated stages (default: all three)")
    p.add_argument("--precisions", default=",".join(PRECISIONS), help="bf16-mixed, 32-true or both (default)")
    p.add_argument("--blocks", type=int, default=5, help="timed blocks per side (default 5)")
    p.add_argument("--steps", type=int, default=10, help="training steps per block (default 10)")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = p.parse_args(argv)
    args.stages = [s for s in args.stages.split(",") if s]
    args.precisions = [s for s in args.precisions.split(",") if s]
    if not args.stages or any(s not in STAGES for s in args.stages):
        p.error(f"--stages must name some of {', '.join(STAGES)}, got {','.join(args.stages)!r}")
    if not args.precisions or any(s not in PRECISIONS for s in args.precisions):
        p.error(f"--precisions must name some of {', '.join(PRECISIONS)}, got {','.join(args.precisions)!r}")
    if args.blocks < 1 or args.steps < 1:
        p.error("--blocks and --steps must be positive")

    from handpose.utils.hardware import cpu_has_native_bf16

    native = cpu_has_native_bf16()
    if not native and "bf16-mixed" in args.precisions:
        print("note: this CPU has no native bf16 (AMX or AVX-512 BF16): the bf16 sides are emulated", file=sys.stderr)
    results = measure(args, args.overrides, os.environ.get("HANDPOSE_CACHE"))
    print()
    print("| stage | " + " | ".join(f"{k}, ms a step" for k in results[args.stages[0]]["ms_per_step"]) + " | "
          + " | ".join(results[args.stages[0]]["ratios"]) + " |")  # fmt: skip
    print("|---" * (1 + len(results[args.stages[0]]["ms_per_step"]) + len(results[args.stages[0]]["ratios"])) + "|")
    for stage, r in results.items():
        cells = [f"{v:.1f}" for v in r["ms_per_step"].values()] + [f"{v:.3f}" for v in r["ratios"].values()]
        print(f"| {stage} | " + " | ".join(cells) + " |")
    if args.json:
        from handpose.bench.common import write_script_json

        write_script_json(args.json, args.overrides, results, blocks=args.blocks, steps=args.steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
