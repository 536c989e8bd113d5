"""The fidelity table of ``python -m handpose.report``: runs of both synthetic label conventions with known numbers
in, the stage table and the embedded benchmark's targets out (gap, specific gain, spreads, ratios), paired by seed."""

from __future__ import annotations

import csv
import json
import statistics
import sys

import pytest
import yaml

from handpose.report import main as report_main
from handpose.runs import write_summary
from handpose.tables import fidelity_tables, load_runs, run_labels, write_all

SEEDS = (1, 2, 3)
MEAN_POSE = {"annotated": 75.0, "model": 69.0}
# test EPE per (labels, stage) and seed; generator/adversarial rows also carry their prior's EPE (gain = prior - EPE)
KNOWN = {
    ("annotated", "direct"): [34.0, 35.0, 36.0],
    ("annotated", "prior"): [40.0, 42.0, 44.0],
    ("annotated", "generator"): [37.0, 39.4, 40.6],  # its prior = stage I: gains 3.0, 2.6, 3.4
    ("annotated", "adversarial"): [36.5, 39.0, 40.0],  # its prior = 37.5, 39.9, 41.0
    ("model", "prior"): [36.0, 37.0, 38.0],
    ("model", "generator"): [35.9, 36.9, 37.8],  # gains 0.1, 0.1, 0.2
    ("model", "adversarial"): [36.0, 37.0, 37.9],  # worse than stage II
}
ADV_PRIOR = {"annotated": [37.5, 39.9, 41.0], "model": [36.0, 37.0, 37.9]}
# the control prior's hands with the convention applied exactly, against the annotated keypoints (handpose.oracle)
ORACLE = [38.5, 39.0, 41.0]


def _row(stage: str, epe: float, prior: float | None = None) -> dict:
    return {"stage": stage, "test_epe": epe, "test_epe_prior": prior, "test_auc": 0.5, "protocol": "root_relative",
            "protocols": {"procrustes": epe / 3}}  # fmt: skip


def _write_runs(root, labels: str, extra: list[str] = (), offset: float = 0.0, record_labels: bool = True) -> None:
    """One pipeline run per seed (stages I-III) and, on the annotated labels, one direct-regression run per seed."""
    for i, seed in enumerate(SEEDS):
        prior = KNOWN[(labels, "prior")][i] + offset
        stages = [_row("prior", prior), _row("generator", KNOWN[(labels, "generator")][i] + offset, prior),
                  _row("adversarial", KNOWN[(labels, "adversarial")][i] + offset, ADV_PRIOR[labels][i] + offset)]  # fmt: skip
        if labels == "model":
            stages[0]["convention_oracle_test_epe"] = ORACLE[i] + offset
        overrides = [f"seed={seed}", *extra] + ([] if labels == "annotated" else ["data.reader_options.labels=model"])
        run = root / f"{labels}-{seed}{'-' + '-'.join(extra) if extra else ''}"
        run.mkdir(parents=True)
        summary = {"status": "completed", "overrides": overrides, "seed": seed, "data": "synthetic", "stages": stages,
                   "mean_pose_baseline_test_epe": MEAN_POSE[labels]}  # fmt: skip
        if record_labels:
            summary["labels"] = labels
        else:  # an older run: the convention only in its composed config
            (run / ".hydra").mkdir()
            (run / ".hydra" / "config.yaml").write_text(
                yaml.safe_dump({"data": {"reader_options": {"labels": labels}}})
            )
        write_summary(run, summary)
        if labels == "annotated":
            direct = root / f"direct-{seed}{'-' + '-'.join(extra) if extra else ''}"
            direct.mkdir()
            write_summary(direct, {"status": "completed", "overrides": ["+experiment=direct_regression", f"seed={seed}", *extra],
                                   "seed": seed, "data": "synthetic", "labels": "annotated",
                                   "stages": [_row("direct", KNOWN[("annotated", "direct")][i] + offset)],
                                   "mean_pose_baseline_test_epe": MEAN_POSE[labels]})  # fmt: skip


