"""Validating a GT database (``flowgt validate``): schema, checksums, counts and content.

Each step returns problems, one line each with the path relative to the build folder; a step runs only
when the steps before it found nothing (a later check on a damaged file would only repeat the cause).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nusc_flowgt.gtdb.reader import mmap_point_arrays, SegmentedArray
from nusc_flowgt.gtdb.store import (FLOW_CHECK_TOL_M, GTDB_DIR, GTDB_FORMAT, INDEX_NAME, MANIFEST_NAME, POINTS_NAME,
                                    column_numpy, gtdb_arrays, gtdb_dir, index_arrow_schema)
from nusc_flowgt.schema import (DIGEST, SCHEMA_VERSION, file_digest, json_field_problems, load_schema,
                                open_zipped_group, read_json_object)

_REL = GTDB_DIR


def validate_gtdb(out: Path | str) -> list[str]:
    """Check ``OUT/gtdb`` against ``data_schema/v3/gtdb.json``, its manifest's checksums and counts,
    and its own consistency (offsets, per-sweep counts, ``flow == motion @ p - p``, memory-mapped
    reads equal zarr's).

    Returns:
        Problems, one line each, paths relative to ``OUT``; empty when the database is valid.
    """
    root = gtdb_dir(out)
    manifest, problems = _check_manifest(root)
    if manifest is None or problems:
        return problems
    problems = _check_files(root, manifest)
    if problems:
        return problems
    k = int(manifest["build"]["nsweeps"])
    table, problems = _read_index(root, k)
    if table is None or problems:
        return problems
    problems, total = _check_index(table, manifest)
    return problems + _check_point_arrays(root, table, k, total, int(manifest["layout"]["shard_rows"]))


def _check_manifest(root: Path) -> tuple[dict[str, Any] | None, list[str]]:
    """The manifest (None if unreadable) and its problems: format, schema version, required fields."""
    manifest, problems = read_json_object(root / MANIFEST_NAME, f"{_REL}/{MANIFEST_NAME}",
                                          f"{_REL}/ holds no finished GT database (rerun flowgt build-gtdb)")
    if manifest is None:
        return None, problems
    if manifest.get("format") != GTDB_FORMAT or manifest.get("schema_version") != SCHEMA_VERSION:
        problems.append(f"{_REL}/{MANIFEST_NAME}: format/schema_version {manifest.get('format')!r}/"
                        f"{manifest.get('schema_version')!r}, expected {GTDB_FORMAT!r}/{SCHEMA_VERSION!r}")
    problems += json_field_problems(manifest, load_schema("gtdb")["manifest_fields"], f"{_REL}/{MANIFEST_NAME}")
    return manifest, problems


def _check_files(root: Path, manifest: dict[str, Any]) -> list[str]:
    """Both data files exist with the size and checksum the manifest records."""
    problems = []
    for name in (INDEX_NAME, POINTS_NAME):
        path, want = root / name, manifest["files"].get(name, {})
        if not path.is_file():
            problems.append(f"{_REL}/{name}: missing")
        elif path.stat().st_size != want.get("bytes") or file_digest(path) != want.get(DIGEST):
            problems.append(f"{_REL}/{name}: size or {DIGEST} checksum differs from the manifest "
                            "(corrupted or replaced)")
    return problems


def _read_index(root: Path, k: int) -> tuple[pa.Table | None, list[str]]:
    """The index table (None if unreadable) and its problems: columns and types against the schema."""
    try:
        table = pq.read_table(root / INDEX_NAME)
    except Exception as err:  # noqa: BLE001 - any read failure is a problem to report
        return None, [f"{_REL}/{INDEX_NAME}: cannot be read as Parquet ({err})"]
    expected = index_arrow_schema(k)
    if table.schema.names != expected.names:
        return None, [f"{_REL}/{INDEX_NAME}: columns {table.schema.names} differ from the schema's {expected.names}"]
    problems = [f"{_REL}/{INDEX_NAME}: column '{fld.name}' has type {table.schema.field(fld.name).type}, schema "
                f"says {fld.type}" for fld in expected if not table.schema.field(fld.name).type.equals(fld.type)]
    return table, problems


def _check_index(table: pa.Table, manifest: dict[str, Any]) -> tuple[list[str], int]:
    """Entry and point counts against the manifest, ``num_points`` and contiguous offsets; and the total points."""
    problems = []
    e = table.num_rows
    nps = column_numpy(table, "num_points_sweep").astype(np.int64)
    num = column_numpy(table, "num_points").astype(np.int64)
    off = column_numpy(table, "point_offset")
    total = int(nps.sum())
    if e != manifest["counts"]["entries"] or total != manifest["counts"]["points"]:
        problems.append(f"{_REL}/{INDEX_NAME}: {e} entries / {total} points, manifest says "
                        f"{manifest['counts']['entries']} / {manifest['counts']['points']}")
    if not np.array_equal(num, nps.sum(axis=1)):
        problems.append(f"{_REL}/{INDEX_NAME}: num_points differs from the sum of num_points_sweep")
    if not np.array_equal(off, np.cumsum(num) - num):
        problems.append(f"{_REL}/{INDEX_NAME}: point_offset is not contiguous over the entries")
    return problems, total


def _check_point_arrays(root: Path, table: pa.Table, k: int, total: int, shard_rows: int) -> list[str]:
    """The point arrays open in zarr with the schema's dtypes and shapes, map into memory, and hold
    what the index says (:func:`_check_points`)."""
    import zarr

    problems: list[str] = []
    opened = open_zipped_group(root / POINTS_NAME, f"{_REL}/{POINTS_NAME}")
    if isinstance(opened, str):
        return [opened]
    store, group = opened
    try:
        arrays: dict[str, Any] = {}
        for spec in gtdb_arrays():
            want_shape = tuple(total if d == "P" else int(d) for d in spec["shape"])
            try:
                # a member named by the schema is an array (cast: a group there fails on .dtype below)
                arr = cast("zarr.Array[Any]", group[spec["name"]])
            except KeyError:
                problems.append(f"{_REL}/{POINTS_NAME}: array '{spec['name']}' missing")
                continue
            if np.dtype(arr.dtype) != np.dtype(spec["dtype"]) or tuple(arr.shape) != want_shape:
                problems.append(f"{_REL}/{POINTS_NAME}: array '{spec['name']}' is {arr.dtype} "
                                f"{tuple(arr.shape)}, schema says {spec['dtype']} {want_shape}")
                continue
            arrays[spec["name"]] = arr
        if problems:
            return problems
        mapped = mmap_point_arrays(root / POINTS_NAME)
        if mapped is None:
            problems.append(f"{_REL}/{POINTS_NAME}: shards are not contiguous uncompressed blocks "
                            "(GTDatabase would read it whole into memory)")
        try:
            problems += _check_points(arrays, mapped[0] if mapped else None, table, k, total, shard_rows)
        except Exception as err:  # noqa: BLE001 - a damaged file is a problem to report, not a crash
            problems.append(f"{_REL}/{POINTS_NAME}: cannot be read ({type(err).__name__}: {err})")
    finally:
        store.close()
    return problems


def _check_points(arrays: dict[str, Any], views: dict[str, SegmentedArray] | None, table: pa.Table,
                  k: int, total: int, step: int) -> list[str]:
    """Content checks of the point arrays, one shard of rows at a time (bounded memory): sorted by
    sweep inside each entry, per-sweep counts, ``flow == motion @ p - p``, memory map == zarr."""
    problems: list[str] = []
    e = table.num_rows
    nps = column_numpy(table, "num_points_sweep").astype(np.int64)
    ends = np.cumsum(nps.sum(axis=1))
    motion = column_numpy(table, "motion").reshape(e, k, 4, 4).astype(np.float64)
    motion_valid = column_numpy(table, "motion_valid")
    counts = np.zeros(e * k, np.int64)
    last_key = -1
    worst = 0.0
    mismatched: set[str] = set()
    for a in range(0, total, max(step, 1)):
        b = min(total, a + step)
        data = {name: np.asarray(arr[a:b]) for name, arr in arrays.items()}
        if views is not None:
            rows = np.arange(a, b)
            mismatched |= {n for n, ref in data.items() if not np.array_equal(views[n].take(rows), ref)}
        entry = np.searchsorted(ends, np.arange(a, b), side="right")
        sw = data["sweep_index"].astype(np.int64)
        if sw.max() >= k:
            return problems + [f"{_REL}/{POINTS_NAME}: sweep_index >= K ({k})"]
        key = entry * k + sw
        if key[0] < last_key or np.any(np.diff(key) < 0):
            return problems + [f"{_REL}/{POINTS_NAME}: points are not sorted by sweep inside an entry"]
        last_key = int(key[-1])
        counts += np.bincount(key, minlength=e * k)
        t = motion[entry, sw]
        p = data["xyz"].astype(np.float64)
        f = np.einsum("nij,nj->ni", t[:, :3, :3], p) + t[:, :3, 3] - p
        ok = motion_valid[entry, sw] & data["flow_valid"]
        if ok.any():
            worst = max(worst, float(np.abs(f - data["flow"])[ok].max()))
    if not np.array_equal(counts.reshape(e, k), nps):
        problems.append(f"{_REL}/{POINTS_NAME}: per-sweep point counts differ from num_points_sweep")
    if worst > FLOW_CHECK_TOL_M:
        problems.append(f"{_REL}/{POINTS_NAME}: stored flow differs from motion @ p - p by up to {worst:.4f} m")
    for name in sorted(mismatched):
        problems.append(f"{_REL}/{POINTS_NAME}: memory-mapped '{name}' differs from zarr's reading")
    return problems


__all__ = ["validate_gtdb"]
