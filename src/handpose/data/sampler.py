"""Training order and augmentation randomness as a function of (seed, epoch, index) only.

A killed run resumed from its last checkpoint must see the same batches with the same augmentations as an
uninterrupted one. Torch's default ``RandomSampler`` draws its permutation from the global RNG and the augmentation
draws come from each data-loader worker's RNG, whose state lives in worker processes that a checkpoint cannot hold
(persistent workers carry it across epochs). Here the sampler, which lives in the main process, derives the epoch's
permutation from ``(seed, epoch)`` and hands every sample its own seed ``(seed, epoch, index)``; Lightning calls
:meth:`EpochSeededSampler.set_epoch` with the epoch it restores, so order and augmentation follow from the epoch
alone, whatever the number of workers.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset, Sampler

from handpose.data.sample import SampleBatch


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of sample ``index`` in ``epoch`` of a run seeded ``seed``."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index)])


class EpochSeededSampler(Sampler[tuple[int, int]]):
    """Yields ``(index, epoch)`` in a permutation fixed by ``(seed, epoch)``.

    Lightning calls :meth:`set_epoch` before every training epoch (and with the restored epoch on resume). Without a
    ``set_epoch`` call (a plain PyTorch loop) every new iteration moves on to the next epoch.
    """

    def __init__(self, num_samples: int, seed: int, shuffle: bool = True) -> None:
        self.num_samples, self.seed, self.shuffle = int(num_samples), int(seed), shuffle
        self.epoch = 0
        self._epoch_given = False

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self._epoch_given = int(epoch), True

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = self.epoch
        if self.shuffle:
            g = torch.Generator().manual_seed((self.seed * 1_000_003 + epoch) & 0x7FFFFFFFFFFFFFFF)
            order = torch.randperm(self.num_samples, generator=g).tolist()
        else:
            order = list(range(self.num_samples))
        if not self._epoch_given:
            self.epoch += 1
        self._epoch_given = False
        return iter([(i, epoch) for i in order])


class SeededSamples(Dataset):
    """Wraps a :class:`~handpose.data.datamodule.HandDataset` (or a ``ConcatDataset`` of them) so it is indexed by the
    ``(index, epoch)`` keys of :class:`EpochSeededSampler`; each sample is built with :func:`sample_rng`."""

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset, self.seed = dataset, int(seed)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def _locate(self, index: int) -> tuple[Dataset, int]:
        """The dataset that holds ``index`` (a part of a ``ConcatDataset``) and the index inside it."""
        part, local = self.dataset, index
        if isinstance(part, ConcatDataset):
            k = bisect.bisect_right(part.cumulative_sizes, index)
            local = index - (part.cumulative_sizes[k - 1] if k else 0)
            part = part.datasets[k]
        return part, local

    def __getitem__(self, key: tuple[int, int] | int) -> dict[str, Any]:
        return self.__getitems__([key])[0]

    def __getitems__(self, keys: list[tuple[int, int] | int]) -> SampleBatch:
        """The DataLoader's batched fetch: each part's samples built as one batch, the parts' batches joined in the
        order of ``keys``; the same samples bit for bit as one key at a time."""
        groups: dict[int, tuple[Dataset, list[int], list[int], list[np.random.Generator]]] = {}
        indices = []
        for position, key in enumerate(keys):
            index, epoch = key if isinstance(key, (tuple, list)) else (int(key), 0)
            part, local = self._locate(int(index))
            group = groups.setdefault(id(part), (part, [], [], []))
            group[1].append(position)
            group[2].append(local)
            group[3].append(sample_rng(self.seed, epoch, index))
            indices.append(int(index))
        batches = [(positions, part.batch(locals_, rngs)) for part, positions, locals_, rngs in groups.values()]
        out = batches[0][1] if len(batches) == 1 else _joined(batches, len(keys))
        out["index"] = torch.tensor(indices, dtype=torch.int64)
        return SampleBatch(out)


def _joined(batches: list[tuple[list[int], dict[str, Any]]], n: int) -> dict[str, Any]:
    """One batch of ``n`` samples from the parts' batches, each sample at its position (the batches' keys agree:
    one builder's fields)."""
    order = torch.tensor([p for positions, _ in batches for p in positions])
    where = torch.empty(n, dtype=torch.int64)
    where[order] = torch.arange(n)  # sample at position p is row where[p] of the concatenation
    out: dict[str, Any] = {}
    for key, first in batches[0][1].items():
        values = [b[key] for _, b in batches]
        if isinstance(first, torch.Tensor):
            out[key] = torch.cat(values)[where]
        else:
            joined = [v for part in values for v in part]
            out[key] = [joined[i] for i in where.tolist()]
    return out
