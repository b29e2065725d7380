"""The state of a build's output folder: which build it holds (its identity: config, dataset
version, splits, schema version), whether a new build may write there (:func:`_check_out`), and the
unfinished state of a build being written (:class:`BuildJournal`: the shards finished so far, for
``resume``)."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from nusc_flowgt.build.config import BuildConfig
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.io.durable import remove_path, write_atomic
from nusc_flowgt.lock import LOCK_NAME
from nusc_flowgt.schema import DIGEST, MANIFEST_NAME, SCHEMA_VERSION

PARTIAL_DIR = ".flowgt-partial"


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _identity(config: BuildConfig, version: str, splits: Sequence[str]) -> dict[str, Any]:
    """What makes two builds the same: config, dataset version, splits, and the schema version they
    write (a build of an older schema holds other instances and columns: it is never resumed)."""
    return {"config": config.to_dict(), "dataset_version": version, "splits": list(splits),
            "schema_version": SCHEMA_VERSION}


def _check_out(out: Path, ident: dict[str, Any], overwrite: bool = False) -> bool:
    """Refuse an output folder that holds something else than a build with the same identity (a build
    with another identity is accepted with ``overwrite``). Returns whether such a build is to be replaced."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise FlowGTError(f"--out {out} exists and is not a folder: choose another output folder")
    manifest = _read_json(out / MANIFEST_NAME) if (out / MANIFEST_NAME).exists() else None
    state = _read_json(out / PARTIAL_DIR / "state.json") if (out / PARTIAL_DIR).exists() else None
    if (out / MANIFEST_NAME).exists() and manifest is None:
        raise FlowGTError(f"{out / MANIFEST_NAME} cannot be read: delete {out} or choose another --out")
    found = None
    if state is not None:
        found = state
    elif manifest is not None:
        found = {"config": manifest.get("config"), "dataset_version": manifest.get("dataset", {}).get("version"),
                 "splits": manifest.get("splits"), "schema_version": manifest.get("schema_version")}
    if found is None:
        if (out / PARTIAL_DIR).is_dir():
            return False  # killed before its state was written: nothing of it can be reused, nothing conflicts
        if any(p.name != LOCK_NAME for p in out.iterdir()):
            raise FlowGTError(f"--out {out} is not empty and holds no flowgt build: choose an empty or new folder")
        return False
    diffs = identity_diff(found, ident)
    if diffs and not overwrite:
        # named by what the recorded config means (settings added since it was written read as that build
        # used them), or as recorded where that reads the same as now (the record lacks a newer setting)
        named = identity_diff(_as_recorded_now(found), ident) or diffs
        raise FlowGTError(f"{out} holds a build with another config ({'; '.join(named)}): pass --overwrite to "
                          "replace it, choose another --out, or rerun with its options")
    return bool(diffs)


def _as_recorded_now(found: dict[str, Any]) -> dict[str, Any]:
    """A found build identity with its config in today's form (:meth:`BuildConfig.from_dict`: settings
    added since it was written get the value that build used), or as found where it does not parse."""
    try:
        return {**found, "config": BuildConfig.from_dict(found["config"]).to_dict()}
    except (FlowGTError, KeyError, TypeError, ValueError):
        return found


