"""One ``LightningDataModule`` for every dataset (and mixes of them), configured with primitives only."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import ConcatDataset, DataLoader, Dataset, DistributedSampler

from handpose.data.image_io import DecodedImages
from handpose.data.record import DatasetError, HandRecord
from handpose.data.registry import read_records
from handpose.data.sample import AugmentConfig, SampleBatch, SampleBuilder, collate_samples
from handpose.data.sampler import EpochSeededSampler, SeededSamples
from handpose.data.synthetic import shared_render_pool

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
    sample its augmentation generator from ``(seed, epoch, index)``. ``image_cache_bytes`` > 0 keeps the decoded
    images in memory when they all fit (:class:`~handpose.data.image_io.DecodedImages`)."""

    def __init__(
        self, records: list[HandRecord], builder: SampleBuilder, augment: bool, image_cache_bytes: int = 0
    ) -> None:
        self.records, self.builder, self.augment = records, builder, augment
        self.load_image = DecodedImages([r.image_path for r in records], image_cache_bytes)

    def __len__(self) -> int:
        return len(self.records)

    def batch(self, indices: list[int], rngs: list[np.random.Generator | None]) -> dict[str, Any]:
        """The collated batch of samples ``indices``, each built with its generator (used only when this dataset
        augments): :meth:`~handpose.data.sample.SampleBuilder.batch`, with an ``index`` tensor; the same samples
        bit for bit as one at a time."""
        records = [self.records[i] for i in indices]
        images = [self.load_image(r.image_path) for r in records]
        out = self.builder.batch(records, images, rngs if self.augment else [None] * len(records))
        out["index"] = torch.tensor(indices, dtype=torch.int64)
        return out

    def samples(self, indices: list[int], rngs: list[np.random.Generator | None]) -> SampleBatch:
        """Samples ``indices`` as a sequence (:class:`~handpose.data.sample.SampleBatch` of :meth:`batch`)."""
        return SampleBatch(self.batch(list(indices), list(rngs)))

    def sample(self, index: int, rng: np.random.Generator | None) -> dict[str, Any]:
        """Sample ``index`` built with ``rng`` (used only when this dataset augments)."""
        return self.samples([index], [rng])[0]

    def _fresh_rng(self) -> np.random.Generator | None:
        return np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item())) if self.augment else None

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.sample(index, self._fresh_rng())

    def __getitems__(self, indices: list[int]) -> SampleBatch:
        """The DataLoader's batched fetch: as ``[self[i] for i in indices]``, built as one batch
        (:func:`~handpose.data.sample.collate_samples` hands it on as it is)."""
        return self.samples(list(indices), [self._fresh_rng() for _ in indices])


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
        image_cache_mb: keep a split's decoded images in memory when they all fit in this many MiB, per loader
            process (:class:`~handpose.data.image_io.DecodedImages`), decoded in ``setup`` (one thread per usable
            core, before the first step; loader workers forked afterwards share them); 0 reads every image from disk
            every time.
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
        image_cache_mb: float = 0,
    ) -> None:
        super().__init__()
        if image_cache_mb < 0:
            raise ValueError(f"data.image_cache_mb must be >= 0 (MiB; 0 turns the cache off), got {image_cache_mb!r}")
        if eval_count not in ("annotated", "visible"):
            raise ValueError(f"data.eval_count must be 'annotated' or 'visible', got {eval_count!r}")
        self.save_hyperparameters()
        self.datasets: dict[str, Dataset] = {}

    # -- reading -------------------------------------------------------------------------------------------------
    def _read(
        self, name: str, root: str, split: str, options: dict[str, Any], split_key: str = "the split key"
    ) -> list[HandRecord]:
        """``read_records`` plus the data module's own settings; ``split_key`` is the config key that chose ``split``
        (named when the split comes back empty)."""
        if name == "synthetic" and self.hparams.num_samples and split in self.hparams.num_samples:
            options = {"num_samples": int(self.hparams.num_samples[split]), **options}
        records = read_records(name, root, split, **options)
        if not records:
            raise DatasetError(_empty_split_message(name, root, split, options, split_key))
        return records

    def _main_records(self, split: str, split_key: str | None = None) -> list[HandRecord]:
        """The configured dataset's ``split``, with its per-split reader options merged in."""
        hp = self.hparams
        options = {**(hp.reader_options or {}), **(hp.split_reader_options or {}).get(split, {})}
        return self._read(hp.name, hp.root, split, options, split_key or f"the data.*_split key set to {split!r}")

    def _mix_records(self, extra: dict[str, Any], index: int | None = None) -> list[HandRecord]:
        """One extra training set of ``mix``: ``{"name", "root", "split" (default train), "reader_options"}``."""
        if index is None:
            index = next((i for i, e in enumerate(self.hparams.mix or []) if e is extra), None)
        where = "data.mix[?]" if index is None else f"data.mix[{index}]"
        if not isinstance(extra, Mapping):
            raise DatasetError(f"{where} is {extra!r}; expected {{name: ..., root: ..., split: train}}")
        missing = [k for k in ("name", "root") if k not in extra]
        if missing:
            raise DatasetError(f"{where} entry {extra} lacks {missing}; expected "
                               "{name: ..., root: ..., split: train}")
        try:
            return self._read(extra["name"], extra["root"], extra.get("split", "train"),
                              dict(extra.get("reader_options") or {}), f"{where}.split")  # fmt: skip
        except DatasetError as e:
            # The reader speaks of data.root / data.reader_options; for a mix entry those are the entry's own keys.
            raise DatasetError(
                f"{where} ({extra['name']} at {extra['root']!r}; for this extra training set read data.root as "
                f"{where}.root and data.reader_options as {where}.reader_options): {e}"
            ) from e

    def prepare_data(self) -> None:
        # Rank 0 only: render the synthetic cache once so DDP ranks never write it concurrently. The splits share one
        # pool of render processes (their start-up paid once, not per split).
        hp = self.hparams
        with shared_render_pool():
            if hp.name == "synthetic":
                for role in ("train", "val", "test"):
                    split = hp.get(f"{role}_split")
                    if split:
                        self._main_records(split, f"data.{role}_split")
            for i, extra in enumerate(hp.mix or []):
                if isinstance(extra, Mapping) and extra.get("name") == "synthetic":
                    self._mix_records(extra, i)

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
            records = self._main_records(split, f"data.{role}_split")
            cache = int(float(hp.image_cache_mb) * 2**20)
            train = role == "train"
            dataset: Dataset = HandDataset(records, self._builder(augment=train), augment=train, image_cache_bytes=cache)
            if train and hp.mix:
                parts = [dataset]
                for i, extra in enumerate(hp.mix):
                    parts.append(HandDataset(self._mix_records(extra, i), self._builder(augment=True), augment=True,
                                             image_cache_bytes=cache))  # fmt: skip
                dataset = ConcatDataset(parts)
            self.datasets[role] = dataset
            log.info("%s: %s/%s → %d samples", role, hp.name, split, len(dataset))
            if cache:
                self._preload(role, dataset)

    def _preload(self, role: str, dataset: Dataset) -> None:
        """Decode the split's images into their caches now, in one thread per usable core, where they fit
        (:meth:`~handpose.data.image_io.DecodedImages.preload`); ``data.image_cache_mb=0`` reads them in the steps."""
        from handpose.utils.hardware import usable_cores

        parts = dataset.datasets if isinstance(dataset, ConcatDataset) else [dataset]
        start = time.perf_counter()
        kept = [p.load_image.preload(threads=usable_cores()) for p in parts]
        caches = [p.load_image for p, k in zip(parts, kept) if k]
        if caches:
            log.info("%s: %d decoded images (%.0f MiB) kept in memory in %.1f s", role,
                     sum(len(c.images) for c in caches), sum(c.nbytes for c in caches) / 2**20,
                     time.perf_counter() - start)  # fmt: skip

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
            collate_fn=collate_samples,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader | list:
        # data.val_split=null: train without validation (the stage then hands on its last checkpoint)
        return self._loader("val", shuffle=False) if self.hparams.val_split else []

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)


