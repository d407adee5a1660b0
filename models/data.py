"""The Lightning DataModule over the memory-mapped dataset.

A sample is a segment of the frame-skip view (``envs.dataset.SegmentView``): uint8 frames
(k-1 + L + 1, H, W, 3), their probe states (k-1 + L + 1, P) and standardised action blocks
(L, frame_skip * A). A model that reads no frames (a state encoder, the state oracles) gets no
``frames`` and none is read from the dataset. The split is sample-level 90/10 (the paper),
seeded; action mean/std are fitted on the training split's rows and stored in the checkpoint
(``action_mean``/``action_std`` buffers of the model).

Validation during training (every ``train.val_every`` steps) reads a fixed, seeded subset of
``train.val_batches`` batches of the validation split, so that its cost does not grow with the
dataset; :meth:`SegmentDataModule.full_validation` switches, for the final validation, to a
larger fixed, seeded subset of ``train.final_val_batches`` batches (the whole split when it is
smaller, or with 0).

Loader workers receive the dataset as its folder (``TrajectoryDataset.__reduce__``) and map the
shards again, so their memory does not grow with the dataset or with ``train.num_workers``.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from envs.config import ConfigError
from envs.dataset import SegmentView, TrajectoryDataset


def action_stats(ds: TrajectoryDataset, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean/std of the actions at ``rows`` (the last row of an episode has none)."""
    rows = rows[~ds.last[rows]]
    a = ds.action[rows]
    return a.mean(0).astype(np.float32), (a.std(0) + 1e-6).astype(np.float32)


class SegmentSet(Dataset):
    """Batched access: ``__getitems__`` returns a whole batch as one dict of tensors."""

    def __init__(self, view: SegmentView, anchors: np.ndarray, mean: np.ndarray, std: np.ndarray,
                 frames: bool = True):
        self.view, self.anchors, self.frames = view, anchors, frames
        fs = view.fs
        self.mean, self.std = np.tile(mean, fs), np.tile(std, fs)  # per block element

    def __len__(self) -> int:
        return len(self.anchors)

    def batch(self, idx) -> dict[str, torch.Tensor]:
        anchors = self.anchors[np.asarray(idx)]
        rows = self.view.frame_rows(anchors)  # (B, F)
        acts = (self.view.action_blocks(anchors) - self.mean) / self.std  # (B, L, fs*A)
        out = {
            "actions": torch.from_numpy(acts.astype(np.float32)),
            "rows": torch.from_numpy(rows),
            "probe": torch.from_numpy(self.view.ds.probe_state[rows]),  # (B, F, P)
        }
        if self.frames:
            out["frames"] = torch.from_numpy(self.view.ds.pixels(rows))  # (B, F, H, W, 3) uint8
        return out

    def __getitems__(self, idx):
        return self.batch(idx)

    def __getitem__(self, i):
        b = self.batch([i])
        return {k: v[0] for k, v in b.items()}


