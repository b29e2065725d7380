"""Which scenes a build writes now and which finished shards it keeps (:func:`plan_jobs`)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from nusc_flowgt.build.config import BuildConfig
from nusc_flowgt.build.journal import JournalEntry, ShardKey
from nusc_flowgt.build.dataroot import Preflight
from nusc_flowgt.build.scene import SceneJob
from nusc_flowgt.plan import ScenePlan
from nusc_flowgt.schema import file_digest


@dataclass
class JobPlan:
    """The scenes a build writes and the shards it keeps (:func:`plan_jobs`).

    Attributes:
        active: the scenes with at least one good sample, in plan order (each gets a shard).
        skips: scene -> tokens of its skipped samples. keys: scene -> its :class:`ShardKey` (active scenes).
        shard_rel: scene -> ``shards/<scene>.zarr.zip`` (active scenes).
        jobs: the scenes to build now. digests: scene -> digest of each shard kept (filled in by the build
            for the others).
        total_samples: good samples of the active scenes. finished_samples: those in the kept shards.
    """

    active: list[ScenePlan]
    skips: dict[str, tuple[str, ...]]
    keys: dict[str, ShardKey]
    shard_rel: dict[str, str]
    jobs: list[SceneJob]
    digests: dict[str, str]
    total_samples: int
    finished_samples: int


def plan_jobs(plans: Sequence[ScenePlan], pre: Preflight, software: dict[str, str], done: dict[str, JournalEntry],
              *, resume: bool, out: Path, dataroot: Path, config: BuildConfig) -> JobPlan:
    """Which scenes to build: those with at least one good sample whose shard is not already finished
    (with ``resume``: the same inputs, skipped samples and software, and the file's digest as recorded)."""
    skips = {p.scene_name: tuple(s.token for s in p.samples if s.token in pre.bad_samples) for p in plans}
    active = [p for p in plans if len(skips[p.scene_name]) < len(p.samples)]
    keys: dict[str, ShardKey] = {}
    for p in active:
        used = sorted({f for s in p.samples if s.token not in skips[p.scene_name] for f in p.window_files(s)})
        keys[p.scene_name] = ShardKey(skip=skips[p.scene_name], input_bytes=int(sum(pre.file_bytes[f] for f in used)),
                                      software=software)
    shard_rel = {p.scene_name: f"shards/{p.scene_name}.zarr.zip" for p in active}
    jobs: list[SceneJob] = []
    digests: dict[str, str] = {}
    finished = 0
    recorded = BuildConfig.from_dict(config.to_dict())   # what the manifest records: the workers build with it
    for p in active:
        path = out / shard_rel[p.scene_name]
        e = done.get(p.scene_name)
        if (resume and e is not None and path.is_file() and e.matches(keys[p.scene_name])
                and file_digest(path) == e.digest):
            digests[p.scene_name] = e.digest
            finished += len(p.samples) - len(skips[p.scene_name])
            continue
        jobs.append(SceneJob(plan=p, dataroot=str(dataroot), shard_path=str(path), config=recorded,
                             skip=skips[p.scene_name]))
    total = sum(len(p.samples) - len(skips[p.scene_name]) for p in active)
    return JobPlan(active=active, skips=skips, keys=keys, shard_rel=shard_rel, jobs=jobs, digests=digests,
                   total_samples=total, finished_samples=finished)