def _target(table, name: str) -> dict:
    """The target named ``name`` exactly, else the one target whose name starts with it."""
    exact = [r for r in table.records if r["target"] == name]
    (rec,) = exact or [r for r in table.records if r["target"].startswith(name)]
    return rec


def test_fidelity_targets_from_known_numbers(tmp_path):
    _write_runs(tmp_path, "annotated")
    _write_runs(tmp_path, "model", record_labels=False)
    failed = tmp_path / "failed"
    failed.mkdir()
    write_summary(failed, {"status": "failed", "overrides": ["seed=9"], "seed": 9, "data": "synthetic", "labels": "model",
                           "stages": [_row("prior", 1.0)]})  # fmt: skip
    runs = load_runs([tmp_path])
    assert {run_labels(r) for r in runs} == {"annotated", "model"}  # the older runs' convention from .hydra/config.yaml
    ((stem, stages, targets),) = fidelity_tables(runs)
    assert stem == "fidelity"

    # the stage table: mean ± std over the seeds, per convention and stage (the failed run left out)
    by = {(r["labels"], r["stage"]): r for r in stages.records}
    assert set(by) == set(KNOWN)
    for key, values in KNOWN.items():
        assert by[key]["n"] == 3 and by[key]["test_epe_mean"] == pytest.approx(statistics.fmean(values))
        assert by[key]["test_epe_std"] == pytest.approx(statistics.stdev(values))
    gains = [p - e for p, e in zip(KNOWN[("annotated", "prior")], KNOWN[("annotated", "generator")])]
    assert by[("annotated", "generator")]["gain_mean"] == pytest.approx(statistics.fmean(gains))
    assert by[("model", "prior")]["of_mean_pose_mean"] == pytest.approx(
        statistics.fmean(KNOWN[("model", "prior")]) / 69.0
    )

    # the targets, each from its definition, paired by seed
    gap = [a - c for a, c in zip(KNOWN[("annotated", "prior")], KNOWN[("model", "prior")])]  # 4, 5, 6
    rec = _target(targets, "gap")
    assert rec["mean"] == pytest.approx(5.0) and rec["std"] == pytest.approx(1.0) and rec["met"] is None
    ctl_gains = [p - e for p, e in zip(KNOWN[("model", "prior")], KNOWN[("model", "generator")])]
    specific = [a - c for a, c in zip(gains, ctl_gains)]  # 2.9, 2.5, 3.2: 57 % of the gap, 8 x its spread
    rec = _target(targets, "stage II's refinement: gain on annotated minus on control")
    assert rec["mean"] == pytest.approx(statistics.fmean(specific)) and rec["std"] == pytest.approx(
        statistics.stdev(specific)
    )
    assert statistics.fmean(specific) / statistics.fmean(gap) >= 0.5 and rec["met"] is True
    # the gap split by the oracle: what no correction removes (oracle - control), what one can (annotated - oracle)
    lever = [o - c for o, c in zip(ORACLE, KNOWN[("model", "prior")])]
    rec = _target(targets, "of the gap, the labels' longer lever arm")
    assert rec["mean"] == pytest.approx(statistics.fmean(lever)) and rec["met"] is None
    removable = [a - o for a, o in zip(KNOWN[("annotated", "prior")], ORACLE)]
    rec = _target(targets, "of the gap, what a correction of the convention can remove")
    assert rec["mean"] == pytest.approx(statistics.fmean(removable)) and rec["met"] is None
    assert statistics.fmean(lever) + statistics.fmean(removable) == pytest.approx(statistics.fmean(gap))
    rec = _target(targets, "stage II's refinement: gain on annotated minus on control, of the removable part")
    assert rec["mean"] == pytest.approx(statistics.fmean(specific)) and rec["met"] is True
    assert (
        f"{100 * statistics.fmean(specific) / statistics.fmean(removable):.0f} % of the removable part"
        in targets.markdown()
    )
    assert _target(targets, "stage I on the control")["met"] is False  # 0.54 of the mean pose
    assert _target(targets, "stage III minus stage II, annotated")["met"] is True
    assert _target(targets, "stage III minus stage II, model")["met"] is False
    rec = _target(targets, "final stage (adversarial)")
    assert (
        rec["mean"] == pytest.approx(statistics.fmean(KNOWN[("annotated", "adversarial")]) / 75.0)
        and rec["met"] is False
    )
    rec = _target(targets, "final stage / direct")
    ratio = [f / d for f, d in zip(KNOWN[("annotated", "adversarial")], KNOWN[("annotated", "direct")])]
    assert rec["mean"] == pytest.approx(statistics.fmean(ratio)) and rec["n"] == 3 and rec["met"] is False
    md = targets.markdown()
    assert "57 % of the gap" in md and "| ≤ 0.75 |" in md and "**no**" in md and "[1, 2, 3]" in targets.caption