class EpochShuffle(Sampler):
    """Seeded shuffled batches of indices; a new permutation every epoch.

    ``start=(epoch, k)`` resumes: the first iteration of that epoch skips the k batches an
    earlier run already trained on (the permutation depends only on the seed and the epoch).
    With ``world > 1`` (data-parallel training) a step's batch is ``world x batch_size`` indices
    of the permutation and this process (``rank``) takes its ``batch_size`` of them."""

    def __init__(self, n: int, batch_size: int, seed: int, shuffle: bool = True,
                 start: tuple[int, int] = (0, 0), rank: int = 0, world: int = 1):
        self.n, self.bs, self.seed, self.shuffle = n, batch_size, seed, shuffle
        self.rank, self.world = rank, world
        self.epoch, self._skip = start[0], start
        self.sampler = self  # Lightning calls ``batch_sampler.sampler.set_epoch(epoch)``

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning at each epoch start (also after a resume), so the permutation
        depends on the epoch number, not on how many epochs this process has seen."""
        self.epoch = epoch

    def __iter__(self):
        if self.shuffle:
            perm = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        else:
            perm = np.arange(self.n)
        step = self.bs * self.world
        stop = self.n - self.n % step if self.shuffle and self.n >= step else self.n
        first = self._skip[1] if self._skip[0] == self.epoch else 0
        self._skip = (-1, 0)  # once
        off = self.rank * self.bs
        for i in range(first * step, stop, step):
            yield perm[i + off: i + off + self.bs].tolist()

    def __len__(self):
        step = self.bs * self.world
        if self.shuffle and self.n >= step:
            return self.n // step
        return -(-self.n // step)


def _identity(batch):
    return batch


class SegmentDataModule(L.LightningDataModule):
    """The seeded sample-level split of a dataset's segments, its loaders (resumable, shardable
    across data-parallel processes) and the action statistics of its training split."""

    set_class: type[SegmentSet] = SegmentSet
    """The dataset class of its splits (a subclass adds fields to each batch)."""

    def __init__(self, ds: TrajectoryDataset, *, frame_skip: int, segment: int, history: int,
                 batch_size: int, val_frac: float = 0.1, seed: int = 0, num_workers: int = 0,
                 heldout_frac: float = 0.0, rank: int = 0, world: int = 1, frames: bool = True,
                 val_batches: int = 0, final_val_batches: int = 0):
        super().__init__()
        self.frames = frames
        """Whether batches carry frames (False: the model reads probe states only)."""
        if frames and not ds.has_frames:
            raise ConfigError(f"dataset {ds.root} stores no frames (data.render=false); a "
                              "pixel encoder needs frames: collect with data.render=true or "
                              "use model.encoder=mlp")
        self.ds, self.bs, self.seed, self.num_workers = ds, batch_size, seed, num_workers
        self.rank, self.world = rank, world  # data-parallel training: this process's share
        self._start = (0, 0)
        self.view = SegmentView(ds, frame_skip, segment, history)
        if len(self.view) < 4:
            raise ConfigError(f"dataset {ds.root} has only {len(self.view)} training segments "
                              f"of {segment} model steps x {frame_skip} env steps; collect "
                              "longer episodes (data.episode_steps) or shorten the segment")
        anchors = self.view.anchors
        if heldout_frac > 0:  # whole episodes never used for training (eval start_split=heldout)
            _, self.heldout_episodes = ds.episode_split(heldout_frac, seed=0)
            anchors = anchors[~np.isin(ds.episode[anchors], self.heldout_episodes)]
        rng = np.random.default_rng(seed)
        perm = rng.permutation(len(anchors))
        # rows on both sides whatever val_frac (a split with no training segment trained on
        # nothing and logged NaN metrics), as Dataset.episode_split
        n_val = min(max(1, int(round(len(perm) * val_frac))), len(perm) - 1)
        self.val_anchors = np.sort(anchors[perm[:n_val]])
        self.train_anchors = np.sort(anchors[perm[n_val:]])
        # fitted on the training split's rows only
        train_rows = np.unique(self.view.frame_rows(self.train_anchors)[:, history - 1:].ravel())
        self.mean, self.std = action_stats(ds, train_rows)
        self.train_set = self.set_class(self.view, self.train_anchors, self.mean, self.std, frames)
        self.val_set = self.set_class(self.view, self.val_anchors, self.mean, self.std, frames)
        self.val_subset = self._val_part(val_batches, 1)
        """What validation during training reads: ``val_batches`` batches of the split drawn
        once (seeded), or the whole split."""
        self.final_val_set = self._val_part(final_val_batches, 2)
        """What the final validation reads: ``final_val_batches`` batches drawn once (seeded,
        independently of ``val_subset``), or the whole split."""
        self._full_val = False

    def _val_part(self, batches: int, stream: int) -> SegmentSet:
        """``batches`` batches of the validation split, drawn once from the seeded random
        stream ``stream``; the whole split when it is not larger (or ``batches`` is 0)."""
        n = batches * self.bs
        if not 0 < n < len(self.val_anchors):
            return self.val_set
        pick = np.random.default_rng([self.seed, stream]).choice(len(self.val_anchors), n,
                                                                 replace=False)
        return self.set_class(self.view, self.val_anchors[np.sort(pick)], self.mean, self.std,
                              self.frames)

    @property
    def train_batches(self) -> int:
        """Optimiser steps per epoch (the last partial batch is dropped)."""
        return len(EpochShuffle(len(self.train_set), self._train_bs, self.seed,
                                world=self.world))

    @property
    def _train_bs(self) -> int:
        """Segments per process and step (fewer when the training split is small)."""
        return max(1, min(self.bs, len(self.train_set) // self.world))

    def resume_at(self, epoch: int, batches: int) -> None:
        """The next training loader continues after ``batches`` batches of ``epoch``."""
        if batches >= self.train_batches:
            epoch, batches = epoch + 1, 0
        self._start = (epoch, batches)

    def _loader(self, ds: SegmentSet, shuffle: bool, start=(0, 0)) -> DataLoader:
        # training batches are sharded across data-parallel processes; each validates on all
        bs = self._train_bs if shuffle else self.bs
        rank, world = (self.rank, self.world) if shuffle else (0, 1)
        # its own generator: making an iterator draws a seed from it, not from the global
        # random state (which then depends only on the training steps, and resumes exactly)
        return DataLoader(ds, batch_sampler=EpochShuffle(len(ds), bs, self.seed, shuffle, start,
                                                         rank, world),
                          collate_fn=_identity, num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0,
                          generator=torch.Generator().manual_seed(self.seed))

    def train_dataloader(self):
        start, self._start = self._start, (0, 0)
        return self._loader(self.train_set, True, start)

    def val_dataloader(self):
        return self._loader(self.final_val_set if self._full_val else self.val_subset, False)

    def full_validation(self) -> None:
        """From now on validation reads the final validation's part of the split
        (``final_val_set``: the whole split unless ``final_val_batches`` bounds it)."""
        self._full_val = True

    def train_probe_states(self) -> np.ndarray:
        """The probe states of every frame the training split's samples read (a state
        encoder's and the oracles' standardisation is fitted on them)."""
        rows = np.unique(self.view.frame_rows(self.train_anchors).ravel())
        return self.ds.probe_state[rows]
