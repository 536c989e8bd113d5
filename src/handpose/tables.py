"""Runs → tables: the paper's tables in its layout, the embedded benchmark's fidelity table (both label conventions
side by side, and its targets), a sweep table, and the runs' PCK curves overlaid.

A run is a folder written by ``python -m handpose.train`` (its ``summary.json`` records the command-line overrides,
the status, the seed and one row per stage; each stage folder has ``test_results.json``). The experiment files under
``conf/experiment/table<N>/<row>.yaml`` name the paper's rows, so a run's ``+experiment=table3/fc`` says where it
goes. Runs of the same row, dataset and budget are aggregated over seeds: mean ± standard deviation (n − 1) and n.
Used by ``python -m handpose.report`` (:func:`handpose.report.main`).
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handpose.runs import find_runs, read_summary
from handpose.utils.config import experiments_from_overrides

log = logging.getLogger(__name__)

#: Experiments that set a budget rather than a table row.
BUDGET_EXPERIMENTS = {"smoke": "smoke", "paper_resnet50": "paper"}
#: Override prefixes that leave a run in its table row (where and how big it runs, not what it does).
NOT_A_VARIANT = ("experiment=", "seed=", "budget=", "paths.", "hydra.", "data.root=", "data.mix=", "data.num_workers=",
                 "test_data.", "hand_model.path=", "trainer.devices=", "trainer.accelerator=", "trainer.num_nodes=",
                 "trainer.profiler=", "logger", "callbacks")  # fmt: skip
#: Stage names in the paper's order and how the tables print them.
STAGE_LABELS = {"direct": "direct regression (control)", "prior": "I (prior)", "generator": "II (generator)",
                "adversarial": "III (critic)"}  # fmt: skip
DATASET_LABELS = {"synthetic": "embedded synthetic", "stb": "STB", "rhd": "RHD", "mpii_nzsl": "MPII+NZSL",
                  "dexter_object": "Dexter+Object", "egodexter": "EgoDexter"}  # fmt: skip


@dataclass(frozen=True)
class TableSpec:
    """One of He & Hu's tables: its rows (experiment row name → label) and which stages its cells show."""

    number: int
    title: str
    rows: dict[str, str]
    stages: str  # "last": the row's last stage; "each": one column per stage


PAPER_TABLES = {
    1: TableSpec(1, "Comparison on the benchmarks (the full pipeline, stage III)",
                 {"stb": "STB", "rhd": "RHD", "mpii_nzsl": "MPII+NZSL", "dexter_object": "Dexter+Object",
                  "egodexter": "EgoDexter"}, "last"),
    2: TableSpec(2, "The three stages, each tested", {"stages": "stages"}, "each"),
    3: TableSpec(3, "Deformation network: FC vs GCN, without and with the critic",
                 {"fc": "1: FC", "fc_critic": "2: FC + critic", "gcn": "3: GCN", "gcn_critic": "4: GCN + critic"},
                 "last"),
    4: TableSpec(4, "Critic: multi-source vs single-source (stage III)",
                 {"multi": "multi-source (image + pose + KCS)", "single": "single-source (pose)"}, "last"),
    5: TableSpec(5, "Losses at each stage",
                 {"pose_proj": "L_pose + L_proj", "pose_proj_len": "+ L_len", "pose_proj_dir": "+ L_dir",
                  "all": "all (+ L_len + L_dir)"}, "each"),
}  # fmt: skip
#: He & Hu's reported Table 1 (mean 3D EPE in mm; MPII+NZSL 2D error in px).
PAPER_TABLE1 = {"stb": 3.97, "rhd": 12.40, "mpii_nzsl": 9.87, "dexter_object": 16.12, "egodexter": 34.98}


