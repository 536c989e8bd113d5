"""Training throughput of stage I by batch size and precision, side by side: ``python benchmarks/bench_batch_precision.py``.

Does a larger batch let bf16 autocast pay off where a batch of 32 64-px crops is too small to? For each batch size
(``--batches``, default 32, 64, 128) the script builds the default configuration's stage-I module twice from the same
seed — one trained in fp32, one under bf16 autocast (``handpose.bench.common.PlainLoop``: the stage's own forward,
losses and Adam, no Trainer) — takes real training batches of that size from the run's data module (rendered into the
cache on first use), and times the two in interleaved blocks whose order alternates (fp32 bf16, bf16 fp32, ...),
after one warm-up block each. It prints, per batch size and precision, the median step time over the blocks and the
images a second, and the ratio of each to fp32 at batch 32 (the default until 2026-12-24; 64 since) and to fp32 at
the same batch size. No EPE: a larger batch takes fewer, larger steps per epoch, so what it does to the error needs
training runs (``python -m handpose.train data.batch_size=B``), not this script.

    python benchmarks/bench_batch_precision.py                       # batches 32, 64, 128; 6 blocks of 6 steps
    python benchmarks/bench_batch_precision.py --batches 32,64 --blocks 4 --steps 4
    python benchmarks/bench_batch_precision.py --json out.json data.image_size=96   # trailing Hydra overrides

On a CPU without native bf16 (AVX2 only) the bf16 side is emulated and some ten times slower; the script says so
and runs anyway. ``HANDPOSE_CACHE`` moves the render cache.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from functools import partial
from pathlib import Path


def _blocks(args: argparse.Namespace, overrides: list[str], cache_dir: str | None) -> dict[str, dict[str, float]]:
    import itertools

    from handpose.bench.common import PlainLoop, build_stage, compose, cycle, datamodule, pass_ms
    from handpose.bench.core import interleave

    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for bs in args.batches:
            cfg = compose([*overrides, f"data.batch_size={bs}"], output_dir=str(Path(tmp) / f"b{bs}"), cache_dir=cache_dir)
            batches = list(itertools.islice(cycle(datamodule(cfg).train_dataloader()), args.steps))
            loops = {p: PlainLoop(build_stage(cfg, "prior"), p) for p in ("32-true", "bf16-mixed")}
            # block 0 a warm-up; the order alternates (fp32 bf16, bf16 fp32, ...)
            times = interleave({k: partial(pass_ms, loop, batches) for k, loop in loops.items()}, args.blocks, warmup=1)
            for p, ts in times.items():
                ms = statistics.median(ts)
                results[f"{p}@{bs}"] = {"batch": bs, "precision": p, "ms_per_step": ms, "img_per_s": bs * 1e3 / ms,
                                        "blocks_ms": ts}  # fmt: skip
            print(f"batch {bs}: " + ", ".join(f"{p} {results[f'{p}@{bs}']['ms_per_step']:.1f} ms" for p in times), flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("overrides", nargs="*", help="Hydra overrides of conf/train.yaml (KEY=VALUE)")
    p.add_argument("--batches", default="32,64,128", help="comma-separated batch sizes (default 32,64,128)")
    p.add_argument("--blocks", type=int, default=6, help="timed blocks per side and batch size (default 6)")
    p.add_argument("--steps", type=int, default=6, help="training steps per block (default 6)")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = p.parse_args(argv)
    try:
        args.batches = [int(b) for b in args.batches.split(",")]
    except ValueError:
        p.error(f"--batches must be comma-separated integers, got {args.batches!r}")
    if any(b < 1 for b in args.batches) or args.blocks < 1 or args.steps < 1:
        p.error("--batches, --blocks and --steps must be positive")

    from handpose.utils.hardware import cpu_has_native_bf16

    native = cpu_has_native_bf16()
    if not native:
        print("note: this CPU has no native bf16 (AMX or AVX-512 BF16): the bf16 side is emulated", file=sys.stderr)
    results = _blocks(args, args.overrides, os.environ.get("HANDPOSE_CACHE"))
    base = results.get("32-true@32")
    print()
    print("| batch | precision | ms a step | img/s | vs fp32, same batch | vs fp32, batch 32 |")
    print("|---|---|---|---|---|---|")
    for r in results.values():
        same = results[f"32-true@{r['batch']}"]["img_per_s"]
        vs32 = f"{r['img_per_s'] / base['img_per_s']:.2f} ×" if base else "–"
        print(f"| {r['batch']} | {r['precision']} | {r['ms_per_step']:.1f} | {r['img_per_s']:.0f} | "
              f"{r['img_per_s'] / same:.2f} × | {vs32} |")  # fmt: skip
    if args.json:
        from handpose.bench.common import write_script_json

        write_script_json(args.json, args.overrides, results, blocks=args.blocks, steps=args.steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
