"""Training data: sample sources, the torch Dataset, and collation into a :class:`Batch`.

Workers only read shards (through :class:`nusc_flowgt.io.BuildReader`, opened lazily in each
worker process); the devkit's tables are never needed. Augmentation randomness is a pure function
of ``(seed, epoch, index)``, so an epoch gives the same samples whatever the number of workers and
a resumed run sees exactly what an uninterrupted one would.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler

from nusc_flowgt.constants import DETECTION_CLASSES, IGNORE_CLASS
from nusc_flowgt.sample import Sample

from flowdet.augment import GTSampler, augment_sample
from flowdet.config import DataConfig

CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(DETECTION_CLASSES)}
#: ``Batch.inst_class`` of an instance that is no detection target (class ``ignore``): it gets no
#: heatmap target, its points keep their flow GT.
NO_CLASS: int = -1


def class_indices(names: Sequence[str]) -> np.ndarray:
    """``(M,)`` int64 index of each class name into ``DETECTION_CLASSES``, :data:`NO_CLASS` for ``ignore``.

    Raises:
        ValueError: a name that is neither a detection class nor ``ignore``.
    """
    try:
        return np.array([NO_CLASS if c == IGNORE_CLASS else CLASS_INDEX[c] for c in names], dtype=np.int64)
    except KeyError as err:
        raise ValueError(f"unknown class {err.args[0]!r}: expected one of {list(DETECTION_CLASSES)} "
                         f"or {IGNORE_CLASS!r}") from None


class SampleSource(Protocol):
    """Anything that lists sample tokens and reads a :class:`Sample` by position."""

    def __len__(self) -> int: ...

    def tokens(self) -> list[str]: ...

    def read(self, index: int) -> Sample: ...


class ListSource:
    """Samples held in memory (tests, benches)."""

    def __init__(self, samples: Sequence[Sample]) -> None:
        self.samples = list(samples)

    def __len__(self) -> int:
        return len(self.samples)

    def tokens(self) -> list[str]:
        return [s.token for s in self.samples]

    def read(self, index: int) -> Sample:
        return self.samples[index]


class BuildSource:
    """The samples of one split of a build (``flowgt build-infos`` output folder).

    Pickles as (path, split, tokens); each process opens its own ``BuildReader`` on first read.
    """

    def __init__(self, out: str | Path, split: str | None = None) -> None:
        from nusc_flowgt.io import BuildReader  # written by the build step

        self.out = Path(out)
        reader = BuildReader(self.out)
        self.split = reader.choose_split(split, "train")
        self._tokens = list(reader.sample_tokens(self.split))
        self._reader: object | None = reader

    def __getstate__(self) -> dict[str, object]:
        state = dict(self.__dict__)
        state["_reader"] = None
        return state

    def __len__(self) -> int:
        return len(self._tokens)

    def tokens(self) -> list[str]:
        return list(self._tokens)

    def read(self, index: int) -> Sample:
        if self._reader is None:
            from nusc_flowgt.io import BuildReader

            self._reader = BuildReader(self.out)
        return self._reader.read(self._tokens[index])  # type: ignore[attr-defined]


def make_gt_sampler(out: str | Path, data: DataConfig, nsweeps: int | None = None) -> GTSampler | None:
    """The sequence GT sampler over ``OUT/gtdb`` (``flowgt build-gtdb``), or None when there is none
    or ``data.gt_sampling`` / ``data.augment`` is off."""
    if not (data.augment and data.gt_sampling) or not (Path(out) / "gtdb").exists():
        return None
    from nusc_flowgt.gtdb import GTDatabase, SequenceGTSampler

    return SequenceGTSampler(GTDatabase(out), class_counts=data.gt_sample_counts,
                             min_points=data.gt_min_points, nsweeps=nsweeps)


class FlowDetDataset(Dataset[Sample]):
    """A torch Dataset of (optionally augmented) samples.

    Args:
        source: where samples come from.
        data: augmentation settings.
        train: augment (when ``data.augment``) and use the GT sampler.
        seed: base seed; sample ``i`` of epoch ``e`` draws from ``default_rng([seed, e, i])``.
        gt_sampler: ``sampler(sample, rng) -> Sample`` from the GT database, or None.
    """

    def __init__(self, source: SampleSource, data: DataConfig, train: bool = True, seed: int = 0,
                 gt_sampler: GTSampler | None = None) -> None:
        self.source = source
        self.data = data
        self.train = train
        self.seed = seed
        self.gt_sampler = gt_sampler
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation draws ``__getitem__`` returns."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> Sample:
        sample = self.source.read(index)
        if not self.train or not self.data.augment:
            return sample
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        return augment_sample(sample, rng, flip_x=self.data.flip_x, flip_y=self.data.flip_y,
                              rotation=self.data.rotation, scaling=self.data.scaling,
                              sampler=self.gt_sampler if self.data.gt_sampling else None)


class EpochSampler(Sampler[int]):
    """A permutation per epoch from ``(seed, epoch)``, optionally starting part-way (for resume).

    Args:
        n: dataset length.
        seed: base seed.
        shuffle: permute (training) or keep the order (evaluation).
    """

    def __init__(self, n: int, seed: int = 0, shuffle: bool = True) -> None:
        self.n = n
        self.seed = seed
        self.shuffle = shuffle
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Use epoch ``epoch``'s order and skip its first ``start`` indices."""
        self.epoch, self.start = int(epoch), int(start)

    def order(self) -> list[int]:
        """The full index order of the current epoch."""
        if not self.shuffle:
            return list(range(self.n))
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.order()[self.start:])

    def __len__(self) -> int:
        return self.n - self.start


