"""One ``LightningDataModule`` for every dataset (and mixes of them), configured with primitives only."""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import ConcatDataset, DataLoader, Dataset, DistributedSampler

from handpose.data.image_io import load_image
from handpose.data.record import DatasetError, HandRecord
from handpose.data.registry import read_records
from handpose.data.sample import AugmentConfig, SampleBuilder
from handpose.data.sampler import EpochSeededSampler, SeededSamples

log = logging.getLogger(__name__)


class UnpaddedDistributedSampler(DistributedSampler):
    """Evaluation shards without the padding of ``DistributedSampler``: rank r gets samples r, r + W, r + 2W, ...

    ``DistributedSampler`` repeats samples so every rank has the same count, which makes metrics summed over ranks
    count some samples twice. Lightning keeps a sampler that is already a ``DistributedSampler``.
    """

    def __init__(self, dataset: Dataset) -> None:
        super().__init__(dataset, shuffle=False, drop_last=False)

    def __iter__(self):
        return iter(range(self.rank, len(self.dataset), self.num_replicas))

    def __len__(self) -> int:
        return len(range(self.rank, len(self.dataset), self.num_replicas))


class HandDataset(Dataset):
    """Records + the shared sample builder. Indexed directly (evaluation) it builds un-augmented samples in a fixed
    way; the training loader reads it through :class:`~handpose.data.sampler.SeededSamples`, which gives every
    sample its augmentation generator from ``(seed, epoch, index)``."""

    def __init__(self, records: list[HandRecord], builder: SampleBuilder, augment: bool) -> None:
        self.records, self.builder, self.augment = records, builder, augment

    def __len__(self) -> int:
        return len(self.records)

    def sample(self, index: int, rng: np.random.Generator | None) -> dict[str, Any]:
        """Sample ``index`` built with ``rng`` (used only when this dataset augments)."""
        record = self.records[index]
        image = load_image(record.image_path)
        sample = self.builder(record, image, rng if self.augment else None)
        sample["index"] = index
        return sample

    def __getitem__(self, index: int) -> dict[str, Any]:
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item())) if self.augment else None
        return self.sample(index, rng)