#: Reader options that drop samples (so an empty split may come from them).
_FILTERING_OPTIONS = ("skip_missing_images", "min_valid_tips", "min_visible", "val_fraction", "label_prefix", "boxes")


def _empty_split_message(name: str, root: str, split: str, options: dict[str, Any], split_key: str) -> str:
    """Why a split can come back without records and what to change, naming the real config keys."""
    if name == "synthetic":
        from handpose.data.record import SPLITS as splits

        hint = (f"data.num_samples.{split} (here {options.get('num_samples')!r}) asks for no samples: set it to a "
                "positive number")  # fmt: skip
    else:
        from handpose.data.readers import READERS

        splits = READERS[name].SPLITS if name in READERS else ("test",)
        filters = {k: v for k, v in options.items() if k in _FILTERING_OPTIONS}
        hint = "every annotated sample was filtered out or the annotation files hold none"
        if filters:
            hint += (f"; the reader options {filters} (data.reader_options / data.split_reader_options.{split}) "
                     "drop samples: relax them")  # fmt: skip
        hint += "; `python -m handpose.data.inspect` shows what each split holds"
    return (
        f"dataset {name!r} at data.root={root!r}: split {split!r} (chosen by {split_key}) has no samples. {hint}. "
        f"This dataset has the splits {list(splits)}: set {split_key} to another one of them, or to null to skip "
        "that loader."
    )