@dataclass
class Run:
    """One run folder, as the report sees it."""

    path: Path
    summary: dict[str, Any]
    experiments: list[str] = field(default_factory=list)
    budget: str = "cpu"

    @property
    def status(self) -> str:
        return str(self.summary.get("status", "unknown"))

    @property
    def seed(self) -> int | None:
        return self.summary.get("seed")

    @property
    def dataset(self) -> str:
        return str(self.summary.get("data") or "?")

    @property
    def rows(self) -> dict[str, dict[str, Any]]:
        return {r["stage"]: r for r in self.summary.get("stages", [])}

    @property
    def variant_overrides(self) -> list[str]:
        """Overrides that change the method (anything but seed, budget, paths, devices, logging, data locations)."""
        return [o for o in map(str, self.summary.get("overrides", [])) if not o.lstrip("+~").startswith(NOT_A_VARIANT)]

    def table_rows(self) -> list[tuple[int, str]]:
        """The paper-table rows this run is: ``[(table number, row name)]`` from its ``tableN/row`` experiments.

        A run with overrides that change the method (e.g. ``loss.lambda_wass=0``) is a variant of its row, not the
        row: it is in no paper table (the sweep table lists it).
        """
        if self.variant_overrides:
            return []
        out = []
        for e in self.experiments:
            head, _, row = e.partition("/")
            if head.startswith("table") and head[5:].isdigit() and row:
                out.append((int(head[5:]), row))
        return out

    def test_results(self, stage: str, data: str | None = None) -> dict[str, Any] | None:
        import json

        name = "test_results.json" if data is None else f"test_results_{data}.json"
        path = self.path / stage / name
        return json.loads(path.read_text()) if path.is_file() else None


def load_runs(paths: list[str | Path]) -> list[Run]:
    """Every run below ``paths`` (multirun folders expand to their jobs), with its experiments and budget parsed."""
    runs = []
    for path in find_runs(paths):
        summary = read_summary(path)
        overrides = [str(o) for o in summary.get("overrides", [])]
        experiments = experiments_from_overrides(overrides)
        budget = "cpu"
        for e in experiments:
            budget = BUDGET_EXPERIMENTS.get(e, budget)
        for o in overrides:
            if o.lstrip("+~").startswith("budget="):
                budget = o.split("=", 1)[1]
        runs.append(Run(path, summary, experiments, budget))
    return runs


# -- cells ---------------------------------------------------------------------------------------------------------
@dataclass
class Cell:
    values: list[float]
    protocol: str | None = None

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if self.values else math.nan

    @property
    def std(self) -> float:
        return float(np.std(self.values, ddof=1)) if len(self.values) > 1 else math.nan

    def text(self, digits: int = 2, with_n: bool = True) -> str:
        if not self.values:
            return "–"
        if self.n == 1:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}" + (f" (n={self.n})" if with_n else "")


def _stage_value(run: Run, stage: str, data: str | None) -> tuple[float, str] | None:
    """``(test EPE, protocol)`` of ``stage`` on the run's own test set, or on extra test set ``data``."""
    if data is None:
        row = run.rows.get(stage)
        if row is None or row.get("test_epe") is None:
            return None
        return float(row["test_epe"]), str(row.get("protocol") or "?")
    extra = (run.summary.get("extra_tests") or {}).get(data)
    if not extra or stage not in extra.get("stages", {}):
        return None
    return float(extra["stages"][stage]["test_epe"]), str(extra.get("protocol") or "?")


def _last_stage(run: Run) -> str | None:
    stages = [r["stage"] for r in run.summary.get("stages", [])]
    return stages[-1] if stages else None


