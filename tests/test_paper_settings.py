"""Experiments that claim He & Hu's settings: official MANO (stopping early without it), the paper's training rules,
and ``stage.<name>.select``."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from handpose.utils.config import CONFIG_DIR, HandModelConfigError, check_hand_model
from tests.helpers import compose_train

PAPER_EXPERIMENTS = sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("paper_*.yaml"))
PAPER_STAGES = ("prior", "generator", "adversarial")
PAPER_LR = {"prior": 1e-3, "generator": 1e-4, "adversarial": 1e-4}


def test_there_is_a_paper_experiment():
    assert "paper_resnet50" in PAPER_EXPERIMENTS


@pytest.mark.parametrize("experiment", PAPER_EXPERIMENTS)
def test_paper_experiments_use_official_mano_and_the_paper_training_rules(experiment, tmp_path):
    cfg = compose_train([f"+experiment={experiment}"], output_dir=str(tmp_path))
    assert cfg.hand_model.source == "mano"
    assert cfg.model.deformation_options.feature_reduce is None  # F itself at every node (Eq. 5)
    assert cfg.model.rotation == "6d"  # the regressor outputs MANO's global rotation itself
    for name in PAPER_STAGES:
        stage = cfg.stage[name]
        assert stage.module.rotation == "6d", name
        assert stage.module.scheduler == "none", name
        assert stage.module.lr == pytest.approx(PAPER_LR[name]), name
        assert stage.select == "last", name
    assert cfg.stage.adversarial.module.critic_lr == pytest.approx(1e-4)


@pytest.mark.parametrize("experiment", PAPER_EXPERIMENTS)
def test_paper_experiment_without_mano_path_stops_with_one_clear_message(experiment, tmp_path):
    cfg = compose_train([f"+experiment={experiment}"], output_dir=str(tmp_path))
    with pytest.raises(HandModelConfigError) as e:
        check_hand_model(cfg)
    msg = str(e.value)
    assert "hand_model.path" in msg and "https://mano.is.tue.mpg.de" in msg
    assert "licence forbids redistribution" in msg
    assert "python -m handpose.train" in msg and "hand_model.path=/" in msg  # an example command
    assert "Missing mandatory value" not in msg and "???" not in msg


def test_run_stops_before_anything_is_built(tmp_path, monkeypatch):
    import handpose.train as train

    def forbidden(*args, **kwargs):
        raise AssertionError("run() built something before checking the hand model")

    monkeypatch.setattr(train.hydra.utils, "instantiate", forbidden)
    monkeypatch.setattr(train.L, "seed_everything", forbidden)
    out = tmp_path / "run"
    cfg = compose_train(["+experiment=paper_resnet50", "data=stb", "data.root=/nonexistent/STB"], output_dir=str(out))
    with pytest.raises(HandModelConfigError, match="hand_model.path"):
        train.run(cfg)
    assert not out.exists()  # no run folder either


@pytest.mark.slow
def test_command_line_without_mano_path_prints_the_message_not_a_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "handpose.train", "+experiment=paper_resnet50", f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "WANDB_MODE": "disabled"},
    )  # fmt: skip
    assert proc.returncode != 0
    assert "hand_model.path" in proc.stderr and "https://mano.is.tue.mpg.de" in proc.stderr
    assert "Traceback" not in proc.stderr and "Missing mandatory value" not in proc.stderr


def test_mano_path_that_does_not_exist_is_named(tmp_path):
    missing = tmp_path / "nope.pkl"
    cfg = compose_train(["+experiment=paper_resnet50", f"hand_model.path={missing}"], output_dir=str(tmp_path))
    with pytest.raises(HandModelConfigError, match="nope.pkl.*does not exist"):
        check_hand_model(cfg)


def test_embedded_default_needs_no_check(tmp_path):
    check_hand_model(compose_train([], output_dir=str(tmp_path)))


@pytest.mark.parametrize("experiment", PAPER_EXPERIMENTS)
def test_paper_experiment_builds_with_a_mano_format_file(experiment, mano_file, tmp_path):
    import hydra
    import torch

    from handpose.models.deformation import DeformationGCN

    cfg = compose_train([f"+experiment={experiment}", f"hand_model.path={mano_file}"], output_dir=str(tmp_path))
    check_hand_model(cfg)  # passes
    for name in PAPER_STAGES:
        module = hydra.utils.instantiate(cfg.stage[name].module, _convert_="all")
        assert module.prior.hand_model.description.startswith("mano hand model (778 vertices)")
        assert module.hparams.hand_model["path"] == mano_file
        assert module.prior.regressor.readout is None  # no joint read-out: the paper's regressor
        if name != "prior":
            assert isinstance(module.deform, DeformationGCN)
            assert isinstance(module.deform.feature_reduce, torch.nn.Identity)  # no 2048 → 64 projection


def test_select_last_tests_and_hands_on_the_last_epoch_model(tmp_path, cache_dir, monkeypatch):
    import json

    import lightning as L
    import torch

    from handpose.stages.base import HandPoseStage
    from handpose.train import run

    loaded: list[str] = []
    original = HandPoseStage.load_weights_from

    def record(self, path):
        loaded.append(str(path))
        return original(self, path)

    monkeypatch.setattr(HandPoseStage, "load_weights_from", record)
    tested: list[str] = []
    original_test = L.Trainer.test

    def record_test(self, *args, ckpt_path=None, **kwargs):
        tested.append(str(ckpt_path))
        return original_test(self, *args, ckpt_path=ckpt_path, **kwargs)

    monkeypatch.setattr(L.Trainer, "test", record_test)
    cfg = compose_train(["+experiment=smoke", "stages=[prior,generator]", "stage.prior.select=last",
                         "stage.generator.select=last", "report_mean_pose_baseline=false"],
                        output_dir=str(tmp_path), cache_dir=cache_dir)  # fmt: skip
    summary = run(cfg)
    prior_last = tmp_path / "prior" / "checkpoints" / "last.ckpt"
    for row in summary["stages"]:
        assert row["select"] == "last"
        assert row["checkpoint"] == str(tmp_path / row["stage"] / "checkpoints" / "last.ckpt")
        assert not (tmp_path / row["stage"] / "checkpoints" / "best.ckpt").exists()  # not used: not kept
        assert (tmp_path / row["stage"] / "test_results.json").is_file()
        assert str(row["checkpoint"]) in (tmp_path / row["stage"] / "eval.yaml").read_text()
    assert tested == [str(tmp_path / s / "checkpoints" / "last.ckpt") for s in ("prior", "generator")]
    assert loaded == [str(prior_last)]  # stage II started from stage I's last-epoch model
    # the weights after the final step: every batch of every epoch
    steps = -(-cfg.data.num_samples.train // cfg.data.batch_size) * cfg.stage.prior.trainer.max_epochs
    assert torch.load(prior_last, weights_only=True)["global_step"] == steps
    assert json.loads((tmp_path / "summary.json").read_text())["stages"][0]["checkpoint"].endswith("last.ckpt")


def test_unknown_select_is_rejected_before_anything_runs(tmp_path):
    from handpose.train import run

    cfg = compose_train(["+experiment=smoke", "stage.prior.select=latest"], output_dir=str(tmp_path / "run"))
    with pytest.raises(ValueError, match="select"):
        run(cfg)
    assert not (tmp_path / "run").exists()
