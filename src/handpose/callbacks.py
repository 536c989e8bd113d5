"""Callbacks and plug-ins every training stage gets from :mod:`handpose.train` (not configurable: they make a run
resumable and readable).

- :class:`RNGState` — Python, NumPy and torch (CPU and CUDA) generator states saved in every checkpoint and put back
  when a stage resumes, so a resumed epoch draws what the uninterrupted one drew;
- :class:`AtomicCheckpointIO` — checkpoints written to a temporary file in the same folder and renamed over the
  target, so a crash mid-write leaves the previous checkpoint intact;
- :class:`EpochLine` — one line per epoch (stage, epoch, train loss, validation EPE, time) in the console and in
  ``train.log``;
- :class:`CSVLogger` — Lightning's CSV logger with ``metrics.csv`` rewritten atomically when its columns change, so
  a killed run keeps its metric history (``logger=csv`` and the default select it).
"""

from __future__ import annotations

import logging
import random
import time
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.fabric.loggers.logger import rank_zero_experiment
from lightning.pytorch.loggers import CSVLogger as _LightningCSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter as _CSVExperimentWriter
from lightning.pytorch.plugins.io import TorchCheckpointIO

from handpose.utils.io import atomic_open, atomic_save

log = logging.getLogger("handpose.train")


class RNGState(L.Callback):
    """Saves the global generators' states with each checkpoint; a fit resumed from it restores them when training
    starts (after Lightning has restored the model, optimisers and loops, right before the next epoch's batches).

    The training order and augmentation do not depend on these states (:mod:`handpose.data.sampler`); whatever else
    draws from the global generators during training (dropout, the critic's sampling) does.
    """

    def __init__(self) -> None:
        self._pending: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, Any]:
        # plain lists and tensors only: checkpoints load with torch.load(weights_only=True)
        name, keys, pos, has_gauss, cached = np.random.get_state()
        state: dict[str, Any] = {
            "python": random.getstate(),
            "numpy": [str(name), torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)],
            "torch": torch.get_rng_state(),
        }
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            state["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pending = state_dict

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._pending is None:
            return
        state, self._pending = self._pending, None
        random.setstate(_python_state(state["python"]))
        np.random.set_state(_numpy_state(state["numpy"]))
        torch.set_rng_state(torch.as_tensor(state["torch"], dtype=torch.uint8))
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([torch.as_tensor(s, dtype=torch.uint8) for s in state["cuda"]])


def _python_state(state: Any) -> tuple:
    # torch.load(weights_only=True) returns tuples as lists
    version, internal, gauss = state
    return (int(version), tuple(int(x) for x in internal), gauss)


def _numpy_state(state: Any) -> tuple:
    name, keys, pos, has_gauss, cached = state
    keys = keys.numpy() if isinstance(keys, torch.Tensor) else np.asarray(keys)
    return (str(name), keys.astype(np.uint32), int(pos), int(has_gauss), float(cached))


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` into a temporary file beside the target, then ``os.replace`` (:mod:`handpose.utils.io`).

    Lightning's own writer stages the file in the system's temporary folder and moves it, which degrades to a
    non-atomic copy when that folder is on another file system; here the rename never leaves the folder.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO.save_checkpoint takes no storage_options")
        atomic_save(path, lambda fh: torch.save(checkpoint, fh))


class EpochLine(L.Callback):
    """Logs ``stage <name> epoch <e>/<E>: train loss <l>  val EPE <v> mm  <s> s`` after every training epoch."""

    def __init__(self, stage: str) -> None:
        self.stage = stage
        self._start = time.time()
        self._losses: list[float] = []

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start, self._losses = time.time(), []

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:  # fmt: skip
        loss = trainer.callback_metrics.get("train/loss_step", trainer.callback_metrics.get("train/loss"))
        if loss is not None:
            self._losses.append(float(loss))

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        total = trainer.max_epochs if trainer.max_epochs and trainer.max_epochs > 0 else None
        epoch = f"{trainer.current_epoch + 1}/{total}" if total else f"{trainer.current_epoch + 1}"
        loss = f"{np.mean(self._losses):.3f}" if self._losses else "-"
        val = trainer.callback_metrics.get("val/epe")
        val_text = f"{float(val):.2f}" if val is not None and trainer.num_val_batches else "-"
        log.info("stage %s epoch %s: train loss %s  val EPE %s  %.1f s", self.stage, epoch, loss, val_text,
                 time.time() - self._start)  # fmt: skip


class _AtomicMetricsWriter(_CSVExperimentWriter):
    """Lightning's CSV writer, except that a header change rewrites ``metrics.csv`` to a temporary file in the same
    folder and renames it over the old one: Lightning truncates the file and writes it again, so a kill in between
    left a stage's metric history empty (found by the resume test, at the end of a first epoch, where the epoch's
    aggregated metrics add columns). A save that fails keeps the columns it did not write pending."""

    def save(self) -> None:
        keys = list(self.metrics_keys)
        try:
            super().save()
        except BaseException:
            self.metrics_keys = keys  # a failed save did not write the new columns: the next one must rewrite
            raise

    def _rewrite_with_new_header(self, fieldnames: list[str]) -> None:
        import csv

        from lightning.fabric.utilities.cloud_io import _is_local_file_protocol

        if not _is_local_file_protocol(self.metrics_file_path):
            return super()._rewrite_with_new_header(fieldnames)
        with open(self.metrics_file_path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        with atomic_open(self.metrics_file_path, "w") as fh:  # os.fdopen: no newline translation on POSIX
            writer = csv.DictWriter(fh, fieldnames=fieldnames)
            writer.writeheader()
            writer.writerows(rows)


class CSVLogger(_LightningCSVLogger):
    """:class:`lightning.pytorch.loggers.CSVLogger` whose ``metrics.csv`` is never left truncated by a kill
    (:class:`_AtomicMetricsWriter`); ``conf/logger/csv.yaml`` selects it."""

    @property
    @rank_zero_experiment
    def experiment(self) -> _CSVExperimentWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _AtomicMetricsWriter(log_dir=self.log_dir)
        return self._experiment