def identity_diff(there: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """The settings in which two build identities (config, dataset version, splits) differ, one
    ``"name: value there, value now"`` per setting; config settings by their dotted name in
    :meth:`BuildConfig.to_dict` (``nsweeps``, ``gt.box_margin``, ``codec.uncompressed``)."""
    out = _dict_diff(there.get("config"), now.get("config"), "")
    for key, name in (("dataset_version", "dataset version"), ("splits", "splits"),
                      ("schema_version", "schema version")):
        if there.get(key) != now.get(key):
            out.append(f"{name}: {there.get(key)!r} there, {now.get(key)!r} now")
    return out


def _dict_diff(there: Any, now: Any, prefix: str) -> list[str]:
    if isinstance(there, dict) and isinstance(now, dict):
        keys = list(now) + [k for k in there if k not in now]
        return [d for k in keys for d in _dict_diff(there.get(k), now.get(k), f"{prefix}{k}.")]
    if there == now:
        return []
    return [f"{prefix[:-1] or 'config'}: {there!r} there, {now!r} now"]


def _remove_build(out: Path) -> None:
    """Remove what a build (and its GT database) holds in ``out``; other files and the lock stay. The
    files that say which config the folder holds go last: interrupted, the folder still reads as the
    old build, which ``overwrite`` replaces again."""
    from nusc_flowgt.gtdb.build import OLD_DIR, TMP_DIR
    from nusc_flowgt.gtdb.store import GTDB_DIR

    for name in ("infos", "shards", GTDB_DIR, TMP_DIR, OLD_DIR, PARTIAL_DIR, MANIFEST_NAME):
        remove_path(out / name)


@dataclass(frozen=True)
class ShardKey:
    """What a scene's finished shard depends on besides the config: a shard is reused only if these match.

    Attributes:
        skip: tokens of the scene's samples skipped (bad input files), in scene order.
        input_bytes: bytes of the ``.pcd.bin`` files its samples read.
        software: versions of the packages that wrote it (:func:`nusc_flowgt.build.manifest._software`).
    """

    skip: tuple[str, ...]
    input_bytes: int
    software: dict[str, str]

    def to_json(self) -> dict[str, Any]:
        """The fields as a journal line records them."""
        return {"skip": list(self.skip), "input_bytes": self.input_bytes, "software": self.software}


@dataclass(frozen=True)
class JournalEntry:
    """A finished shard as the resume journal (or a finished build's manifest) records it; the fields
    other than ``scene`` and ``digest`` hold what was recorded, of any JSON type.

    Attributes:
        scene: scene name. digest: the shard file's :data:`~nusc_flowgt.schema.DIGEST`.
        skip, input_bytes, software: as :class:`ShardKey` when it was written.
    """

    scene: str
    digest: str
    skip: Any
    input_bytes: Any
    software: Any

    @classmethod
    def from_json(cls, e: Any) -> "JournalEntry":
        """From one journal line (raises ``KeyError`` / ``TypeError`` on a torn or foreign one)."""
        if not isinstance(e, dict):
            raise TypeError("not a journal entry")
        return cls(scene=e["scene"], digest=e[DIGEST], skip=e.get("skip"), input_bytes=e.get("input_bytes"),
                   software=e.get("software"))

    @classmethod
    def finished(cls, scene: str, digest: str, key: ShardKey) -> "JournalEntry":
        """The entry of a shard just written with ``key``."""
        k = key.to_json()
        return cls(scene=scene, digest=digest, skip=k["skip"], input_bytes=k["input_bytes"], software=k["software"])

    def matches(self, key: ShardKey) -> bool:
        """Whether the shard was written with the same :class:`ShardKey`."""
        return all(getattr(self, k) == v for k, v in key.to_json().items())

    def to_json(self) -> dict[str, Any]:
        """The journal line's fields (written with sorted keys)."""
        return {"scene": self.scene, DIGEST: self.digest, "skip": self.skip, "input_bytes": self.input_bytes,
                "software": self.software}


class BuildJournal:
    """The unfinished state of a build in ``out/.flowgt-partial``: ``state.json`` (the identity of the
    build being written, so that a rerun recognises it) and ``journal.jsonl`` (one line per finished
    shard, fsynced, so that ``resume`` reuses the shards finished before an interruption).

    Args:
        out: the build's output folder (locked by the caller).
    """

    def __init__(self, out: Path) -> None:
        self.out = out
        self.partial = out / PARTIAL_DIR
        self.path = self.partial / "journal.jsonl"

    def recorded(self) -> dict[str, JournalEntry]:
        """Scene -> the shards recorded as finished: by the manifest of a finished build, then by the
        journal of an unfinished one (later lines win; a torn last line is ignored)."""
        done: dict[str, JournalEntry] = {}
        old = _read_json(self.out / MANIFEST_NAME)
        if isinstance(old, dict):
            for e in old.get("shards", []):
                done[e["scene"]] = JournalEntry(scene=e["scene"], digest=e[DIGEST], skip=e.get("skip", []),
                                                input_bytes=e.get("input_bytes"), software=old.get("software"))
        if self.path.is_file():
            for line in self.path.read_text(encoding="utf-8").splitlines():
                try:
                    entry = JournalEntry.from_json(json.loads(line))
                    done[entry.scene] = entry
                except (ValueError, KeyError, TypeError):
                    continue  # a torn last line of a killed build
        return done

    def start(self, ident: dict[str, Any], done: dict[str, JournalEntry], resume: bool) -> None:
        """Mark ``out`` as an unfinished build of identity ``ident`` (the first write of a build): the
        state, no manifest, empty ``shards/`` and ``infos/`` temporaries, and the journal holding ``done``
        (without ``resume`` the old state is removed first)."""
        if not resume:
            remove_path(self.partial)
        self.partial.mkdir(parents=True, exist_ok=True)
        write_atomic(self.partial / "state.json", json.dumps(ident, sort_keys=True, indent=2).encode())
        remove_path(self.out / MANIFEST_NAME)
        (self.out / "shards").mkdir(exist_ok=True)
        (self.out / "infos").mkdir(exist_ok=True)
        for stale in list((self.out / "shards").glob(".tmp-*")) + list((self.out / "infos").glob(".tmp-*")):
            remove_path(stale)
        self.path.write_text("".join(json.dumps(e.to_json(), sort_keys=True) + "\n" for e in done.values()),
                             encoding="utf-8")

    def append(self, entry: JournalEntry) -> None:
        """Record a finished shard (fsynced: it survives a crash right after)."""
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry.to_json(), sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def finish(self) -> None:
        """Remove the unfinished state (after the manifest is written)."""
        remove_path(self.partial)
