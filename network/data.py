"""Lightning data plumbing: windows -> batches, with exactly resumable epochs.

:class:`EpochBatchSampler` draws a seeded permutation per epoch (sharded by rank for DDP);
:class:`ResumableLoader` is a DataLoader whose ``state_dict`` records the epoch and how many
batches it delivered, which Lightning stores in every checkpoint. Loading it makes the
sampler skip exactly those batches, so a run killed mid-epoch continues with the very batch
it would have seen next (window augmentation is a pure function of seed, epoch and index).
"""

from __future__ import annotations

from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, cast

import lightning as L
import numpy as np
import torch
from pydantic import Field
from torch.utils.data import DataLoader, Sampler

from lio.config import PositiveInt, lio_config
from lio.data.windows import Augmentation, InputFrame, OrientationSource, WindowConfig, WindowDataset
from lio.errors import LioError


@lio_config
class DataConfig:
    """Where the windows come from and how they are cut (``data:`` in a training YAML)."""

    dir: Path | None = None  # canonical data set folder with splits.json
    orientation_source: OrientationSource = "gt"
    input_frame: InputFrame = "network"  # "body": raw samples + attitude (lio.data.windows, network.body_frame)
    window_s: Annotated[float, Field(gt=0, le=3600)] = 1.0
    stride_samples: PositiveInt = 10
    val_stride_samples: PositiveInt = 10
    random_shift: bool = True
    augment: Augmentation = field(default_factory=Augmentation)
    num_workers: Annotated[int, Field(ge=0, le=256)] = 2
    cache_dir: Path | None = None


def collate_windows(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The dataset already returns stacked numpy arrays (``__getitems__``): make tensors."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


class EpochBatchSampler(Sampler[list[int]]):
    """Batches of a seeded per-epoch permutation; rank ``r`` of ``w`` takes ``perm[r::w]``.

    Lightning calls ``set_epoch`` on ``loader.batch_sampler.sampler`` (see :attr:`sampler`) before
    each epoch; the dataset's augmentation stream follows the same epoch."""

    def __init__(
        self,
        dataset: WindowDataset,
        batch_size: int,
        *,
        seed: int,
        shuffle: bool,
        drop_last: bool,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        self.dataset = dataset
        self.n = len(dataset)
        self.batch_size = int(batch_size)
        self.seed, self.shuffle, self.drop_last = int(seed), shuffle, drop_last
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0
        self.skip_batches = 0

    @property
    def sampler(self) -> EpochBatchSampler:
        """This sampler: where Lightning looks for ``set_epoch`` when a loader has a batch sampler."""
        return self

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self.dataset.set_epoch(epoch)

    def _indices(self) -> np.ndarray:
        idx = np.random.default_rng([self.seed, self.epoch]).permutation(self.n) if self.shuffle else np.arange(self.n)
        usable = self.n - self.n % self.world_size
        return idx[:usable][self.rank :: self.world_size]

    def __len__(self) -> int:
        m = (self.n - self.n % self.world_size) // self.world_size
        return m // self.batch_size if self.drop_last else -(-m // self.batch_size)

    def __iter__(self):
        idx = self._indices()
        skip, self.skip_batches = self.skip_batches, 0
        for b in range(skip, len(self)):
            yield idx[b * self.batch_size : (b + 1) * self.batch_size].tolist()


class ResumableLoader(DataLoader):
    """A DataLoader that Lightning checkpoints (``state_dict``/``load_state_dict``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._delivered = 0

    def _epoch_sampler(self) -> EpochBatchSampler:
        return cast(EpochBatchSampler, self.batch_sampler)

    def __iter__(self):
        # a generator: the DataLoader's iterator (and its workers, which copy the dataset's epoch)
        # starts at the first batch, after Lightning has set the epoch
        sampler = self._epoch_sampler()
        self._delivered = sampler.skip_batches
        for batch in super().__iter__():
            self._delivered += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self._epoch_sampler().epoch, "batches_delivered": self._delivered}

    def load_state_dict(self, state: dict[str, int]) -> None:
        sampler = self._epoch_sampler()
        sampler.set_epoch(int(state["epoch"]))
        done = int(state["batches_delivered"])
        sampler.skip_batches = done if done < len(sampler) else 0


class WindowDataModule(L.LightningDataModule):
    """Train/val windows of a canonical data set folder (``splits.json``)."""

    def __init__(self, config: DataConfig, batch_size: int, seed: int = 0) -> None:
        super().__init__()
        if config.dir is None:
            raise LioError("no data folder: set data.dir in the config or pass --data", field="data.dir")
        if not Path(config.dir).is_dir():
            raise LioError("data folder does not exist", path=config.dir, field="data.dir")
        self.config, self.batch_size, self.seed = config, int(batch_size), int(seed)
        self.data_dir = Path(config.dir)
        self.train_ds: WindowDataset | None = None
        self.val_ds: WindowDataset | None = None

    def setup(self, stage: str | None = None) -> None:
        c = self.config
        if self.train_ds is None:
            self.train_ds = WindowDataset.from_split(
                self.data_dir,
                "train",
                WindowConfig(c.window_s, c.stride_samples, c.orientation_source, c.random_shift, c.input_frame),
                c.augment,
                cache_dir=c.cache_dir,
                seed=self.seed,
            )
            self.val_ds = WindowDataset.from_split(
                self.data_dir,
                "val",
                WindowConfig(c.window_s, c.val_stride_samples, c.orientation_source, False, c.input_frame),
                None,
                cache_dir=c.cache_dir,
                seed=self.seed,
            )

    def _loader(self, ds: WindowDataset, *, train: bool) -> ResumableLoader:
        rank, world = (self.trainer.global_rank, self.trainer.world_size) if (train and self.trainer) else (0, 1)
        sampler = EpochBatchSampler(
            ds, self.batch_size, seed=self.seed, shuffle=train, drop_last=train, rank=rank, world_size=world
        )
        if train and len(sampler) == 0:
            raise LioError(
                f"{len(ds)} training windows make no full batch of {self.batch_size}",
                path=self.config.dir,
                field="optim.batch_size",
            )
        return ResumableLoader(
            ds,
            batch_sampler=sampler,
            collate_fn=collate_windows,
            num_workers=self.config.num_workers,
            persistent_workers=False,
            generator=self._loader_generator(),
        )

    def _loader_generator(self) -> torch.Generator:
        """The loaders' own generator: a DataLoader draws a seed from it each epoch, which from the
        global stream would shift a resumed model's random numbers (dropout) by one draw."""
        return torch.Generator().manual_seed(self.seed)

    def datasets(self) -> tuple[WindowDataset, WindowDataset]:
        """The train and val datasets (after :meth:`setup`)."""
        assert self.train_ds is not None and self.val_ds is not None, "setup() first"
        return self.train_ds, self.val_ds

    def train_dataloader(self) -> ResumableLoader:
        return self._loader(self.datasets()[0], train=True)

    def val_dataloader(self) -> DataLoader:
        # every rank validates the whole (small) val split, so the integrated-window ATE sees whole sequences
        val_ds = self.datasets()[1]
        sampler = EpochBatchSampler(val_ds, self.batch_size, seed=0, shuffle=False, drop_last=False)
        return DataLoader(
            val_ds,  # type: ignore[arg-type]  # map-style by duck typing: lio/data does not import torch
            batch_sampler=sampler,
            collate_fn=collate_windows,  # type: ignore[arg-type]  # batched __getitems__ hands it a dict
            num_workers=self.config.num_workers,
            generator=self._loader_generator(),
        )
