"""Synthetic renderer throughput: complete samples (pose, background, raster, shading) and the rasteriser alone.

    python benchmarks/bench_render.py [--n 50] [--size 256] [--json out.json]

The measurement lives in the benchmark package (``handpose.bench.pieces.render_timings``: the two interleaved in
repeats); ``python -m handpose.bench --only pieces.render`` reports their ratio next to the other figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from handpose.bench.pieces import render_timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50, help="images per measurement (split into 5 interleaved repeats)")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    repeats = 5 if args.n >= 5 else 1
    res = render_timings(args.size, max(1, args.n // repeats), repeats, warmup=1)
    full = 1e3 / statistics.median(res["times"]["sample"])
    raster = 1e3 / statistics.median(res["times"]["raster"])
    out = {
        "samples_per_s": full,
        "render_mesh_per_s": raster,
        "size": args.size,
        "faces": res["faces"],
        "mean_mask_fraction": res["mean_mask_fraction"],
    }
    print(f"synthetic renderer at {args.size}x{args.size}, {res['faces']} faces (one process)")
    print(f"  complete samples : {full:.1f} images/s")
    print(f"  render_mesh only : {raster:.1f} images/s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
