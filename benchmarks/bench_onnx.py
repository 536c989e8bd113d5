"""Inference latency of the generator (stage II): PyTorch vs ONNX Runtime, on the CPU.

The stage (random weights, embedded hand model) is exported with :func:`handpose.export.export_onnx` (dynamic batch),
checked against PyTorch with :func:`handpose.export.check_onnx`, then both are timed on the same random crops, the
two backends interleaved iteration by iteration so machine load affects both alike.

    PYTHONPATH=src python benchmarks/bench_onnx.py --image-size 128 --batches 1 32 --threads 2 --json bench_onnx.json

PyTorch: fp32, ``eval()``, ``torch.no_grad()``, channels-last input (the stage's default encoder layout),
``torch.set_num_threads(threads)``. ONNX Runtime: CPU execution provider, ``intra_op_num_threads=threads``,
``inter_op_num_threads=1``, full graph optimisation. Reported: median ms per batch and per image; the ratio is
PyTorch time / ONNX Runtime time (> 1: ONNX Runtime is faster).

The session settings and the interleaved timing are the benchmark package's (``handpose.bench.inference``,
``handpose.bench.core``); ``python -m handpose.bench --only inference`` measures the default configuration's
generator (and ResNet-50 at 224 px) next to the other figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from handpose.bench.core import interleave_calls
from handpose.bench.inference import ort_session
from handpose.export import check_onnx, export_onnx, onnx_exporter_used
from handpose.stages import GeneratorStage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--backbone", default="resnet18")
    parser.add_argument("--threads", type=int, default=2, help="torch threads and ORT intra_op_num_threads")
    parser.add_argument("--iters", type=int, default=20, help="timed iterations per batch size and backend")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--exporter", default="auto", choices=["auto", "dynamo", "torchscript"])
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    size = args.image_size
    stage = GeneratorStage(image_size=size, backbone=args.backbone).eval()

    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "generator.onnx")
        t0 = time.perf_counter()
        export_onnx(stage, path, size, exporter=args.exporter)
        export_s = time.perf_counter() - t0
        exporter = onnx_exporter_used(path)
        max_diff = check_onnx(stage, path, size, batch_size=2)
        session = ort_session(path, args.threads)

        rows = []
        for batch in args.batches:
            image = torch.randn(batch, 3, size, size)
            image_cl = image.contiguous(memory_format=torch.channels_last)
            feed = {"image": image.numpy()}

            def run_torch() -> object:
                with torch.no_grad():
                    return stage(image_cl).joints3d

            def run_ort() -> object:
                return session.run(None, feed)

            times = interleave_calls({"torch": run_torch, "onnxruntime": run_ort}, args.iters, args.warmup)
            med = {k: statistics.median(v) for k, v in times.items()}
            rows.append(
                {
                    "batch": batch,
                    "torch_ms": med["torch"],
                    "onnxruntime_ms": med["onnxruntime"],
                    "torch_ms_per_image": med["torch"] / batch,
                    "onnxruntime_ms_per_image": med["onnxruntime"] / batch,
                    "ratio_torch_over_ort": med["torch"] / med["onnxruntime"],
                    "torch_iqr_ms": float(np.subtract(*np.percentile(times["torch"], [75, 25]))),
                    "onnxruntime_iqr_ms": float(np.subtract(*np.percentile(times["onnxruntime"], [75, 25]))),
                }
            )

    print(
        f"GeneratorStage({args.backbone}, {size}x{size}), {args.threads} threads, exporter {exporter} "
        f"(export {export_s:.1f} s), max |ort - torch| = {max_diff:.2g}; median of {args.iters} iterations"
    )
    print(
        f"{'batch':>5} | {'torch ms/batch':>14} | {'ort ms/batch':>12} | {'torch ms/img':>12} | "
        f"{'ort ms/img':>10} | {'torch/ort':>9}"
    )
    for r in rows:
        print(
            f"{r['batch']:>5} | {r['torch_ms']:>14.2f} | {r['onnxruntime_ms']:>12.2f} | "
            f"{r['torch_ms_per_image']:>12.2f} | {r['onnxruntime_ms_per_image']:>10.2f} | "
            f"{r['ratio_torch_over_ort']:>9.2f}"
        )
    if args.json is not None:
        result = {
            "model": f"GeneratorStage({args.backbone})",
            "image_size": size,
            "threads": args.threads,
            "iters": args.iters,
            "warmup": args.warmup,
            "exporter": exporter,
            "export_s": export_s,
            "max_abs_diff": max_diff,
            "torch": torch.__version__,
            "onnxruntime": ort.__version__,
            "rows": rows,
        }
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