@dataclass
class Batch:
    """A collated batch; per-point and per-instance arrays of all samples concatenated.

    ``P`` = points of all samples, ``M`` = instances of all samples, ``K`` = sweeps, ``B`` = samples.
    Instance indices are batch-global (sample offsets added).

    Attributes:
        points: ``(P, 5)`` float32 ``x, y, z, intensity, time_lag`` in each sample's W.
        point_batch: ``(P,)`` int64 sample of each point.
        sweep_index: ``(P,)`` int64.
        instance: ``(P,)`` int64 batch-global instance, -1 for none.
        segment: ``(P,)`` int64 (0 background, 1 static fg, 2 dynamic fg).
        flow: ``(P, 3)`` float32 GT rectification offset in W.
        flow_valid: ``(P,)`` bool.
        inst_batch: ``(M,)`` int64 sample of each instance.
        inst_class: ``(M,)`` int64 index into ``DETECTION_CLASSES``, :data:`NO_CLASS` (-1) for ``ignore``
            instances (no detection target; their points keep flow GT and count in the flow losses).
        inst_annotated: ``(M,)`` bool, annotated at the keyframe (detection targets where ``inst_class >= 0``).
        inst_dynamic: ``(M,)`` bool.
        motions: ``(M, K, 4, 4)`` float32 rectification transforms in W.
        motion_valid: ``(M, K)`` bool.
        boxes: ``(M, 7)`` float32 keyframe boxes ``x, y, z, w, l, h, yaw`` in W.
        velocity: ``(M, 3)`` float32 m/s in W (NaN where unknown).
        global_T_W: ``(B, 4, 4)`` float64.
        tokens: ``B`` sample tokens.
    """

    points: Tensor
    point_batch: Tensor
    sweep_index: Tensor
    instance: Tensor
    segment: Tensor
    flow: Tensor
    flow_valid: Tensor
    inst_batch: Tensor
    inst_class: Tensor
    inst_annotated: Tensor
    inst_dynamic: Tensor
    motions: Tensor
    motion_valid: Tensor
    boxes: Tensor
    velocity: Tensor
    global_T_W: Tensor
    tokens: list[str]

    @property
    def batch_size(self) -> int:
        """``B``."""
        return len(self.tokens)

    def to(self, device: torch.device | str) -> "Batch":
        """A copy with every tensor on ``device``."""
        vals = {f.name: getattr(self, f.name) for f in fields(self)}
        return Batch(**{k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v
                        for k, v in vals.items()})

    def pin_memory(self) -> "Batch":
        """Pinned-memory copy (used by the DataLoader when ``pin_memory=True``)."""
        vals = {f.name: getattr(self, f.name) for f in fields(self)}
        return Batch(**{k: v.pin_memory() if isinstance(v, Tensor) else v for k, v in vals.items()})


def collate(samples: Sequence[Sample]) -> Batch:
    """Concatenate samples into a :class:`Batch` (instances re-indexed batch-globally).

    Samples with a shorter sweep axis ``K`` are padded with identity, invalid motions.
    """
    k = max(s.nsweeps for s in samples)
    offsets = np.cumsum([0] + [len(s.instance_tokens) for s in samples])
    inst = [np.where(s.instance >= 0, s.instance.astype(np.int64) + off, -1)
            for s, off in zip(samples, offsets[:-1])]
    motions, mvalid = [], []
    for s in samples:
        m = np.tile(np.eye(4, dtype=np.float32), (len(s.instance_tokens), k, 1, 1))
        v = np.zeros((len(s.instance_tokens), k), dtype=bool)
        m[:, :s.nsweeps] = s.motions
        v[:, :s.nsweeps] = s.motion_valid
        motions.append(m)
        mvalid.append(v)

    def cat(arrs: list[np.ndarray], dtype: type) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(np.concatenate(arrs).astype(dtype, copy=False)))

    return Batch(
        points=cat([s.points for s in samples], np.float32),
        point_batch=cat([np.full(len(s.points), b) for b, s in enumerate(samples)], np.int64),
        sweep_index=cat([s.sweep_index for s in samples], np.int64),
        instance=cat(inst, np.int64),
        segment=cat([s.segment for s in samples], np.int64),
        flow=cat([s.flow for s in samples], np.float32),
        flow_valid=cat([s.flow_valid for s in samples], np.bool_),
        inst_batch=cat([np.full(len(s.instance_tokens), b) for b, s in enumerate(samples)], np.int64),
        inst_class=cat([class_indices(s.instance_class) for s in samples], np.int64),
        inst_annotated=cat([s.instance_annotated for s in samples], np.bool_),
        inst_dynamic=cat([s.instance_dynamic for s in samples], np.bool_),
        motions=cat(motions, np.float32).reshape(-1, k, 4, 4),
        motion_valid=cat(mvalid, np.bool_).reshape(-1, k),
        boxes=cat([s.boxes.reshape(-1, 7) for s in samples], np.float32).reshape(-1, 7),
        velocity=cat([s.velocity.reshape(-1, 3) for s in samples], np.float32).reshape(-1, 3),
        global_T_W=torch.from_numpy(np.stack([s.global_T_W for s in samples]).astype(np.float64)),
        tokens=[s.token for s in samples],
    )