class HandDataModule(L.LightningDataModule):
    """Serves ``train``/``val``/``test``/``predict`` loaders for one dataset, optionally mixed with others for training.

    Args:
        name: dataset name (``synthetic``, ``stb``, ``rhd``, ``mpii_nzsl``, ``dexter_object``, ``egodexter``).
        root: the dataset folder.
        reader_options: keyword options for the reader (e.g. ``{"camera": "sk_color"}``; synthetic: renderer settings).
        split_reader_options: per-split options merged over ``reader_options`` (``{"test": {"hands": "dominant"}}``).
        train_split, val_split, test_split: split names; ``None`` disables that stage's loader.
        mix: extra training sets, each ``{"name": ..., "root": ..., "split": "train", "reader_options": {...}}``.
        image_size: crop side in pixels fed to the network.
        scale_factor: crop side / tight 2D-joint box side.
        augment: :class:`~handpose.data.sample.AugmentConfig` fields for the training set.
        protocol: the dataset's standard evaluation protocol (read by the stages for the headline number);
            ``eval_protocols``, ``thresholds``, ``thresholds_2d``: what the stages report at test time. The data module
            only carries them, so that one data config says how its dataset is evaluated.
        eval_count: which annotated joints the evaluation counts: ``"annotated"`` (all) or ``"visible"`` (only the
            visible ones, RHD's standard protocol); the annotated joints always drive the alignment.
        num_samples: for ``synthetic``: ``{"train": N, "val": N, "test": N}``.
        seed: fixes the training order and augmentation per epoch (:mod:`handpose.data.sampler`); ``None`` takes
            torch's initial seed (the run's ``seed`` after ``seed_everything``).
    """

    def __init__(
        self,
        name: str = "synthetic",
        root: str = ".cache/synthetic",
        reader_options: dict[str, Any] | None = None,
        split_reader_options: dict[str, dict[str, Any]] | None = None,
        train_split: str | None = "train",
        val_split: str | None = "val",
        test_split: str | None = "test",
        mix: list[dict[str, Any]] | None = None,
        num_samples: dict[str, int] | None = None,
        image_size: int = 128,
        scale_factor: float = 2.2,
        augment: dict[str, Any] | None = None,
        batch_size: int = 32,
        eval_batch_size: int | None = None,
        num_workers: int = 2,
        protocol: str = "root_relative",
        eval_protocols: list[str] | None = None,
        thresholds: list[float] | str | None = None,
        thresholds_2d: list[float] | str | None = None,
        pin_memory: bool = False,
        eval_count: str = "annotated",
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if eval_count not in ("annotated", "visible"):
            raise ValueError(f"data.eval_count must be 'annotated' or 'visible', got {eval_count!r}")
        self.save_hyperparameters()
        self.datasets: dict[str, Dataset] = {}

    # -- reading -------------------------------------------------------------------------------------------------
    def _read(self, name: str, root: str, split: str, options: dict[str, Any]) -> list[HandRecord]:
        if name == "synthetic" and self.hparams.num_samples and split in self.hparams.num_samples:
            options = {"num_samples": int(self.hparams.num_samples[split]), **options}
        records = read_records(name, root, split, **options)
        if not records:
            raise DatasetError(f"dataset {name!r} at {root!r}: split {split!r} is empty")
        return records

    def _main_records(self, split: str) -> list[HandRecord]:
        """The configured dataset's ``split``, with its per-split reader options merged in."""
        hp = self.hparams
        options = {**(hp.reader_options or {}), **(hp.split_reader_options or {}).get(split, {})}
        return self._read(hp.name, hp.root, split, options)

    def _mix_records(self, extra: dict[str, Any]) -> list[HandRecord]:
        """One extra training set of ``mix``: ``{"name", "root", "split" (default train), "reader_options"}``."""
        missing = [k for k in ("name", "root") if k not in extra]
        if missing:
            raise DatasetError(f"data.mix entry {extra} lacks {missing}; expected {{name: ..., root: ..., split: train}}")
        return self._read(extra["name"], extra["root"], extra.get("split", "train"), dict(extra.get("reader_options") or {}))

    def prepare_data(self) -> None:
        # Rank 0 only: render the synthetic cache once so DDP ranks never write it concurrently.
        if self.hparams.name == "synthetic":
            for split in self._splits():
                self._main_records(split)
        for extra in self.hparams.mix or []:
            if extra.get("name") == "synthetic":
                self._mix_records(extra)

    def _splits(self) -> list[str]:
        hp = self.hparams
        return [s for s in (hp.train_split, hp.val_split, hp.test_split) if s]

    def _builder(self, augment: bool) -> SampleBuilder:
        cfg = AugmentConfig(**(self.hparams.augment or {})) if augment else AugmentConfig(enabled=False)
        return SampleBuilder(image_size=self.hparams.image_size, scale_factor=self.hparams.scale_factor, augment=cfg)

    def setup(self, stage: str | None = None) -> None:
        hp = self.hparams
        want = {
            "fit": [("train", hp.train_split), ("val", hp.val_split)],
            "validate": [("val", hp.val_split)],
            "test": [("test", hp.test_split)],
            "predict": [("test", hp.test_split)],
        }.get(stage or "fit", [])
        if stage is None:
            want = [("train", hp.train_split), ("val", hp.val_split), ("test", hp.test_split)]
        for role, split in want:
            if not split or role in self.datasets:
                continue
            records = self._main_records(split)
            dataset: Dataset = HandDataset(records, self._builder(augment=role == "train"), augment=role == "train")
            if role == "train" and hp.mix:
                parts = [dataset]
                for extra in hp.mix:
                    parts.append(HandDataset(self._mix_records(extra), self._builder(augment=True), augment=True))
                dataset = ConcatDataset(parts)
            self.datasets[role] = dataset
            log.info("%s: %s/%s → %d samples", role, hp.name, split, len(dataset))

    # -- loaders -------------------------------------------------------------------------------------------------
    def _loader(self, role: str, shuffle: bool) -> DataLoader:
        if role not in self.datasets:
            raise DatasetError(f"no {role} data: the {role} split of data.name={self.hparams.name!r} is disabled")
        hp = self.hparams
        batch = hp.batch_size if role == "train" else (hp.eval_batch_size or hp.batch_size)
        distributed = dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
        dataset = self.datasets[role]
        sampler: Any = UnpaddedDistributedSampler(dataset) if distributed and role != "train" else None
        if role == "train":
            # order and augmentation from (seed, epoch, index): an exactly resumable epoch (handpose.data.sampler)
            seed = int(hp.seed) if hp.seed is not None else torch.initial_seed()
            dataset, sampler = SeededSamples(dataset, seed), EpochSeededSampler(len(dataset), seed, shuffle=shuffle)
        return DataLoader(
            dataset,
            batch_size=batch,
            sampler=sampler,
            num_workers=hp.num_workers,
            persistent_workers=hp.num_workers > 0,
            pin_memory=hp.pin_memory,
            drop_last=role == "train" and len(dataset) > batch,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
