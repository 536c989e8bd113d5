"""The paper's comparisons as differences paired by seed, from runs of the table experiments.

Rows that share their earlier stages (reuse_stages) differ only in what the row changes, so the per-seed difference
removes the stage-I variation that dominates the unpaired spread. Prints, per comparison, the differences per seed,
their mean ± std and n (negative = the first named is better, mm):

    python benchmarks/paired_differences.py outputs/multiruns/<time> [outputs/multiruns/<time> ...]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from handpose.tables import load_runs


def _epe(runs, row: tuple[int, str] | None, stage: str, variant: str | None = None) -> dict[int, float]:
    """``{seed: test EPE of stage}`` for the runs of a table row (or the variant runs with that override)."""
    out = {}
    for run in runs:
        if run.status != "completed":
            continue
        if variant is None and row not in run.table_rows():
            continue
        if variant is not None and variant not in run.variant_overrides:
            continue
        r = run.rows.get(stage)
        if r and r.get("test_epe") is not None:
            out[int(run.seed)] = float(r["test_epe"])
    return out


def _prior_of(runs, row: tuple[int, str], stage: str) -> dict[int, float]:
    """``{seed: test EPE of the stage's own prior}`` (the hand-model output before the deformation)."""
    out = {}
    for run in runs:
        r = run.rows.get(stage)
        if run.status == "completed" and row in run.table_rows() and r and r.get("test_epe_prior") is not None:
            out[int(run.seed)] = float(r["test_epe_prior"])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+")
    args = parser.parse_args(argv)
    runs = load_runs(args.paths)
    t2, stages = (2, "stages"), ("prior", "generator", "adversarial")
    comparisons = [
        ("II − I (Table 2)", _epe(runs, t2, "generator"), _epe(runs, t2, "prior")),
        ("III − II (Table 2)", _epe(runs, t2, "adversarial"), _epe(runs, t2, "generator")),
        ("II − its own prior (the GCN deformation's share)", _epe(runs, t2, "generator"), _prior_of(runs, t2, "generator")),
        ("III − its own prior", _epe(runs, t2, "adversarial"), _prior_of(runs, t2, "adversarial")),
        ("GCN − FC, no critic (Table 3 rows 3 − 1)", _epe(runs, (3, "gcn"), "generator"), _epe(runs, (3, "fc"), "generator")),
        ("GCN − FC, with critic (rows 4 − 2)", _epe(runs, (3, "gcn_critic"), "adversarial"), _epe(runs, (3, "fc_critic"), "adversarial")),
        ("critic − none, GCN (rows 4 − 3)", _epe(runs, (3, "gcn_critic"), "adversarial"), _epe(runs, (3, "gcn"), "generator")),
        ("critic − none, FC (rows 2 − 1)", _epe(runs, (3, "fc_critic"), "adversarial"), _epe(runs, (3, "fc"), "generator")),
        ("stage III with critic − stage III with λ_wass = 0 (same epochs)", _epe(runs, t2, "adversarial"),
         _epe(runs, None, "adversarial", variant="loss.lambda_wass=0.0")),
        ("multi − single critic (Table 4)", _epe(runs, (4, "multi"), "adversarial"), _epe(runs, (4, "single"), "adversarial")),
    ]  # fmt: skip
    for name in ("pose_proj", "pose_proj_len", "pose_proj_dir"):
        for stage in stages:
            comparisons.append((f"all − {name}, stage {stage} (Table 5)", _epe(runs, (5, "all"), stage), _epe(runs, (5, name), stage)))
    print("| comparison | per seed (mm) | mean ± std (n) |\n|---|---|---|")
    for name, a, b in comparisons:
        seeds = sorted(set(a) & set(b))
        if not seeds:
            continue
        d = np.array([a[s] - b[s] for s in seeds])
        spread = f" ± {d.std(ddof=1):.2f}" if len(d) > 1 else ""
        per_seed = ", ".join(f"{s}: {v:+.2f}" for s, v in zip(seeds, d))
        print(f"| {name} | {per_seed} | {d.mean():+.2f}{spread} ({len(d)}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