def test_specific_gain_within_its_spread_is_not_met(tmp_path):
    """80 % of the gap but a seed spread of the same order as the gain: not a finding, so the target is not met."""
    _write_runs(tmp_path, "annotated")
    _write_runs(tmp_path, "model")
    noisy = tmp_path / "annotated-2"  # stage II on seed 2 gains 6 mm instead of 2.6
    summary = json.loads((noisy / "summary.json").read_text())
    summary["stages"][1]["test_epe"] = summary["stages"][1]["test_epe_prior"] - 6.0
    write_summary(noisy, summary)
    ((_, _, targets),) = fidelity_tables(load_runs([tmp_path]))
    rec = _target(targets, "stage II's refinement: gain on annotated minus on control")
    assert [float(v) for v in rec["values"].split()] == pytest.approx([2.9, 5.9, 3.2])
    assert rec["mean"] / 5.0 >= 0.5 and not rec["mean"] > 3 * rec["std"] and rec["met"] is False


def test_stage_one_runs_alone_give_the_gap_and_their_own_final_stage(tmp_path):
    """Runs of stage I only (`stages=[prior]`): the gap and its split are computed, the stage-II targets are not, and
    the final stage is stage I itself (not a generator the runs never trained)."""
    _write_runs(tmp_path, "annotated")
    _write_runs(tmp_path, "model")
    for run in tmp_path.iterdir():
        summary = json.loads((run / "summary.json").read_text())
        summary["stages"] = summary["stages"][:1]
        write_summary(run, summary)
    ((_, stages, targets),) = fidelity_tables(load_runs([tmp_path]))
    assert {r["stage"] for r in stages.records} == {"prior", "direct"}
    assert _target(targets, "gap")["mean"] == pytest.approx(5.0)
    assert _target(targets, "of the gap, the labels' longer lever arm")["mean"] == pytest.approx(
        statistics.fmean(o - c for o, c in zip(ORACLE, KNOWN[("model", "prior")]))
    )
    assert _target(targets, "stage II's refinement: gain on annotated minus on control")["n"] == 0
    rec = _target(targets, "final stage (prior)")
    assert rec["mean"] == pytest.approx(statistics.fmean(KNOWN[("annotated", "prior")]) / 75.0) and rec["n"] == 3
    rec = _target(targets, "final stage / direct")
    ratio = [p / d for p, d in zip(KNOWN[("annotated", "prior")], KNOWN[("annotated", "direct")])]
    assert rec["mean"] == pytest.approx(statistics.fmean(ratio)) and rec["met"] is False