@dataclass
class Table:
    """A rendered table: a caption, a header and rows of cells (and their raw numbers for the CSV)."""

    name: str
    caption: str
    header: list[str]
    rows: list[list[str]]
    records: list[dict[str, Any]]

    def markdown(self) -> str:
        lines = [f"**{self.name}.** {self.caption}", "", "| " + " | ".join(self.header) + " |",
                 "|" + "|".join("---" for _ in self.header) + "|"]  # fmt: skip
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join(lines) + "\n"

    def write(self, out_dir: Path, stem: str) -> list[Path]:
        out_dir.mkdir(parents=True, exist_ok=True)
        md, csv_path = out_dir / f"{stem}.md", out_dir / f"{stem}.csv"
        md.write_text(self.markdown())
        keys = sorted({k for r in self.records for k in r}, key=lambda k: (k not in _CSV_ORDER, _CSV_ORDER.index(k) if k in _CSV_ORDER else 0, k))
        with open(csv_path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            writer.writerows(self.records)
        return [md, csv_path]


_CSV_ORDER = ["table", "row", "dataset", "stage", "protocol", "mean", "std", "n", "values", "budget"]


def _unit(protocol: str | None) -> str:
    return "px" if protocol == "pixel2d" else "mm"


def _caption_protocols(cells: list[Cell]) -> str:
    protocols = sorted({c.protocol for c in cells if c.protocol})
    return ", ".join(f"{p} ({_unit(p)})" for p in protocols) or "—"


def paper_tables(runs: list[Run]) -> list[Table]:
    """One table per paper table (and budget) present among ``runs``, in the paper's layout."""
    done = [r for r in runs if r.status == "completed"]
    failed = [r for r in runs if r.status == "failed"]
    tables = []
    for number, spec in PAPER_TABLES.items():
        members = [(r, row) for r in done for t, row in r.table_rows() if t == number and row in spec.rows]
        for budget in sorted({r.budget for r, _ in members}):
            group = [(r, row) for r, row in members if r.budget == budget]
            n_failed = sum(1 for r in failed if r.budget == budget and any(t == number for t, _ in r.table_rows()))
            tables.append(_paper_table(spec, group, budget, n_failed))
    return tables


def _paper_table(spec: TableSpec, group: list[tuple[Run, str]], budget: str, n_failed: int) -> Table:
    records: list[dict[str, Any]] = []
    all_cells: list[Cell] = []

    def record(row: str, dataset: str, stage: str, cell: Cell) -> None:
        all_cells.append(cell)
        records.append({"table": spec.number, "row": row, "dataset": dataset, "stage": stage, "protocol": cell.protocol,
                        "mean": cell.mean, "std": cell.std, "n": cell.n,
                        "values": " ".join(f"{v:.4f}" for v in cell.values), "budget": budget})  # fmt: skip

    if spec.number == 1:  # one row, datasets as columns (the test-only sets through the run's extra tests)
        header, cells = ["", *[spec.rows[k] for k in spec.rows]], []
        for key in spec.rows:
            values, protocol = [], None
            for run, row in group:
                if row != key or (stage := _last_stage(run)) is None:
                    continue
                got = _stage_value(run, stage, key if key in ("dexter_object", "egodexter") else None)
                if got:
                    values.append(got[0])
                    protocol = got[1]
            cell = Cell(values, protocol)
            record(key, key, "last", cell)
            cells.append(cell.text())
        rows = [["ours", *cells], ["He & Hu (reported)", *[f"{PAPER_TABLE1[k]:.2f}" for k in spec.rows]]]
    elif spec.number == 2:  # one row per stage, datasets as columns
        datasets = sorted({r.dataset for r, _ in group})
        header = ["stage", *[DATASET_LABELS.get(d, d) for d in datasets]]
        rows = []
        for stage in [s for s in STAGE_LABELS if any(s in r.rows for r, _ in group)]:
            line = [STAGE_LABELS[stage]]
            for d in datasets:
                got = [_stage_value(r, stage, None) for r, _ in group if r.dataset == d]
                cell = Cell([g[0] for g in got if g], next((g[1] for g in got if g), None))
                record("stages", d, stage, cell)
                line.append(cell.text())
            rows.append(line)
        line = ["mean-pose baseline"]  # the error of a model that learns nothing, for scale
        for d in datasets:
            values = sorted({float(r.summary["mean_pose_baseline_test_epe"]) for r, _ in group
                             if r.dataset == d and r.summary.get("mean_pose_baseline_test_epe") is not None})  # fmt: skip
            line.append(Cell(values[:1]).text())  # the same test set for every seed
        rows.append(line)
    else:
        datasets = sorted({r.dataset for r, _ in group})
        if spec.stages == "each":
            stages = [s for s in STAGE_LABELS if any(s in r.rows for r, _ in group)]
            columns = [(d, s) for d in datasets for s in stages]
            header = ["", *[f"{DATASET_LABELS.get(d, d)}, {STAGE_LABELS[s]}" if len(datasets) > 1 else STAGE_LABELS[s]
                            for d, s in columns]]  # fmt: skip
            if len(datasets) == 1:
                header[0] = DATASET_LABELS.get(datasets[0], datasets[0])
        else:
            columns = [(d, "last") for d in datasets]
            header = ["", *[DATASET_LABELS.get(d, d) for d in datasets]]
        rows = []
        for key, label in spec.rows.items():
            line = [label]
            present = False
            for d, s in columns:
                values, protocol = [], None
                for run, row in group:
                    if row != key or run.dataset != d:
                        continue
                    stage = _last_stage(run) if s == "last" else s
                    got = _stage_value(run, stage, None) if stage else None
                    if got:
                        values.append(got[0])
                        protocol = got[1]
                cell = Cell(values, protocol)
                present |= bool(values)
                record(key, d, s, cell)
                line.append(cell.text())
            if present:
                rows.append(line)
    seeds = sorted({r.seed for r, _ in group if r.seed is not None})
    caption = (f"{spec.title} (He & Hu, Table {spec.number}). Test error under {_caption_protocols(all_cells)}, "
               f"budget={budget}; mean ± std over seeds {seeds} (n runs per cell)"
               + (f"; {n_failed} failed run(s) left out" if n_failed else "") + ".")  # fmt: skip
    return Table(f"Table {spec.number}", caption, header, rows, records)


# -- sweeps and curves ---------------------------------------------------------------------------------------------
def sweep_table(runs: list[Run]) -> Table:
    """One row per run: its overrides (those that differ between the runs), status, every stage's test EPE/AUC."""
    if not runs:
        raise ValueError("no runs to tabulate")
    common = set.intersection(*(set(map(str, r.summary.get("overrides", []))) for r in runs))
    stages = [s for s in [*STAGE_LABELS, *sorted({s for r in runs for s in r.rows})] if any(s in r.rows for r in runs)]
    stages = list(dict.fromkeys(stages))
    header = ["job", "overrides", "status", *[f"{s} EPE / AUC" for s in stages], "error"]
    rows, records = [], []
    several = len({r.path.parent for r in runs}) > 1  # jobs of several sweeps: name them by sweep and number
    for run in runs:
        job = f"{run.path.parent.name}/{run.path.name}" if several else run.path.name
        overrides = [o for o in map(str, run.summary.get("overrides", [])) if o not in common]
        cells = []
        rec: dict[str, Any] = {"job": job, "overrides": " ".join(overrides),
                               "status": run.status}  # fmt: skip
        for s in stages:
            row = run.rows.get(s)
            if row and row.get("test_epe") is not None:
                cells.append(f"{row['test_epe']:.2f} / {row['test_auc']:.3f}")
                rec[f"{s}_test_epe"], rec[f"{s}_test_auc"] = row["test_epe"], row["test_auc"]
                rec[f"{s}_best_val_epe"] = row.get("best_val_epe")
            else:
                cells.append("–")
        error = str(run.summary.get("error") or "")
        rec["error"] = error
        rows.append([job, " ".join(overrides) or "(none)", run.status, *cells, error[:80].replace("|", "/")])
        records.append(rec)
    caption = f"{len(runs)} runs" + (f"; common overrides: {' '.join(sorted(common))}" if common else "") + "."
    return Table("Sweep", caption, header, rows, records)


def pck_curves(runs: list[Run]) -> dict[str, tuple[list[float], list[float]]]:
    """The last stage's headline PCK curve per run group (table row or run name, dataset), averaged over seeds."""
    groups: dict[str, list[tuple[list[float], list[float]]]] = {}
    for run in runs:
        stage = _last_stage(run)
        results = run.test_results(stage) if stage and run.status == "completed" else None
        if not results:
            continue
        protocol = run.rows[stage].get("protocol") or next(iter(results))
        if protocol not in results:
            continue
        rows = run.table_rows()
        name = (f"table{rows[0][0]}/{rows[0][1]}" if rows
                else " ".join(["+".join(run.experiments), *run.variant_overrides]).strip() or run.path.name)  # fmt: skip
        label = f"{name} [{run.dataset}, {protocol}]"
        groups.setdefault(label, []).append((results[protocol]["thresholds"], results[protocol]["pck"]))
    curves = {}
    for label, items in groups.items():
        grid = items[0][0]
        same = [p for t, p in items if t == grid]
        curves[f"{label} n={len(same)}"] = (grid, list(np.mean(np.asarray(same, dtype=float), axis=0)))
    return curves


# -- the fidelity table: the embedded benchmark's two label conventions side by side --------------------------------
#: Label conventions of the synthetic data (``data.reader_options.labels``): the treatment and its control.
ANNOTATED, CONTROL = "annotated", "model"
#: Experiments that leave a run in its fidelity setting (the direct-regression control belongs beside the pipeline).
_SAME_SETTING = {"direct_regression", *BUDGET_EXPERIMENTS}
#: Overrides that leave a run in its fidelity setting: the convention itself and which stages run.
_SETTING_FREE = ("data.reader_options.labels=", "stages=")
#: The targets the embedded benchmark is held to (see docs/benchmark.md).
FIDELITY_TARGETS = {"prior_of_mean_pose": 0.40, "gap_removed": 0.50, "spread_factor": 3.0, "final_of_mean_pose": 0.35,
                    "final_of_direct": 0.75}  # fmt: skip


def run_labels(run: Run) -> str | None:
    """A synthetic run's label convention: ``summary.json``'s ``labels``, else the run's composed config
    (``.hydra/config.yaml``, for runs written before the summary recorded it); None for other datasets."""
    if run.dataset != "synthetic":
        return None
    labels = run.summary.get("labels")
    config = run.path / ".hydra" / "config.yaml"
    if labels is None and config.is_file():
        import yaml

        data = (yaml.safe_load(config.read_text()) or {}).get("data") or {}
        labels = (data.get("reader_options") or {}).get("labels")
    return None if labels is None else str(labels)


def _setting(run: Run) -> tuple[str, tuple[str, ...], tuple[str, ...]]:
    """What a run is apart from its seed, label convention and stages: budget, experiments, method overrides."""
    experiments = tuple(sorted(e for e in run.experiments if e not in _SAME_SETTING))
    variants = tuple(sorted(o for o in run.variant_overrides if not o.lstrip("+~").startswith(_SETTING_FREE)))
    return run.budget, experiments, variants


def _per_seed(runs: list[Run], stage: str, key: str) -> dict[int, float]:
    """``{seed: value}`` of one stage row's ``key`` (``gain``: its prior's test EPE minus its own) over ``runs``;
    a seed met twice keeps its first run (and says so)."""
    out: dict[int, float] = {}
    for run in runs:
        row = run.rows.get(stage)
        if row is None or run.seed is None:
            continue
        if key == "gain":
            prior, own = row.get("test_epe_prior"), row.get("test_epe")
            value = None if prior is None or own is None else prior - own
        elif key == "procrustes":
            value = (row.get("protocols") or {}).get("procrustes")
        elif key == "of_mean_pose":
            base = run.summary.get("mean_pose_baseline_test_epe")
            value = row["test_epe"] / base if row.get("test_epe") is not None and base else None
        else:
            value = row.get(key)
        if value is None:
            continue
        if run.seed in out:
            log.warning("fidelity table: seed %s of stage %s appears twice; keeping the first run, not %s", run.seed, stage, run.path)
            continue
        out[run.seed] = float(value)
    return out


def _paired(a: dict[int, float], b: dict[int, float]) -> list[float]:
    """``a[s] - b[s]`` over the seeds both have."""
    return [a[s] - b[s] for s in sorted(set(a) & set(b))]


def _met(ok: bool | None) -> str:
    return "–" if ok is None else ("yes" if ok else "**no**")


def fidelity_tables(runs: list[Run]) -> list[tuple[str, Table, Table]]:
    """The embedded benchmark's stage table with both label conventions, and its targets, per setting.

    Completed synthetic runs are grouped by setting (budget, experiments and method overrides, not the seed, the
    label convention or which stages ran: a ``+experiment=direct_regression`` run sits beside the pipeline's runs);
    a setting with runs of both conventions gives ``(stem, stages, targets)``. The stage table has, per convention
    and stage, mean ± std over seeds of the test EPE, its prior's test EPE, the gain over that prior, the
    Procrustes-aligned EPE and the EPE as a fraction of the mean-pose baseline. The targets are computed from seeds
    run with both conventions (paired by seed): the *gap* the annotation convention opens at stage I (stage I's test
    EPE on annotated minus on control labels), the *specific gain* of stage II's refinement (its gain over its
    prior on annotated minus on control labels) as a fraction of the mean gap, held to ≥ 50 % and to more than 3 ×
    its seed spread; stage III ≤ stage II; the final stage against the mean-pose baseline and against direct
    regression on the annotated labels. Where the control runs recorded the convention oracle
    (:mod:`handpose.oracle`), the gap is split into the labels' longer lever arm (oracle − control), which no
    correction of the convention removes, and the part one can remove (annotated − oracle), and the specific gain is
    also held to ≥ 50 % of that removable part.
    """
    settings: dict[tuple[str, tuple[str, ...], tuple[str, ...]], dict[str, list[Run]]] = {}
    for run in runs:
        labels = run_labels(run) if run.status == "completed" else None  # (may read the run's config: once per run)
        if labels in (ANNOTATED, CONTROL):
            settings.setdefault(_setting(run), {ANNOTATED: [], CONTROL: []})[labels].append(run)
    out = []
    complete = {k: v for k, v in settings.items() if v[ANNOTATED] and v[CONTROL]}
    for i, (setting, by_labels) in enumerate(sorted(complete.items(), key=lambda item: item[0])):
        budget, experiments, variants = setting
        stem = "fidelity" + ("" if budget == "cpu" else f"_{budget}") + (f"_{i + 1}" if len(complete) > 1 else "")
        what = " ".join([f"budget={budget}", *[f"+experiment={e}" for e in experiments], *variants])
        out.append((stem, _fidelity_stages(by_labels, what), _fidelity_targets(by_labels, what)))
    return out


def _fidelity_stages(by_labels: dict[str, list[Run]], what: str) -> Table:
    header = ["labels", "stage", "n", "test EPE", "EPE of its prior", "gain over its prior", "PA-EPE", "EPE / mean-pose"]
    rows, records = [], []
    for labels, members in by_labels.items():
        for stage, stage_label in STAGE_LABELS.items():
            epe = _per_seed(members, stage, "test_epe")
            if not epe:
                continue
            cells = {k: Cell(list(_per_seed(members, stage, k).values()))
                     for k in ("test_epe", "test_epe_prior", "gain", "procrustes", "of_mean_pose")}  # fmt: skip
            rows.append([labels, stage_label, str(len(epe)),
                         *[c.text(3 if k == "of_mean_pose" else 2, with_n=False) for k, c in cells.items()]])  # fmt: skip
            records.append({"labels": labels, "stage": stage, "n": len(epe), "seeds": " ".join(map(str, sorted(epe))),
                            **{f"{k}_mean": c.mean for k, c in cells.items()},
                            **{f"{k}_std": c.std for k, c in cells.items()}})  # fmt: skip
    caption = (f"The embedded benchmark's stages on both label conventions ({what}): test split, root-relative "
               "EPE in mm, mean ± std over seeds; `annotated` = keypoints as a dataset annotates them, `model` = "
               "the hand model's own joints (the control); gain = the stage's prior minus its output.")  # fmt: skip
    return Table("Fidelity: stages", caption, header, rows, records)


def _fidelity_targets(by_labels: dict[str, list[Run]], what: str) -> Table:
    ann, ctl = by_labels[ANNOTATED], by_labels[CONTROL]
    t = FIDELITY_TARGETS
    rows, records = [], []

    def add(name: str, target: str, value: Cell, shown: str, ok: bool | None) -> None:
        rows.append([name, target, shown, _met(ok)])
        records.append({"target": name, "goal": target, "mean": value.mean, "std": value.std, "n": value.n,
                        "values": " ".join(f"{v:.4f}" for v in value.values), "met": ok})  # fmt: skip

    prior_ratio = Cell(list(_per_seed(ctl, "prior", "of_mean_pose").values()))
    # ratios with three digits: a value just over its goal must not print as the goal
    add("stage I on the control labels / mean pose", f"≤ {t['prior_of_mean_pose']:.2f}", prior_ratio, prior_ratio.text(3),
        None if not prior_ratio.n else prior_ratio.mean <= t["prior_of_mean_pose"])
    gap = Cell(_paired(_per_seed(ann, "prior", "test_epe"), _per_seed(ctl, "prior", "test_epe")))
    add("gap the convention opens at stage I (mm)", "(for scale)", gap, gap.text(), None)
    specific = Cell(_paired(_per_seed(ann, "generator", "gain"), _per_seed(ctl, "generator", "gain")))
    fraction = specific.mean / gap.mean if specific.n and gap.n and gap.mean > 0 else math.nan
    spread_ok = specific.n > 1 and specific.mean > t["spread_factor"] * specific.std
    shown = (f"{specific.text()} mm = {100 * fraction:.0f} % of the gap" if not math.isnan(fraction) else specific.text())
    if specific.n > 1:
        shown += f"; {specific.mean / specific.std:.1f} × its spread" if specific.std > 0 else "; no spread"
    add("stage II's refinement: gain on annotated minus on control", f"≥ {100 * t['gap_removed']:.0f} % of the gap, "
        f"> {t['spread_factor']:.0f} × its spread", specific, shown,
        None if math.isnan(fraction) else bool(fraction >= t["gap_removed"] and spread_ok))
    # The part of the gap a refinement can remove (handpose.oracle): stage I on annotated labels minus the control
    # prior with the convention applied exactly; the rest is the annotated labels' longer lever arm about the root.
    oracle = _per_seed(ctl, "prior", "convention_oracle_test_epe")
    if oracle:
        lever = Cell(_paired(oracle, _per_seed(ctl, "prior", "test_epe")))
        add("of the gap, the labels' longer lever arm: the control prior with the convention applied exactly, minus "
            "the control prior (mm)", "(for scale)", lever, lever.text(), None)
        removable = Cell(_paired(_per_seed(ann, "prior", "test_epe"), oracle))
        add("of the gap, what a correction of the convention can remove: stage I on annotated labels minus the "
            "control prior with the convention applied exactly (mm)", "(for scale)", removable, removable.text(), None)
        share = specific.mean / removable.mean if specific.n and removable.n and removable.mean > 0 else math.nan
        if math.isnan(share):
            shown = specific.text() + ("; nothing removable" if removable.n and removable.mean <= 0 else "")
        else:
            shown = f"{specific.text()} mm = {100 * share:.0f} % of the removable part"
        add("stage II's refinement: gain on annotated minus on control, of the removable part",
            f"≥ {100 * t['gap_removed']:.0f} %, > {t['spread_factor']:.0f} × its spread", specific, shown,
            None if math.isnan(share) else bool(share >= t["gap_removed"] and spread_ok))
    for labels, members in by_labels.items():
        step = Cell(_paired(_per_seed(members, "adversarial", "test_epe"), _per_seed(members, "generator", "test_epe")))
        add(f"stage III minus stage II, {labels} labels (mm)", "≤ 0", step, step.text(), None if not step.n else step.mean <= 0)
    # the last stage the annotated runs reached (stage I alone where only it was run)
    final = next((s for s in ("adversarial", "generator", "prior") if _per_seed(ann, s, "test_epe")), "adversarial")
    final_ratio = Cell(list(_per_seed(ann, final, "of_mean_pose").values()))
    add(f"final stage ({final}) on the annotated labels / mean pose", f"≤ {t['final_of_mean_pose']:.2f}", final_ratio,
        final_ratio.text(3), None if not final_ratio.n else final_ratio.mean <= t["final_of_mean_pose"])
    fin, direct = _per_seed(ann, final, "test_epe"), _per_seed(ann, "direct", "test_epe")
    ratio = Cell([fin[s] / direct[s] for s in sorted(set(fin) & set(direct))])
    add("final stage / direct regression, annotated labels", f"≤ {t['final_of_direct']:.2f}", ratio, ratio.text(3),
        None if not ratio.n else ratio.mean <= t["final_of_direct"])
    seeds = sorted(set(_per_seed(ann, "prior", "test_epe")) & set(_per_seed(ctl, "prior", "test_epe")))
    caption = (f"The embedded benchmark's targets ({what}); differences are paired by seed (seeds with both "
               f"conventions: {seeds}); mean ± std over seeds; – where the runs do not measure it.")  # fmt: skip
    return Table("Fidelity: targets", caption, ["target", "goal", "measured", "met?"], rows, records)


def write_all(runs: list[Run], out_dir: str | Path) -> dict[str, Any]:
    """Write every paper table, the fidelity tables (where runs of both label conventions are present), the sweep
    table (Markdown + CSV) and ``pck.png`` into ``out_dir``."""
    from handpose.viz import plot_pck

    out = Path(out_dir)
    written: dict[str, Any] = {"tables": [], "fidelity": [], "sweep": None, "pck": None}
    for table in paper_tables(runs):
        budget = table.records[0]["budget"] if table.records else "cpu"
        stem = f"table{table.records[0]['table']}" + ("" if budget == "cpu" else f"_{budget}")
        written["tables"].append((table, table.write(out, stem)))
    for stem, stages, targets in fidelity_tables(runs):
        written["fidelity"] += [(stages, stages.write(out, stem)), (targets, targets.write(out, f"{stem}_targets"))]
    sweep = sweep_table(runs)
    written["sweep"] = (sweep, sweep.write(out, "sweep"))
    curves = pck_curves(runs)
    if curves:
        units = {_unit(label.rsplit(", ", 1)[-1].split("]")[0]) for label in curves}
        plot_pck(curves, out / "pck.png", xlabel=f"error threshold ({'/'.join(sorted(units))})",
                 title="PCK of each run's last stage (headline protocol)")  # fmt: skip
        written["pck"] = out / "pck.png"
    return written
