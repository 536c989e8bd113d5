"""Dense-Â ``DeformationGCN`` vs the same network built from ``torch_geometric.nn.GCNConv``, on the CPU.

Both networks have the same layers and weights (copied from the dense one), so they compute the same function;
the outputs are checked to agree before anything is timed. The PyG network sees the batch as one disjoint graph
of B·21 nodes, the way PyG batches graphs.

    PYTHONPATH=src python benchmarks/bench_gcn.py --batch 64 --iters 30 --threads 2 --json bench_gcn.json

Reported: median milliseconds per batch for the forward pass (eval mode, no grad) and for a training step
(forward + backward + Adam step), the variants interleaved. The networks and the measurement live in the
benchmark package (``handpose.bench.pieces``); ``python -m handpose.bench --only pieces.gcn`` reports the same
ratios for the default model's feature width next to the other figures.
"""

from __future__ import annotations

import argparse
import json
import statistics

import torch

from handpose.bench.pieces import PygDeformationGCN, batched_edge_index, gcn_timings, have_pyg  # noqa: F401


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--iters", type=int, default=30, help="timed iterations per measurement (≥ 20)")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--feature-dim", type=int, default=2048, help="image feature width (ResNet-50: 2048)")
    parser.add_argument("--json", metavar="OUT", default=None, help="write the numbers to this JSON file")
    args = parser.parse_args()
    if args.iters < 20:
        parser.error(f"--iters must be ≥ 20 for a stable median, got {args.iters}")
    reason = have_pyg()
    if reason:
        parser.error(reason)
    torch.set_num_threads(args.threads)
    res = gcn_timings(args.batch, args.feature_dim, args.iters, args.warmup)
    print(f"output scale: max |delta| = {res['output_scale_mm']:.1f} mm")
    for name, diff in res["max_abs_diff_mm"].items():
        print(f"{name} vs dense: max |difference| = {diff:.2e} mm (float64)")
    t = res["times"]
    names = ("dense", "pyg", "pyg_cached")
    results = {
        n: {"fwd_ms": statistics.median(t[f"{n}:fwd"]), "train_ms": statistics.median(t[f"{n}:train"])} for n in names
    }
    base = results["dense"]
    print(f"\nDeformationGCN, batch {args.batch}, {args.threads} threads, median of {args.iters} (after {args.warmup})")
    print(f"{'variant':<12}{'fwd ms':>10}{'fwd+bwd+Adam ms':>18}{'train / dense':>16}")
    for name, r in results.items():
        print(f"{name:<12}{r['fwd_ms']:>10.2f}{r['train_ms']:>18.2f}{r['train_ms'] / base['train_ms']:>15.2f}×")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"config": vars(args), "torch": torch.__version__, "results": results}, fh, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
