"""A killed run resumed with ``python -m handpose.train resume=RUN`` ends bit for bit where an uninterrupted one does.

Each case launches the real command line, kills it with SIGKILL at a point read from the files it writes (during
stage I, between stages, during stage III), resumes it, and compares every stage's selected weights, summary row,
test results and metrics history with an uninterrupted run of the same settings (deterministic CPU settings).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.slow

ARGS = [
    "+experiment=smoke", "trainer.deterministic=true", "data.num_samples.train=64",
    "stage.prior.trainer.max_epochs=3", "stage.generator.trainer.max_epochs=2", "stage.adversarial.trainer.max_epochs=3",
]  # fmt: skip


def _env(cache_dir: str) -> dict[str, str]:
    return {**os.environ, "HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled"}


def _train(args: list[str], cache_dir: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "handpose.train", *args], capture_output=True, text=True,
                          env={**_env(cache_dir), **env}, timeout=600, cwd=cwd)  # fmt: skip


def _summary(run: Path) -> dict:
    try:
        return json.loads((run / "summary.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def _kill_when(run: Path, cache_dir: str, ready, what: str) -> None:
    """Start the run, SIGKILL it as soon as ``ready(run)`` holds; fail if it finished first."""
    proc = subprocess.Popen([sys.executable, "-m", "handpose.train", *ARGS, f"hydra.run.dir={run}"], env=_env(cache_dir),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=run.parent)  # fmt: skip
    deadline = time.time() + 600
    while not ready(run):
        if proc.poll() is not None:
            pytest.fail(f"the run ended (rc {proc.returncode}) before {what}: {proc.stderr.read()[-2000:]}")
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert _summary(run).get("status") == "running", "the kill must leave an unfinished run"


def _metric_history(stage_dir: Path) -> list[tuple]:
    with (stage_dir / "csv" / "version_0" / "metrics.csv").open(newline="") as fh:
        return [(r["epoch"], r["step"], r.get("val/epe"), r.get("train/loss_epoch")) for r in csv.DictReader(fh)]


def _assert_same_run(resumed: Path, reference: Path) -> None:
    a, b = _summary(resumed), _summary(reference)
    assert a["status"] == b["status"] == "completed"
    assert [r["stage"] for r in a["stages"]] == [r["stage"] for r in b["stages"]] == ["prior", "generator", "adversarial"]
    for ra, rb in zip(a["stages"], b["stages"]):
        stage = ra["stage"]
        for key in ("best_val_epe", "test_epe", "test_auc", "test_epe_prior", "protocols"):
            assert ra[key] == rb[key], (stage, key, ra[key], rb[key])
        wa = torch.load(ra["checkpoint"], map_location="cpu", weights_only=True)["state_dict"]
        wb = torch.load(rb["checkpoint"], map_location="cpu", weights_only=True)["state_dict"]
        assert wa.keys() == wb.keys()
        for k in wa:
            assert torch.equal(wa[k], wb[k]), f"{stage}: {k} differs"
        assert (resumed / stage / "test_results.json").read_text() == (reference / stage / "test_results.json").read_text()
        assert _metric_history(resumed / stage) == _metric_history(reference / stage), stage
        assert not list((resumed / stage / "csv").glob("version_1")), "one metrics history per stage"
    assert a["mean_pose_baseline_test_epe"] == b["mean_pose_baseline_test_epe"]
    assert a["resumed"], "the summary records the resume"


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache_dir) -> Path:
    run = tmp_path_factory.mktemp("reference") / "run"
    proc = _train([*ARGS, f"hydra.run.dir={run}"], cache_dir, run.parent)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run


def _first_epoch_done(stage_dir: Path) -> bool:
    """The stage's first ``last.ckpt`` is written *and* its first epoch's rows are on disk.

    Lightning writes the epoch's ``last.ckpt`` in ``on_train_epoch_end`` and logs the epoch's aggregated training
    metrics (``train/loss_epoch``) just after it; a kill in those few milliseconds leaves a checkpoint of epoch 0
    whose ``train/loss_epoch`` row was never written, and the resumed fit (from epoch 1) cannot log it again
    (docs/reliability.md names this gap). The kill waits for the row, so the test checks what resume guarantees.
    (That logging also rewrites the file with new columns; a kill during the rewrite is covered by
    ``test_reliability.py::test_metrics_history_survives_a_kill_during_the_header_rewrite``.)
    """
    metrics = stage_dir / "csv" / "version_0" / "metrics.csv"
    if not (stage_dir / "checkpoints" / "last.ckpt").is_file() or not metrics.is_file():
        return False
    try:
        with metrics.open(newline="") as fh:
            return any(r.get("epoch") == "0" and r.get("train/loss_epoch") for r in csv.DictReader(fh))
    except (OSError, csv.Error):
        return False


def _fit_seconds_in_checkpoints(run: Path, done: list[str]) -> dict[str, float]:
    """Per unfinished stage with a resumable ``last.ckpt``: the fit seconds its Timer state records."""
    out = {}
    for stage in ("prior", "generator", "adversarial"):
        last = run / stage / "checkpoints" / "last.ckpt"
        if stage not in done and last.is_file():
            state = torch.load(last, map_location="cpu", weights_only=True).get("callbacks", {})
            out[stage] = float(state["Timer"]["time_elapsed"]["train"])
    return out


@pytest.mark.parametrize(
    "what, ready, same_command",
    [
        ("stage I's first epoch checkpoint", lambda run: _first_epoch_done(run / "prior"), False),
        ("stage I finished", lambda run: len(_summary(run).get("stages", [])) == 1, False),
        # resumed by launching the same command into the same folder again (what a SLURM requeue does)
        ("stage III's first epoch checkpoint", lambda run: _first_epoch_done(run / "adversarial"), True),
    ],
    ids=["during-stage-I", "between-stages", "during-stage-III-requeued"],
)
def test_killed_run_resumes_bit_exact(tmp_path, cache_dir, reference, what, ready, same_command):
    run = tmp_path / "run"
    _kill_when(run, cache_dir, ready, what)
    done_before = [r["stage"] for r in _summary(run)["stages"]]
    interrupted = _fit_seconds_in_checkpoints(run, done_before)
    proc = _train([*ARGS, f"hydra.run.dir={run}"] if same_command else [f"resume={run}"], cache_dir, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _assert_same_run(run, reference)
    log = (run / "train.log").read_text()
    for stage in done_before:  # finished stages are not trained again
        assert f"stage {stage}: finished before the interruption" in log
    # An interrupted stage's minutes include its fit before the kill (the Timer state its checkpoint holds).
    rows = {r["stage"]: r for r in _summary(run)["stages"]}
    for stage, seconds in interrupted.items():
        assert seconds > 0
        assert rows[stage]["minutes_before_resume"] == pytest.approx(seconds / 60.0, rel=1e-9), stage
        assert rows[stage]["minutes"] > rows[stage]["minutes_before_resume"], stage
    assert not any("minutes_before_resume" in r for r in _summary(reference)["stages"])
    if not same_command:
        assert list((run / ".hydra").glob("resume_*/overrides.yaml")), "the resume command is recorded beside the config"
    assert (run / ".hydra" / "config.yaml").read_text().count("resume: null") == 1, "the run's own config is kept"


def test_resume_refuses_other_overrides_and_leaves_the_run(tmp_path, cache_dir, reference):
    before = (reference / "summary.json").read_text()
    proc = _train([f"resume={reference}", "seed=3"], cache_dir, tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "drop the other overrides ['seed=3']" in proc.stderr
    assert (reference / "summary.json").read_text() == before
    # a folder that is no run: refused, and the run folder Hydra made for the refused command is removed again
    root = tmp_path / "root"
    proc = _train([f"resume={tmp_path / 'nothing'}"], cache_dir, tmp_path, HANDPOSE_ROOT=str(root))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "resume=" in proc.stderr
    assert (root / "outputs" / "train" / "runs").is_dir(), "Hydra made a run folder for the command"
    assert not list((root / "outputs" / "train" / "runs").iterdir()), "... and it is gone after the refusal"