def test_settings_and_conventions_group_the_runs(tmp_path):
    """A method override makes a setting of its own; a setting with one convention only, and real datasets, give no
    fidelity table; `python -m handpose.report` prints and writes the tables."""
    _write_runs(tmp_path, "annotated")
    _write_runs(tmp_path, "model")
    _write_runs(tmp_path, "annotated", extra=["loss.lambda_dir=0.0"], offset=10.0)
    _write_runs(tmp_path, "model", extra=["loss.lambda_dir=0.0"], offset=10.0)
    _write_runs(tmp_path, "annotated", extra=["loss.lambda_len=0.0"])  # no control run of this setting
    real = tmp_path / "stb"
    real.mkdir()
    write_summary(real, {"status": "completed", "overrides": ["data=stb"], "seed": 1, "data": "stb", "labels": None,
                         "stages": [_row("prior", 9.0)]})  # fmt: skip
    tables = fidelity_tables(load_runs([tmp_path]))
    assert [stem for stem, _, _ in tables] == ["fidelity_1", "fidelity_2"]
    (plain,) = [t for _, t, _ in tables if "lambda_dir" not in t.caption]
    (variant,) = [t for _, t, _ in tables if "loss.lambda_dir=0.0" in t.caption]
    plain_prior, variant_prior = (next(r for r in t.records if (r["labels"], r["stage"]) == ("annotated", "prior"))
                                  for t in (plain, variant))  # fmt: skip
    assert variant_prior["test_epe_mean"] - plain_prior["test_epe_mean"] == pytest.approx(10.0)
    written = write_all(load_runs([tmp_path]), tmp_path / "out")
    assert {p.name for _, files in written["fidelity"] for p in files} >= {"fidelity_1.md", "fidelity_1_targets.csv"}


def test_report_command_prints_the_fidelity_tables(tmp_path, capsys):
    _write_runs(tmp_path / "runs", "annotated")
    _write_runs(tmp_path / "runs", "model")
    assert report_main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "**Fidelity: stages.**" in out and "**Fidelity: targets.**" in out and "fidelity_targets.md" in out
    with open(tmp_path / "out" / "fidelity_targets.csv") as fh:
        gap = next(r for r in csv.DictReader(fh) if r["target"].startswith("gap"))
    assert float(gap["mean"]) == pytest.approx(5.0) and gap["n"] == "3"


