"""Reports: a stage's evaluation report, and ``python -m handpose.report`` — runs as tables.

- :func:`write_report`: ``results.json``, the PCK curves (CSV + PNG) and a best/worst/random picture grid, written by
  ``python -m handpose.evaluate test`` from the stage's multi-protocol results and its per-sample test predictions
  (already mapped to original-image pixels and the original camera frame).
- :func:`main`: ``python -m handpose.report RUNS_OR_SWEEP_DIRS... [--out DIR]`` reads training runs (a multirun folder
  expands to its jobs) and writes one table per paper table in the paper's layout, the fidelity table and its targets
  where synthetic runs of both label conventions are present, a sweep table (one row per job) and ``pck.png`` (the
  runs' PCK curves overlaid); see :mod:`handpose.tables`.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from handpose.metrics.protocols import PROTOCOLS

log = logging.getLogger(__name__)


def _cat(predictions: list[dict[str, Any]], key: str) -> Any:
    values = [p[key] for p in predictions]
    if isinstance(values[0], torch.Tensor):
        return torch.cat(values).numpy()
    return [v for chunk in values for v in chunk]


def write_report(
    out_dir: str | Path,
    results: dict[str, dict[str, Any]],
    predictions: list[dict[str, Any]],
    headline: str,
    info: dict[str, Any],
    grid_k: int = 4,
    logger: Any = None,
) -> dict[str, str]:
    """Write the report files into ``out_dir``; returns ``{what: path}``.

    ``results``: ``{protocol: {epe_mean, epe_median, auc, pck, thresholds, ...}}`` (lists/floats);
    ``predictions``: the stage's ``test_predictions``; ``info``: dataset, checkpoint, config (goes into the json).
    """
    from handpose.data.image_io import load_image
    from handpose.viz import evaluation_grid, plot_pck, write_pck_csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    payload = {"headline_protocol": headline, "headline": {k: results[headline][k] for k in ("epe_mean", "auc") if k in results[headline]},
               "protocols": results, **info}  # fmt: skip
    (out / "results.json").write_text(json.dumps(payload, indent=2, default=float))
    files["results"] = str(out / "results.json")

    # One PCK figure per unit (mm protocols together, px protocols together).
    for units in sorted({PROTOCOLS[p].units for p in results if p in PROTOCOLS}):
        names = [p for p in results if p in PROTOCOLS and PROTOCOLS[p].units == units]
        curves = {p: (results[p]["thresholds"], results[p]["pck"]) for p in names}
        png, csv = out / f"pck_{units}.png", out / f"pck_{units}.csv"
        plot_pck(curves, str(png), xlabel=f"error threshold ({units})", title=info.get("dataset"))
        grid = results[names[0]]["thresholds"]
        if all(results[p]["thresholds"] == grid for p in names):
            write_pck_csv(str(csv), grid, {p: results[p]["pck"] for p in names})
            files[f"pck_{units}_csv"] = str(csv)
        files[f"pck_{units}_png"] = str(png)

    if predictions:
        pred2d, gt2d, valid2d = _cat(predictions, "joints2d"), _cat(predictions, "gt2d"), _cat(predictions, "valid2d")
        pred3d, gt3d, valid3d = _cat(predictions, "joints3d"), _cat(predictions, "gt3d"), _cat(predictions, "valid3d")
        paths = _cat(predictions, "image_path")
        # Rank samples by their 3D error where they have 3D, else by their 2D error (original pixels).
        if valid3d.any(axis=1).all():
            err, valid = np.linalg.norm(pred3d - gt3d, axis=-1), valid3d
        else:
            err, valid = np.linalg.norm(pred2d - gt2d, axis=-1), valid2d
        per_sample = np.where(valid.any(1), (err * valid).sum(1) / np.maximum(valid.sum(1), 1), np.nan)
        order = np.argsort(np.nan_to_num(per_sample, nan=np.inf))
        chosen = sorted(set(order[:grid_k].tolist() + order[::-1][:grid_k].tolist() + list(range(min(len(paths), 64)))))
        images = [load_image(paths[i]) for i in chosen]
        picked = evaluation_grid(
            images, pred2d[chosen], gt2d[chosen], valid2d[chosen], pred3d[chosen], gt3d[chosen],
            per_sample[chosen], str(out / "samples.png"), k=grid_k,
        )  # fmt: skip
        files["samples_png"] = str(out / "samples.png")
        np.savez_compressed(out / "predictions.npz", joints2d=pred2d, joints3d=pred3d, gt2d=gt2d, gt3d=gt3d,
                            valid2d=valid2d, valid3d=valid3d, image_path=np.array(paths))  # fmt: skip
        files["predictions"] = str(out / "predictions.npz")
        log.info("grid rows best/worst/random: %s", {k: [chosen[i] for i in v] for k, v in picked.items()})

    if logger is not None and type(logger).__name__ == "WandbLogger":
        rows = [[p, results[p]["epe_mean"], results[p].get("epe_median"), results[p]["auc"]] for p in results]
        logger.log_table("eval/metrics", columns=["protocol", "epe_mean", "epe_median", "auc"], data=rows)
        logger.log_image("eval/pictures", images=[v for k, v in files.items() if k.endswith("png")])
    return files


def main(argv: list[str] | None = None) -> int:
    """``python -m handpose.report RUNS_OR_SWEEP_DIRS... [--out DIR]``: print and write the tables."""
    import argparse

    from handpose.tables import load_runs, write_all

    parser = argparse.ArgumentParser(
        prog="python -m handpose.report",
        description="Tabulate training runs: the paper's tables (rows from +experiment=tableN/<row>, mean ± std over "
        "seeds), the embedded benchmark's fidelity table and its targets (synthetic runs of both label conventions, "
        "paired by seed), a sweep table (one row per job: overrides, status, every stage's test EPE/AUC) and the runs' "
        "PCK curves, as Markdown, CSV and PNG.",
    )  # fmt: skip
    parser.add_argument("paths", nargs="+", help="run folders or multirun (sweep) folders; folders are searched for runs")
    parser.add_argument("--out", default=None, help="where the files go (default: <first path>/report)")
    args = parser.parse_args(argv)
    try:
        runs = load_runs(args.paths)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not runs:
        print(f"error: no runs (folders with summary.json) under {' '.join(args.paths)}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.paths[0]) / "report"
    written = write_all(runs, out)
    for table, _ in [*written["tables"], *written["fidelity"]]:
        print(table.markdown())
    sweep, _ = written["sweep"]
    print(sweep.markdown())
    print(f"written to {out}: " + ", ".join(sorted(p.name for p in out.iterdir())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
