"""Sweeps end to end through the real command line: the λ grid (basic sweeper), the Optuna search, a failing trial,
the submitit launchers, and ``python -m handpose.report`` on what they wrote."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.helpers import compose_train

pytestmark = pytest.mark.slow
TINY = ["+experiment=smoke", "stages=[prior]", "stage.prior.max_batches=2", "data.num_samples={train: 32, val: 16, test: 16}"]


def _train(args: list[str], cwd: Path, log_dir: Path, cache_dir: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled"}
    proc = subprocess.run([sys.executable, "-m", "handpose.train", *args, f"paths.log_dir={log_dir}"],
                          capture_output=True, text=True, env=env, timeout=timeout, cwd=cwd)  # fmt: skip
    return proc


def _sweep_dir(log_dir: Path) -> Path:
    (sweep,) = list((log_dir / "multiruns").iterdir())
    return sweep


def _report(paths: list[Path], out: Path) -> str:
    proc = subprocess.run([sys.executable, "-m", "handpose.report", *map(str, paths), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_lambda_grid_runs_every_job_and_a_failing_one_is_recorded(tmp_path, cache_dir):
    # from a directory outside the checkout: sweeps/ is on Hydra's search path wherever the command runs
    proc = _train(["-m", "+sweep=lambda_grid", *TINY, "loss.lambda_len=0.01,nan", "loss.lambda_dir=0.1"], tmp_path, tmp_path / "logs", cache_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]  # the failed job does not end the sweep
    sweep = _sweep_dir(tmp_path / "logs")
    jobs = sorted((p for p in sweep.iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
    assert len(jobs) == 2
    good, bad = (json.loads((j / "summary.json").read_text()) for j in jobs)
    assert good["status"] == "completed" and "loss.lambda_len=0.01" in good["overrides"]
    # a NaN loss weight is caught by the config validation before the job builds anything (a diverging job fails the
    # same way: tests/test_experiments.py)
    assert bad["status"] == "failed" and "loss.lambda_len=nan" in bad["error"] and "loss.lambda_len=nan" in bad["overrides"]
    out = _report([sweep], tmp_path / "report")
    assert "| 0 | loss.lambda_len=0.01 | completed |" in out and "| 1 | loss.lambda_len=nan | failed |" in out
    assert f"{good['stages'][0]['test_epe']:.2f} / {good['stages'][0]['test_auc']:.3f}" in out
    assert (tmp_path / "report" / "sweep.csv").is_file() and (tmp_path / "report" / "pck.png").is_file()


def test_grid_values_come_from_the_sweep_file(tmp_path):
    cfg = yaml.safe_load((Path(__file__).parents[1] / "sweeps" / "sweep" / "lambda_grid.yaml").read_text())
    params = cfg["hydra"]["sweeper"]["params"]
    assert set(params) == {"loss.lambda_len", "loss.lambda_dir"} and all("," in str(v) for v in params.values())


def test_optuna_search_returns_the_validation_epe_and_survives_a_failed_trial(tmp_path, cache_dir):
    # the sampler's seed fixes which trial draws the NaN weight; one of the batch of two fails, the other completes
    args = ["-m", "+sweep=lambda_optuna", *TINY, "hydra.sweeper.n_trials=2", "hydra.sweeper.n_jobs=2",
            "loss.lambda_dir=choice(0.1,nan)"]  # fmt: skip
    proc = _train(args, tmp_path, tmp_path / "logs", cache_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sweep = _sweep_dir(tmp_path / "logs")
    summaries = [json.loads((sweep / str(i) / "summary.json").read_text()) for i in range(2)]
    statuses = sorted(s["status"] for s in summaries)
    assert statuses == ["completed", "failed"], statuses
    done = next(s for s in summaries if s["status"] == "completed")
    results = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    # the objective is the value the entry point returned: the last stage's best validation EPE of the good trial
    assert results["best_value"] == pytest.approx(done["stages"][-1]["best_val_epe"])
    assert results["best_params"]["loss.lambda_dir"] == 0.1
    out = _report([sweep], tmp_path / "report")
    assert "failed" in out and "completed" in out


def test_optuna_search_without_failures(tmp_path, cache_dir):
    proc = _train(["-m", "+sweep=lambda_optuna", *TINY, "hydra.sweeper.n_trials=2"], tmp_path, tmp_path / "logs", cache_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sweep = _sweep_dir(tmp_path / "logs")
    values = [json.loads((sweep / str(i) / "summary.json").read_text())["stages"][0]["best_val_epe"] for i in range(2)]
    results = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert results["best_value"] == pytest.approx(min(values))
    for i in range(2):  # each trial's λ are log-uniform draws inside the file's ranges
        overrides = dict(o.split("=", 1) for o in json.loads((sweep / str(i) / "summary.json").read_text())["overrides"] if "lambda" in o)
        assert 0.001 <= float(overrides["loss.lambda_len"]) <= 0.1 and 0.01 <= float(overrides["loss.lambda_dir"]) <= 1.0


def test_submitit_local_runs_a_job(tmp_path, cache_dir):
    pytest.importorskip("submitit")
    proc = _train(["-m", "hydra/launcher=submitit_local", *TINY, "hydra.launcher.timeout_min=5"], tmp_path, tmp_path / "logs", cache_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((_sweep_dir(tmp_path / "logs") / "0" / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["stages"][0]["test_epe"] > 0


@pytest.mark.parametrize("launcher", ["submitit_local", "submitit_slurm"])
def test_launcher_configs_compose_and_instantiate(launcher, tmp_path):
    import hydra
    from omegaconf import OmegaConf

    cfg = compose_train([f"hydra/launcher={launcher}", "trainer=ddp", "trainer.devices=4"])
    params = OmegaConf.to_container(cfg.hydra.launcher, resolve=False)
    assert params["_target_"].startswith("hydra_plugins.hydra_submitit_launcher")
    if launcher == "submitit_slurm":  # one task per GPU, and a requeue budget
        assert cfg.hydra.launcher.tasks_per_node == 4 and cfg.hydra.launcher.gpus_per_node == 4
        assert cfg.hydra.launcher.max_num_timeout > 0 and cfg.hydra.launcher.signal_delay_s > 0
    override = compose_train([f"hydra/launcher={launcher}", "hydra.launcher.timeout_min=7"])
    assert override.hydra.launcher.timeout_min == 7
    keep = {k: v for k, v in params.items() if not isinstance(v, str) or "${" not in v}
    launcher_obj = hydra.utils.instantiate(keep)
    assert type(launcher_obj).__name__ == {"submitit_local": "LocalLauncher", "submitit_slurm": "SlurmLauncher"}[launcher]


def test_report_rebuilds_paper_tables_from_known_numbers(tmp_path):
    """Runs with known numbers in → the same numbers (mean ± std over seeds) in the paper-layout tables."""
    from handpose.runs import write_summary
    from handpose.tables import load_runs, paper_tables, write_all

    known = {("table3/gcn", 1): 40.0, ("table3/gcn", 2): 42.0, ("table3/gcn", 3): 44.0, ("table3/fc", 1): 50.0}
    for i, ((row, seed), epe) in enumerate(known.items()):
        run = tmp_path / "multirun" / str(i)
        run.mkdir(parents=True)
        stages = [{"stage": "prior", "test_epe": 60.0 + seed, "test_auc": 0.1, "protocol": "root_relative"},
                  {"stage": "generator", "test_epe": epe, "test_auc": 0.2, "protocol": "root_relative"}]  # fmt: skip
        profiled = ["trainer.profiler=simple"] if seed == 3 else []  # measuring where the time goes: still the row
        write_summary(run, {"status": "completed", "overrides": [f"+experiment={row}", f"seed={seed}", *profiled], "seed": seed,
                            "data": "synthetic", "stages": stages, "mean_pose_baseline_test_epe": 70.0})  # fmt: skip
    variant = tmp_path / "multirun" / "8"  # a variant of a row (a method override) is not the row
    variant.mkdir()
    write_summary(variant, {"status": "completed", "overrides": ["+experiment=table3/gcn", "seed=4", "loss.lambda_wass=0.0"],
                            "seed": 4, "data": "synthetic", "stages": [{"stage": "generator", "test_epe": 99.0, "test_auc": 0.0,
                                                                          "protocol": "root_relative"}]})  # fmt: skip
    failed = tmp_path / "multirun" / "9"
    failed.mkdir()
    write_summary(failed, {"status": "failed", "overrides": ["+experiment=table3/fc", "seed=2"], "seed": 2, "data": "synthetic",
                           "stages": [], "error": "FloatingPointError: boom"})  # fmt: skip
    runs = load_runs([tmp_path / "multirun"])
    (table,) = paper_tables(runs)
    gcn = [r for r in table.records if r["row"] == "gcn"][0]
    assert gcn["mean"] == pytest.approx(42.0) and gcn["std"] == pytest.approx(np.std([40, 42, 44], ddof=1)) and gcn["n"] == 3
    fc = [r for r in table.records if r["row"] == "fc"][0]
    assert fc["mean"] == 50.0 and fc["n"] == 1 and math.isnan(fc["std"])
    md = table.markdown()
    assert "| 1: FC | 50.00 |" in md and "| 3: GCN | 42.00 ± 2.00 (n=3) |" in md
    assert "root_relative (mm)" in table.caption and "1 failed run(s) left out" in table.caption
    written = write_all(runs, tmp_path / "out")
    csv_text = (tmp_path / "out" / "table3.csv").read_text()
    assert "gcn" in csv_text and "42.0" in csv_text and written["sweep"][0].rows[-1][2] == "failed"


def test_report_on_real_runs_keeps_their_numbers(tmp_path, cache_dir):
    """Table 2 (one row per stage) from two seeds of a smoke run: each cell is the mean of the runs' own test EPEs."""
    from handpose.tables import load_runs, paper_tables
    from handpose.train import run

    summaries = []
    for seed in (1, 2):
        cfg = compose_train(["+experiment=table2/stages", "budget=smoke", f"seed={seed}", "stages=[prior,generator]",
                             "stage.prior.max_batches=2", "stage.generator.max_batches=2"],
                            output_dir=str(tmp_path / "runs" / str(seed)), cache_dir=cache_dir)  # fmt: skip
        from omegaconf import open_dict

        with open_dict(cfg):
            cfg.paths.log_dir = str(tmp_path / "logs")
        summary = run(cfg)
        # a compose-API run has no Hydra overrides: record them as the command line would have
        summary["overrides"] = ["+experiment=table2/stages", "budget=smoke", f"seed={seed}"]
        (tmp_path / "runs" / str(seed) / "summary.json").write_text(json.dumps(summary))
        summaries.append(summary)
    (table,) = paper_tables(load_runs([tmp_path / "runs"]))
    for stage in ("prior", "generator"):
        cell = [r for r in table.records if r["stage"] == stage][0]
        assert cell["mean"] == pytest.approx(np.mean([s["stages"][["prior", "generator"].index(stage)]["test_epe"] for s in summaries]))
        assert cell["n"] == 2 and cell["budget"] == "smoke"
