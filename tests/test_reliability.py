"""Faults the training entry point must survive: failed writes, no logger, a model that stops learning."""

from __future__ import annotations

import json
import os

import pytest
import torch

from handpose.callbacks import AtomicCheckpointIO
from handpose.runs import write_summary
from handpose.train import run
from handpose.utils.io import atomic_write_json
from tests.helpers import compose_train


def _fail_fsync(*_args, **_kwargs):
    raise OSError(28, "No space left on device")


def test_failed_checkpoint_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoints" / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"state_dict": {"w": torch.ones(3)}, "epoch": 1}, path)
    before = path.read_bytes()
    monkeypatch.setattr(os, "fsync", _fail_fsync)  # the disk fills up after part of the new file is written
    with pytest.raises(OSError, match="No space left"):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(3000)}, "epoch": 2}, path)
    assert path.read_bytes() == before
    assert torch.load(path, weights_only=True)["epoch"] == 1
    assert [p.name for p in path.parent.iterdir()] == ["last.ckpt"], "no temporary file is left behind"


def test_failed_summary_write_keeps_the_previous_summary(tmp_path, monkeypatch):
    write_summary(tmp_path, {"status": "running", "stages": [{"stage": "prior"}]})
    before = (tmp_path / "summary.json").read_text()
    with pytest.raises(TypeError):  # not serialisable: nothing is touched
        atomic_write_json(tmp_path / "summary.json", {"status": object()})
    monkeypatch.setattr(os, "fsync", _fail_fsync)
    with pytest.raises(OSError):
        write_summary(tmp_path, {"status": "completed", "stages": []})
    assert (tmp_path / "summary.json").read_text() == before
    assert json.loads(before)["status"] == "running"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_logger_none_trains(tmp_path, cache_dir):
    summary = run(compose_train(["+experiment=smoke", "logger=none", "stages=[prior]"], output_dir=str(tmp_path),
                                cache_dir=cache_dir))  # fmt: skip
    assert summary["status"] == "completed" and summary["stages"][0]["test_epe"] > 0
    assert not (tmp_path / "prior" / "csv").exists()


def test_training_learns(tmp_path, cache_dir):
    """Stage I fits 64 fixed renders (no augmentation) far better than always predicting their mean pose.

    Measured: 42.5 mm vs 71.7 mm (0.59x) after 15 epochs; a model that stopped learning stays near 1x.
    """
    overrides = ["+experiment=smoke", "stages=[prior]", "data.num_samples.train=64", "data.test_split=train",
                 "data.val_split=null", "data.augment.enabled=false", "stage.prior.trainer.max_epochs=15"]  # fmt: skip
    summary = run(compose_train(overrides, output_dir=str(tmp_path), cache_dir=cache_dir))
    epe, baseline = summary["stages"][0]["test_epe"], summary["mean_pose_baseline_test_epe"]
    assert epe < 0.75 * baseline, (epe, baseline)
