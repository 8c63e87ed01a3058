"""Loading N2M training data: the epoch sampler and the DataLoader (persistent workers, one
torch thread each) that serve `N2MDataset` items to the training loop.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from n2m_drake.cpu import torch_threads
from n2m_drake.n2m.data.dataset import N2MDataset

EPOCH_SAMPLER_STREAM = 24


class EpochSampler(Sampler):
    """Yields ``(epoch, item)`` pairs: each epoch a seeded random subset of `num_items` of the
    `size` items (all of them by default), in random order.

    With `groups` (each item's group: its rollout) and `group_size` k > 1, the order is made
    of runs of k items of one group (each group's items shuffled and cut into runs, a
    remainder left out that epoch; the runs shuffled): with a batch size that is a multiple
    of k, every batch holds views of one rollout k at a time, so the view-consistency term
    sees batch / k pairs in every batch instead of the few a random draw happens to pair
    (~6 in a batch of 32 from 80 rollouts).

    The epoch travels with every index, so one DataLoader with persistent workers serves the
    whole run: no worker restart (~0.6 s to the first batch) nor per-rollout renderer rebuild
    per epoch. Call `set_epoch` before iterating; the same (seed, epoch) gives the same order,
    so a resumed run draws what an uninterrupted one would.
    """

    def __init__(
        self,
        size: int,
        num_items: int | None = None,
        seed: int = 0,
        groups: Sequence[int] | None = None,
        group_size: int = 1,
    ) -> None:
        self.size = int(size)
        self.group_size = int(group_size)
        if self.group_size < 1:
            raise ValueError(f"group_size must be >= 1, got {group_size}")
        self._members: list[np.ndarray] = []
        available = self.size
        if self.group_size > 1:
            if groups is None or len(groups) != self.size:
                raise ValueError("EpochSampler: group_size > 1 needs one group per item")
            groups = np.asarray(groups)
            self._members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
            available = sum(len(m) // self.group_size * self.group_size for m in self._members)
        self.num_items = available if num_items is None else min(int(num_items), available)
        if self.group_size > 1:
            self.num_items -= self.num_items % self.group_size
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_items

    def __iter__(self) -> Iterator[tuple[int, int]]:
        rng = np.random.default_rng([self.seed, self.epoch, EPOCH_SAMPLER_STREAM])
        if self.group_size == 1:
            order = rng.permutation(self.size)[: self.num_items]
        else:
            k = self.group_size
            runs = []
            for members in self._members:
                shuffled = rng.permutation(members)
                runs += [shuffled[j : j + k] for j in range(0, len(shuffled) - k + 1, k)]
            order = [runs[r] for r in rng.permutation(len(runs))]
            order = np.concatenate(order)[: self.num_items] if order else np.zeros(0, int)
        for i in order:
            yield (self.epoch, int(i))


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def one_thread_beside_workers(num_workers: int) -> contextlib.AbstractContextManager[None]:
    """Run torch on one thread in this process while `num_workers` > 0 loader workers share
    the cores (restored afterwards).

    Measured on 2 cores: a 2-thread training process kept its second OpenMP thread at ~60 %
    of a core (mostly spin-waiting between the many small ops), so the two loader workers got
    ~0.9 core between them and loading, not the model, set the pace.
    """
    return torch_threads(1 if num_workers > 0 else None)


def make_dataloader(
    dataset: N2MDataset,
    *,
    batch_size: int = 32,
    shuffle: bool = True,
    num_workers: int = 0,
    seed: int = 0,
    drop_last: bool = False,
    collate_fn=None,
    sampler: EpochSampler | None = None,
) -> DataLoader:
    """A DataLoader over `dataset` with one torch thread per worker. With an `EpochSampler`
    its workers are persistent (the sampler carries the epoch; `shuffle`/`seed` unused);
    otherwise a seeded shuffle and fresh workers, which see `dataset.set_epoch`. `collate_fn`
    (picklable) turns a list of items into a batch (default: torch's default collation)."""
    generator = torch.Generator()
    generator.manual_seed(seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle if sampler is None else False,
        sampler=sampler,
        num_workers=num_workers,
        generator=generator,
        worker_init_fn=_worker_init if num_workers > 0 else None,
        drop_last=drop_last,
        collate_fn=collate_fn,
        persistent_workers=sampler is not None and num_workers > 0,
    )
