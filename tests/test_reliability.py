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


@pytest.mark.parametrize("ours", [False, True], ids=["lightning", "handpose"])
def test_metrics_history_survives_a_kill_during_the_header_rewrite(tmp_path, monkeypatch, ours):
    """Lightning's CSV writer rewrites metrics.csv in place when new columns appear (the end of a first epoch); a
    write that dies there (a kill, a full disk) leaves Lightning's file truncated and ours as it was."""
    import csv as csv_module

    from lightning.pytorch.loggers import CSVLogger as LightningCSVLogger

    from handpose.callbacks import CSVLogger

    logger = (CSVLogger if ours else LightningCSVLogger)(save_dir=str(tmp_path), name="csv", version=0)
    for step in range(3):
        logger.log_metrics({"epoch": 0, "train/loss_step": 10.0 - step}, step=step)
    logger.save()
    path = tmp_path / "csv" / "version_0" / "metrics.csv"
    before = path.read_text()
    assert before.count("\n") == 4  # header + 3 rows

    def dies(self, rows):
        raise OSError("killed mid-write")

    monkeypatch.setattr(csv_module.DictWriter, "writerows", dies)
    logger.log_metrics({"epoch": 0, "val/epe": 50.0}, step=2)  # a new column: the header is rewritten
    with pytest.raises(OSError, match="killed mid-write"):
        logger.save()
    if ours:
        assert path.read_text() == before
        assert not [p.name for p in path.parent.iterdir() if p.name != "metrics.csv"]  # no temporary file left
    else:
        assert path.read_text().count("\n") <= 1  # the defect the handpose logger removes: the rows are gone
    monkeypatch.undo()
    logger.save()
    if ours:
        rows = list(csv_module.DictReader(path.open(newline="")))
        assert [r["step"] for r in rows] == ["0", "1", "2", "2"] and rows[-1]["val/epe"] == "50.0"


def test_a_refused_command_removes_only_a_run_folder_it_left_empty(tmp_path):
    from omegaconf import OmegaConf

    from handpose.train import _drop_unused_run_dir

    def folder(name: str, files: dict[str, str]):
        run_dir = tmp_path / name
        (run_dir / ".hydra").mkdir(parents=True)
        (run_dir / ".hydra" / "config.yaml").write_text("seed: 42\n")
        for file, text in files.items():
            (run_dir / file).write_text(text)
        _drop_unused_run_dir(OmegaConf.create({"paths": {"output_dir": str(run_dir)}}))
        return run_dir

    assert not folder("refused", {"train.log": ""}).exists()  # what Hydra made for a refused command
    assert folder("logged", {"train.log": "[INFO] stage prior epoch 1/14\n"}).is_dir()
    kept = folder("run", {"train.log": "", "summary.json": "{}"})
    assert (kept / "summary.json").is_file() and (kept / ".hydra" / "config.yaml").is_file()
    _drop_unused_run_dir(OmegaConf.create({"paths": {"output_dir": str(tmp_path / "absent")}}))  # no folder: no error
    named = tmp_path / "named"  # a run killed before it logged anything, named by resume=: the user's, kept
    (named / ".hydra").mkdir(parents=True)
    _drop_unused_run_dir(OmegaConf.create({"paths": {"output_dir": str(named)}, "resume": str(named)}))
    assert named.is_dir()
