"""Training end to end: the smoke experiment through `run`, and the real command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.helpers import compose_train


def test_smoke_pipeline_trains_tests_and_checkpoints(tmp_path, cache_dir):
    from handpose.stages import PriorStage
    from handpose.train import run

    cfg = compose_train(["+experiment=smoke"], output_dir=str(tmp_path), cache_dir=cache_dir)
    summary = run(cfg)
    assert [r["stage"] for r in summary["stages"]] == ["prior", "generator", "adversarial"]
    for r in summary["stages"]:  # each stage is tested and writes what evaluation needs
        assert Path(r["checkpoint"]).is_file() and r["test_epe"] > 0
        assert (tmp_path / r["stage"] / "eval.yaml").is_file()
    row = summary["stages"][0]
    best, last = Path(row["checkpoint"]), tmp_path / "prior" / "checkpoints" / "last.ckpt"
    assert best.name == "best.ckpt" and best.is_file() and not last.exists()  # keep_checkpoints=selected
    # checkpoints hold primitives only: they load with weights_only=True, and the module rebuilds from them
    ckpt = torch.load(best, map_location="cpu", weights_only=True)
    assert ckpt["hyper_parameters"]["backbone"] == "resnet18"
    module = PriorStage.load_from_checkpoint(best, map_location="cpu", weights_only=True)
    assert module.hparams.image_size == 64
    results = json.loads((tmp_path / "prior" / "test_results.json").read_text())
    for protocol in ("root_relative", "root_scale", "procrustes"):
        assert results[protocol]["epe_mean"] > 0
    # Procrustes removes rotation and scale, so it can only lower the error
    assert results["procrustes"]["epe_mean"] <= results["root_relative"]["epe_mean"] + 1e-6
    assert summary["mean_pose_baseline_test_epe"] > 0
    assert (tmp_path / "summary.json").is_file()


def test_init_from_copies_stage_weights(tmp_path, cache_dir):
    from handpose.stages import PriorStage
    from handpose.train import run

    first = run(compose_train(["+experiment=smoke", "test=false", "stages=[prior]"], output_dir=str(tmp_path), cache_dir=cache_dir))
    ckpt = first["stages"][0]["checkpoint"]
    saved = torch.load(ckpt, weights_only=True)
    fresh = PriorStage(**saved["hyper_parameters"])
    differs = [k for k, v in fresh.state_dict().items() if v.is_floating_point() and not torch.equal(v, saved["state_dict"][k])]
    assert differs  # a fresh module is randomly initialised...
    fresh.load_weights_from(ckpt)
    for key, value in fresh.state_dict().items():  # ...and equals the checkpoint after init_from
        torch.testing.assert_close(value, saved["state_dict"][key], msg=key)


def test_a_named_profiler_writes_its_reports_into_the_stage_folder(tmp_path, cache_dir):
    from handpose.train import run

    run(compose_train(["+experiment=smoke", "stages=[prior]", "stage.prior.max_batches=2", "logger=none", "trainer.profiler=simple"],
                      output_dir=str(tmp_path), cache_dir=cache_dir))  # fmt: skip
    fit, test = (tmp_path / "prior" / f"{action}-profile.txt" for action in ("fit", "test"))
    assert fit.is_file() and test.is_file()
    report = fit.read_text()
    for action in ("run_training_batch", "SingleDeviceStrategy.backward", "train_dataloader_next", "PriorStage.optimizer_step"):
        assert action in report, action
    assert "test_step" in test.read_text()


@pytest.mark.slow
def test_command_line_smoke(tmp_path, cache_dir):
    env = {**os.environ, "HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled"}
    proc = subprocess.run(
        [sys.executable, "-m", "handpose.train", "+experiment=smoke", f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "mean pose" in proc.stdout and "adversarial" in proc.stdout
    for stage in ("prior", "generator", "adversarial"):
        assert (tmp_path / stage / "checkpoints" / "best.ckpt").is_file()
    assert (tmp_path / ".hydra" / "config.yaml").is_file()


@pytest.mark.slow
def test_command_line_rejects_unknown_key(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "handpose.train", "data.batchsize=3", f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode != 0
    assert "batchsize" in proc.stderr and "Traceback" not in proc.stderr


def test_adversarial_budget_in_batches(tmp_path, cache_dir):
    """`max_batches` counts batches although Lightning's global_step counts n_critic + 1 optimiser steps per batch."""
    from handpose.train import run

    cfg = compose_train(["+experiment=smoke", "stages=[adversarial]", "stage.adversarial.max_batches=2",
                         "stage.adversarial.module.n_critic=2", "test=false"], output_dir=str(tmp_path), cache_dir=cache_dir)  # fmt: skip
    run(cfg)
    ckpt = torch.load(tmp_path / "adversarial" / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["critic_schedule"]["generator_steps"] == 2 and ckpt["critic_schedule"]["critic_steps"] == 4
    assert ckpt["global_step"] == 6
