"""Reading a finished build (:class:`BuildReader`): the manifest, the infos tables and samples from the
shards."""
from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nusc_flowgt._types import NDArrayAny, NDArrayU8
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.io.shard_reader import DAMAGED_FILE_ERRORS, ShardFile, ShardRows
from nusc_flowgt.sample import Sample
from nusc_flowgt.schema import MANIFEST_NAME, SCHEMA_VERSION


#: The devkit split that plays each role (``train``, ``val``) in a build of each dataset version.
ROLE_SPLITS: Final[dict[str, dict[str, str]]] = {
    "v1.0-trainval": {"train": "train", "val": "val"},
    "v1.0-mini": {"train": "mini_train", "val": "mini_val"},
}


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def schema_mismatch_message(mpath: Path, manifest: dict[str, Any]) -> str:
    """Why a build of another schema version cannot be read, and what to do (rebuild it)."""
    found = manifest.get("schema_version")
    dataset = manifest.get("dataset", {}) if isinstance(manifest.get("dataset"), dict) else {}
    root = dataset.get("dataroot_name") or "DATAROOT"
    version = f" --version {dataset['version']}" if dataset.get("version") else ""
    wrote = manifest.get("software", {}).get("nusc_flowgt") if isinstance(manifest.get("software"), dict) else None
    older = (f"; schema {SCHEMA_VERSION} gives every annotated object flow GT (class 'ignore' where its "
             "category has no detection class) and stores each instance's category"
             if str(found).isdigit() and int(str(found)) < int(SCHEMA_VERSION) else "")
    return (f"{mpath} has schema version {found!r}, this nusc_flowgt reads {SCHEMA_VERSION!r}{older}: rebuild it "
            f"with `flowgt build-infos --dataroot <path of {root}>{version} --out {mpath.parent} --overwrite` (then "
            f"`flowgt build-gtdb` again if it had a GT database), or read it with the nusc_flowgt that wrote it"
            + (f" ({wrote})" if wrote else ""))