@pytest.mark.slow
def test_fidelity_script_runs_both_conventions_and_the_control(tmp_path, cache_dir, monkeypatch, capsys):
    """`benchmarks/fidelity_table.sh` at the smoke size, one seed: three real runs (pipeline on each convention, direct
    on the annotated labels), each recording its convention, and a targets table that is their own numbers."""
    import os
    import subprocess

    from handpose.utils.config import PROJECT_ROOT

    out = tmp_path / "fidelity"
    env = {**os.environ, "BUDGET": "smoke", "SEEDS": "1", "OUT": str(out), "PY": sys.executable,
           "HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled"}  # fmt: skip
    tiny = ["data.num_samples={train: 32, val: 16, test: 16}", f"paths.log_dir={tmp_path / 'logs'}",
            *[f"stage.{s}.max_batches=2" for s in ("prior", "generator", "adversarial")]]  # fmt: skip
    proc = subprocess.run(["bash", str(PROJECT_ROOT / "benchmarks" / "fidelity_table.sh"), *tiny], capture_output=True,
                          text=True, env=env, timeout=900, check=False)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    summaries = [json.loads(p.read_text()) for p in sorted(out.rglob("summary.json"))]
    assert sorted((s["labels"], tuple(r["stage"] for r in s["stages"])) for s in summaries) == [
        ("annotated", ("direct",)), ("annotated", ("prior", "generator", "adversarial")),
        ("model", ("prior", "generator", "adversarial"))]  # fmt: skip
    assert all(s["status"] == "completed" and s["seed"] == 1 for s in summaries)
    epe = {(s["labels"], r["stage"]): r["test_epe"] for s in summaries for r in s["stages"]}
    with open(out / "report" / "fidelity_smoke_targets.csv") as fh:  # a budget other than cpu names the file
        rows = {r["target"]: r for r in csv.DictReader(fh)}
    gap = next(r for t, r in rows.items() if t.startswith("gap"))
    assert float(gap["mean"]) == pytest.approx(epe[("annotated", "prior")] - epe[("model", "prior")], abs=1e-6)
    ratio = next(r for t, r in rows.items() if t.startswith("final stage / direct"))
    assert float(ratio["mean"]) == pytest.approx(
        epe[("annotated", "adversarial")] / epe[("annotated", "direct")], abs=1e-6
    )
    # the control run's stage I measured the oracle on its own test samples (its prior's EPE there is the stage's)
    (control,) = [s["stages"][0] for s in summaries if s["labels"] == "model"]
    assert control["convention_oracle_prior_epe"] == pytest.approx(control["test_epe"], abs=1e-3)
    removable = next(
        r for t, r in rows.items() if t.startswith("of the gap, what a correction of the convention can remove")
    )
    want = epe[("annotated", "prior")] - control["convention_oracle_test_epe"]
    assert float(removable["mean"]) == pytest.approx(want, abs=1e-6)
    # `python -m handpose.oracle` measures the same on the finished run (for runs from before it was recorded)
    from handpose.oracle import main as oracle_main

    monkeypatch.setenv("HANDPOSE_CACHE", cache_dir)  # the runs' renders, read back
    (control_dir,) = [p.parent for p in out.rglob("summary.json") if json.loads(p.read_text())["labels"] == "model"]
    before = json.loads((control_dir / "summary.json").read_text())
    for key in ("convention_oracle_test_epe", "convention_oracle_prior_epe"):
        before["stages"][0].pop(key)
    write_summary(control_dir, before)
    assert oracle_main([str(control_dir), "--write"]) == 0
    again = json.loads((control_dir / "summary.json").read_text())["stages"][0]
    for key in ("convention_oracle_test_epe", "convention_oracle_prior_epe"):
        assert again[key] == pytest.approx(control[key], abs=1e-4)
    assert oracle_main([str(tmp_path)]) == 2  # not a run folder: said, not a traceback

    # the same prior measured on data read with another reader option (--reader-option): printed, never recorded
    def measured(*extra: str) -> dict:
        capsys.readouterr()
        assert oracle_main([str(control_dir), *extra]) == 0
        line = capsys.readouterr().out.strip().splitlines()[-1]
        return json.loads(line.rsplit(" (", 1)[1].removesuffix(")"))

    same = measured("--reader-option", "wrist_proximal_mm=10.0")  # the default, spelled out: the same data
    for key in ("convention_oracle_test_epe", "convention_oracle_prior_epe"):
        assert same[key] == pytest.approx(control[key], abs=1e-4)
    moved = measured("--reader-option", "wrist_proximal_mm=0")  # the annotated wrist at the model's
    assert moved["convention_oracle_test_epe"] != pytest.approx(control["convention_oracle_test_epe"], abs=1e-3)
    assert json.loads((control_dir / "summary.json").read_text())["stages"][0] == again
    for bad in (["--reader-option", "labels=annotated"], ["--reader-option", "wrist_proximal_mm=0", "--write"]):
        with pytest.raises(SystemExit) as err:
            oracle_main([str(control_dir), *bad])
        assert err.value.code == 2
    assert "Fidelity: targets" in proc.stdout


def test_fidelity_script_stops_before_its_first_job_without_a_gpu(tmp_path):
    """The GPU budget on a machine without CUDA: one message naming the key, exit status non-zero, no job started."""
    import os
    import subprocess

    import torch

    from handpose.utils.config import PROJECT_ROOT

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device: the GPU budget would run")
    out = tmp_path / "fidelity"
    env = {**os.environ, "OUT": str(out), "PY": sys.executable, "WANDB_MODE": "disabled"}
    proc = subprocess.run(["bash", str(PROJECT_ROOT / "benchmarks" / "fidelity_table.sh")], capture_output=True,
                          text=True, env=env, timeout=300, check=False)  # fmt: skip
    assert proc.returncode != 0
    assert "trainer.accelerator='gpu'" in proc.stderr and "trainer.accelerator=cpu" in proc.stderr
    assert not out.exists()
