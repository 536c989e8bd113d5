"""Hand-model layer vs smplx.MANO forward time on the same arrays (batch 64), measured side by side in one run.

    python benchmarks/bench_hand_model.py [--batch 64] [--iters 50] [--threads 2] [--json out.json]

The measurement lives in the benchmark package (``handpose.bench.pieces.hand_model_timings``; the two calls are
interleaved, medians after warm-up); ``python -m handpose.bench --only pieces.hand_model`` reports it next to the
other figures, with a second file of random MANO-layout arrays as well.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch

from handpose.bench.pieces import hand_model_timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    res = hand_model_timings(args.batch, args.iters, warmup=5, source="embedded")
    ours, ref = statistics.median(res["times"]["handpose"]), statistics.median(res["times"]["smplx"])
    results = {
        "handpose_fwd_ms": ours,
        "smplx_fwd_ms": ref,
        "ratio_handpose_over_smplx": ours / ref,
        "max_vertex_diff_mm": res["max_vertex_diff_mm"],
        "batch": args.batch,
        "threads": args.threads,
        "vertices": res["vertices"],
    }
    print(
        f"hand-model forward, batch {args.batch}, {res['vertices']} vertices, {args.threads} threads "
        f"(median of {args.iters})"
    )
    print(f"  handpose HandModel : {ours:.2f} ms")
    print(f"  smplx.MANO         : {ref:.2f} ms")
    print(f"  ratio handpose/smplx: {ours / ref:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