class BuildReader:
    """Read a finished build: infos (Parquet) and samples with all GT (from the shards).

    Example::

        r = BuildReader(OUT)
        tok = r.sample_tokens(r.splits[0])[0]
        s = r.read(tok)          # nusc_flowgt.sample.Sample, geometry in W

    Shards are opened lazily and cached per process (a small LRU); the cache is dropped after a
    fork, so one reader may be shared by DataLoader workers.

    Raises:
        FlowGTError: ``out`` holds no finished build (no or unreadable manifest), or a newer schema.
    """

    def __init__(self, out: Path | str, max_open_shards: int = 8) -> None:
        self.out = Path(out)
        mpath = self.out / MANIFEST_NAME
        if not mpath.is_file():
            raise FlowGTError(f"{mpath} not found: {self.out} holds no finished flowgt build; run "
                              "`flowgt build-infos --out` on it first (or resume it with --resume)")
        try:
            self.manifest: dict[str, Any] = json.loads(mpath.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise FlowGTError(f"{mpath} cannot be read ({err}): rebuild with `flowgt build-infos`") from err
        if self.manifest.get("schema_version") != SCHEMA_VERSION:
            raise FlowGTError(schema_mismatch_message(mpath, self.manifest))
        self._infos: dict[str, pa.Table] = {}
        self._index: dict[str, tuple[str, int]] | None = None
        self._shards: OrderedDict[str, ShardRows] = OrderedDict()
        self._pid = os.getpid()
        self._max_open = max_open_shards

    @property
    def splits(self) -> list[str]:
        """Split names of the build (each has an infos file)."""
        return list(self.manifest["splits"])

    @property
    def nsweeps(self) -> int:
        """``K``, the build's window length."""
        return int(self.manifest["config"]["nsweeps"])

    @property
    def config(self) -> dict[str, Any]:
        """The build config as recorded (``nsweeps``, ``gt`` with ``box_margin`` etc.)."""
        return dict(self.manifest["config"])

    def choose_split(self, wanted: str | None, role: str = "train") -> str:
        """``wanted`` (a split of this build), or by default the build's own ``role`` split for its
        dataset version (:data:`ROLE_SPLITS`: ``train`` / ``val`` of v1.0-trainval, ``mini_train`` /
        ``mini_val`` of v1.0-mini).

        Raises:
            FlowGTError: the build has no such split (the message lists those it has).
        """
        have = self.splits
        if wanted:
            if wanted not in have:
                raise FlowGTError(f"split {wanted!r} is not in the build {self.out}: it has {', '.join(have)}; "
                                  "pass one of those with --split")
            return wanted
        version = str(self.manifest.get("dataset", {}).get("version", ""))
        default = ROLE_SPLITS.get(version, {}).get(role)
        if default is None or default not in have:
            what = f"the {role} split of {version}, {default!r}" if default else f"a {role} split"
            raise FlowGTError(f"the build {self.out} lacks {what}: it has {', '.join(have)}; pass one of "
                              "those with --split")
        return default

    def infos(self, split: str) -> pa.Table:
        """The split's infos table (one row per sample; columns in ``data_schema/v3/infos.json``).

        Raises:
            FlowGTError: no such split, or its file is missing or cannot be read as Parquet.
        """
        if split not in self._infos:
            entry = next((e for e in self.manifest["infos"] if e["split"] == split), None)
            if entry is None:
                raise FlowGTError(f"split {split!r} is not in the build {self.out}: it has {', '.join(self.splits)}; "
                                  "pass one of those with --split")
            path = self.out / entry["path"]
            try:
                self._infos[split] = pq.read_table(path)
            except FileNotFoundError:
                raise FlowGTError(f"{path} is missing: the build is incomplete; run `flowgt validate {self.out}` "
                                  "and rebuild it with `flowgt build-infos`") from None
            except (OSError, pa.ArrowException) as err:
                raise FlowGTError(f"{path} cannot be read as Parquet ({_first_line(err)}): the file is damaged; "
                                  f"run `flowgt validate {self.out}` and rebuild it with `flowgt build-infos`") from None
        return self._infos[split]

    def sample_tokens(self, split: str) -> list[str]:
        """Sample tokens of a split, in infos order (scene by scene, time order)."""
        return [str(t) for t in self.infos(split).column("token").to_pylist()]

    def _locate(self, token: str) -> tuple[str, int]:
        if self._index is None:
            self._index = {}
            for split in self.splits:
                for i, t in enumerate(self.sample_tokens(split)):
                    self._index[t] = (split, i)
        if token not in self._index:
            raise FlowGTError(f"sample {token} is not in the build {self.out}")
        return self._index[token]

    def info(self, token: str) -> dict[str, Any]:
        """The infos row of a sample as a dict of Python values."""
        split, i = self._locate(token)
        row: dict[str, Any] = self.infos(split).slice(i, 1).to_pylist()[0]
        return row

    def _shard(self, rel: str) -> ShardRows:
        if os.getpid() != self._pid:  # forked: file handles are shared with the parent, reopen
            self._shards = OrderedDict()
            self._pid = os.getpid()
        if rel in self._shards:
            self._shards.move_to_end(rel)
            return self._shards[rel]
        path = self.out / rel
        if not path.is_file():
            raise FlowGTError(f"shard {path} is missing: the build is incomplete; run `flowgt validate {self.out}`")
        try:
            self._shards[rel] = ShardFile.open(path)
        except DAMAGED_FILE_ERRORS as err:
            raise self._damaged(path, err) from None
        while len(self._shards) > self._max_open:
            _, old = self._shards.popitem(last=False)
            old.close()
        return self._shards[rel]

    def _damaged(self, path: Path, err: BaseException) -> FlowGTError:
        return FlowGTError(f"shard {path} cannot be read ({type(err).__name__}: {_first_line(err)}): the file is "
                           f"damaged; run `flowgt validate {self.out}` and rebuild it with `flowgt build-infos`")

    def read(self, token: str) -> Sample:
        """The sample with its multi-sweep points in W and all GT (see :class:`nusc_flowgt.sample.Sample`).

        Raises:
            FlowGTError: unknown token, or its shard is missing or damaged (the message names the file).
        """
        row = self.info(token)
        g = self._shard(row["shard"])
        try:
            return self._read_sample(row, g)
        except DAMAGED_FILE_ERRORS as err:  # a damaged chunk or array description
            raise self._damaged(self.out / row["shard"], err) from None

    def _read_sample(self, row: dict[str, Any], g: ShardRows) -> Sample:
        p0, n = int(row["point_offset"]), int(row["point_count"])
        i0, m = int(row["instance_offset"]), int(row["instance_count"])
        si = int(row["shard_sample_index"])

        def pts(name: str) -> NDArrayAny:
            return g.rows(name, p0, p0 + n)

        def ins(name: str) -> NDArrayAny:
            return g.rows(name, i0, i0 + m)

        sweep_index: NDArrayU8 = pts("sweep_index")
        lag = g.rows("sweep_time_lag", si, si + 1)[0]
        points = np.empty((n, 5), np.float32)
        points[:, :3] = pts("xyz")
        points[:, 3] = pts("intensity")
        points[:, 4] = lag[sweep_index] if n else 0
        k = self.nsweeps
        velocity = np.array(row["gt_velocity"], np.float32).reshape(m, 3)
        return Sample(
            token=row["token"], scene=row["scene_name"], timestamp=int(row["timestamp"]),
            global_T_W=np.array(row["global_T_W"], np.float64).reshape(4, 4),
            num_sweeps=int(row["num_sweeps"]), points=points, sweep_index=sweep_index,
            instance=pts("instance").astype(np.int32), segment=pts("segment"),
            flow=pts("flow"), flow_valid=pts("flow_valid"),
            instance_tokens=list(row["instance_tokens"]), instance_class=list(row["gt_names"]),
            instance_dynamic=ins("dynamic"), instance_annotated=ins("annotated"),
            motions=ins("motions").reshape(m, k, 4, 4), motion_valid=ins("motion_valid").reshape(m, k),
            boxes=ins("boxes").reshape(m, 7), boxes_sweep=ins("boxes_sweep").reshape(m, k, 7),
            box_source=ins("box_source").reshape(m, k), velocity=velocity,
            num_lidar_pts=np.array(row["num_lidar_pts"], np.int32), attribute=list(row["attribute"]),
            instance_category=list(row["category"]),
        )

    def close(self) -> None:
        """Close the open shards."""
        for shard in self._shards.values():
            shard.close()
        self._shards.clear()

    def __enter__(self) -> "BuildReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
