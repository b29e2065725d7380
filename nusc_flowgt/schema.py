"""The versioned description of a build (``data_schema/v3/*.json``) and the build validator.

The JSON files under ``data_schema/v<SCHEMA_VERSION>/`` (installed as the package
``nusc_flowgt.data_schema``, read with :mod:`importlib.resources`) are the one home of every column and
array a build writes (name, dtype, shape, units, frame, meaning). The writers in
:mod:`nusc_flowgt.io` and :mod:`nusc_flowgt.build` take their Arrow schema and Zarr dtypes from
here, and :func:`validate_build` checks a build against the same files and against the checksums
of its manifest.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.resources
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Final, Iterator

import numpy as np
import pyarrow as pa

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

    import xxhash
    import zarr
    import zarr.storage

SCHEMA_VERSION = "3"
MANIFEST_NAME = "manifest.json"
SHARD_FORMAT = "flowgt-shard"
BUILD_FORMAT = "flowgt-build"

_PRIMITIVES: dict[str, pa.DataType] = {
    "string": pa.string(), "bool": pa.bool_(), "uint8": pa.uint8(), "int16": pa.int16(),
    "int32": pa.int32(), "int64": pa.int64(), "float32": pa.float32(), "float64": pa.float64(),
}


def schema_dir() -> Traversable:
    """The folder of this schema version's JSON files, from the installed package ``nusc_flowgt.data_schema``.

    In a source checkout that was not installed (no package of that name) it is the checkout's
    top-level ``data_schema/``, the same files.
    """
    try:
        root: Traversable = importlib.resources.files("nusc_flowgt.data_schema")
    except ModuleNotFoundError:
        root = Path(__file__).resolve().parent.parent / "data_schema"
    return root / f"v{SCHEMA_VERSION}"


@functools.lru_cache(maxsize=None)
def load_schema(name: str) -> dict[str, Any]:
    """The parsed ``data_schema/v3/<name>.json`` (``infos``, ``shard``, ``manifest`` or ``gtdb``)."""
    path = schema_dir() / f"{name}.json"
    if not path.is_file():
        raise RuntimeError(f"{path} is missing: the nusc_flowgt installation is incomplete; reinstall the package")
    spec: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    if spec.get("schema_version") != SCHEMA_VERSION:
        raise RuntimeError(f"{path} has schema_version {spec.get('schema_version')!r}, expected {SCHEMA_VERSION}")
    return spec


def arrow_type(type_str: str) -> pa.DataType:
    """Arrow type of a schema type string: a primitive, ``list<T>`` or ``fixed_size_list<T,n>``."""
    s = type_str.replace(" ", "")
    if s in _PRIMITIVES:
        return _PRIMITIVES[s]
    m = re.fullmatch(r"list<(.+)>", s)
    if m and not s.startswith("fixed"):
        return pa.list_(arrow_type(m.group(1)))
    m = re.fullmatch(r"fixed_size_list<(.+),(\d+)>", s)
    if m:
        return pa.list_(arrow_type(m.group(1)), int(m.group(2)))
    raise ValueError(f"unknown schema type {type_str!r}")


@functools.lru_cache(maxsize=None)
def infos_arrow_schema() -> pa.Schema:
    """The Arrow schema of ``infos/<split>.parquet`` (columns in schema order, schema version in metadata)."""
    spec = load_schema("infos")
    fields = [pa.field(c["name"], arrow_type(c["type"]), nullable=False) for c in spec["columns"]]
    return pa.schema(fields, metadata={b"flowgt_schema_version": SCHEMA_VERSION.encode()})


def shard_arrays(group: str | None = None) -> list[dict[str, Any]]:
    """The shard's array specs (optionally those of one ``group``: ``point``, ``instance``, ``sample``)."""
    return [a for a in load_schema("shard")["arrays"] if group is None or a["group"] == group]


def array_shape(spec: dict[str, Any], sizes: dict[str, int]) -> tuple[int, ...]:
    """Concrete shape of an array spec, symbols (``N``, ``I``, ``P``, ``K``) replaced from ``sizes``."""
    return tuple(int(sizes[d]) if isinstance(d, str) else int(d) for d in spec["shape"])


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no spaces: the text that ``config_sha256`` hashes."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


#: The checksum of every file a build lists (manifest field name): XXH3 128-bit, 32 hex digits, the
#: same as ``xxh128sum`` prints. Non-cryptographic: it detects corrupted, truncated or swapped
#: files at about 7 GB/s (sha256 runs at about 1.5 GB/s and was a tenth of the build's time).
DIGEST: Final[str] = "xxh3_128"


def new_digest() -> xxhash.xxh3_128:
    """A fresh :data:`DIGEST` hasher (``update(bytes)``, ``hexdigest()``)."""
    import xxhash

    return xxhash.xxh3_128()


def file_digest(path: Path, bufsize: int = 1 << 22) -> str:
    """:data:`DIGEST` of a file's bytes, hex."""
    h = new_digest()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------- validation

_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "string": (str,), "integer": (int,), "number": (int, float), "boolean": (bool,),
    "object": (dict,), "array": (list,),
}


def _json_type_ok(value: Any, type_name: str) -> bool:
    if type_name == "integer" and isinstance(value, bool):
        return False
    return isinstance(value, _JSON_TYPES[type_name])


def json_field_problems(obj: dict[str, Any], fields: list[dict[str, Any]], label: str) -> list[str]:
    """Every field of a JSON schema field list (``name`` dotted, ``a[].b`` for array items, ``type``) is
    present in ``obj`` with its JSON type; a field marked ``"optional": true`` (one added after files
    without it were written; its ``meaning`` says what its absence means) is checked only where present.
    Problems are prefixed with ``label`` (e.g. the file name)."""
    problems = []
    for fld in fields:
        name, typ = fld["name"], fld["type"]
        if "[]." in name:
            arr_name, key = name.split("[].", 1)
            for i, item in enumerate(_dig(obj, arr_name) or []):
                if not isinstance(item, dict) or key not in item:
                    problems.append(f"{label}: {arr_name}[{i}] lacks '{key}'")
                elif not _json_type_ok(item[key], typ):
                    problems.append(f"{label}: {arr_name}[{i}].{key} should be a JSON {typ}")
            continue
        value = _dig(obj, name)
        if value is None:
            if not fld.get("optional", False):
                problems.append(f"{label}: missing field '{name}'")
        elif not _json_type_ok(value, typ):
            problems.append(f"{label}: field '{name}' should be a JSON {typ}, got {type(value).__name__}")
    return problems


def read_json_object(path: Path, label: str, missing: str) -> tuple[dict[str, Any] | None, list[str]]:
    """Read a manifest-like JSON object: ``(obj, [])``, or ``(None, [one problem])`` where the file is
    missing (``missing`` says what that means), unreadable or not a JSON object."""
    if not path.is_file():
        return None, [f"{label}: missing; {missing}"]
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        return None, [f"{label}: cannot be read as JSON ({err})"]
    if not isinstance(obj, dict):
        return None, [f"{label}: not a JSON object"]
    return obj, []


def _dig(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(obj, dict) or part not in obj:
            return None
        obj = obj[part]
    return obj


def _check_parquet(path: Path, entry: dict[str, Any]) -> tuple[list[str], Any]:
    import pyarrow.parquet as pq

    problems: list[str] = []
    rel = entry.get("path", "?")
    try:
        table = pq.read_table(path)
    except Exception as err:  # noqa: BLE001 - any read failure is a problem to report
        return [f"{rel}: cannot be read as Parquet ({err})"], None
    expected = infos_arrow_schema()
    names = table.schema.names
    if names != expected.names:
        missing = [n for n in expected.names if n not in names]
        extra = [n for n in names if n not in expected.names]
        problems.append(f"{rel}: columns differ from the schema (missing {missing}, unexpected {extra})")
    for fld in expected:
        if fld.name in names and not table.schema.field(fld.name).type.equals(fld.type):
            problems.append(f"{rel}: column '{fld.name}' has type {table.schema.field(fld.name).type}, "
                            f"schema says {fld.type}")
    if table.num_rows != entry.get("samples"):
        problems.append(f"{rel}: {table.num_rows} rows, manifest says {entry.get('samples')}")
    return problems, table


def _check_classes(table: Any, rel: str) -> list[str]:
    """The per-instance ``gt_names`` and ``category`` of an infos table: one of each per instance, and each
    class the detection class of its category, ``ignore`` where it has none (at most one problem per kind)."""
    from nusc_flowgt.constants import detection_class

    problems: list[str] = []
    rows = table.select(["token", "instance_count", "gt_names", "category"]).to_pylist()
    short = next((r for r in rows if not len(r["gt_names"]) == len(r["category"]) == r["instance_count"]), None)
    if short is not None:
        problems.append(f"{rel}: sample {short['token']} has {short['instance_count']} instances but "
                        f"{len(short['gt_names'])} gt_names and {len(short['category'])} categories")
    for r in rows:
        bad = [(c, n) for c, n in zip(r["category"], r["gt_names"]) if detection_class(c) != n]
        if bad:
            c, n = bad[0]
            problems.append(f"{rel}: sample {r['token']}: an instance of category {c!r} has class {n!r}, "
                            f"expected {detection_class(c)!r}")
            break
    return problems


def open_zipped_group(path: Path, rel: str) -> tuple["zarr.storage.ZipStore", "zarr.Group"] | str:
    """``path`` opened read-only as a zipped Zarr group (the store to close, the group), or the
    problem line (``rel: cannot be opened ...``) when it cannot be."""
    import zarr
    import zarr.storage

    try:
        store = zarr.storage.ZipStore(path, mode="r")
        return store, zarr.open_group(store, mode="r")
    except Exception as err:  # noqa: BLE001 - any failure is a problem to report
        return f"{rel}: cannot be opened as a zipped Zarr group ({err})"


def _check_shard(out: Path, entry: dict[str, Any], nsweeps: int, rows: list[dict[str, Any]]) -> list[str]:
    import zarr

    rel = entry["path"]
    problems: list[str] = []
    opened = open_zipped_group(out / rel, rel)
    if isinstance(opened, str):
        return [opened]
    store, group = opened
    try:
        attrs: dict[str, Any] = dict(group.attrs)     # values checked against the schema just below
        if attrs.get("format") != SHARD_FORMAT or attrs.get("schema_version") != SCHEMA_VERSION:
            problems.append(f"{rel}: attributes format/schema_version are {attrs.get('format')!r}/"
                            f"{attrs.get('schema_version')!r}, expected {SHARD_FORMAT!r}/{SCHEMA_VERSION!r}")
        for a in load_schema("shard")["attributes"]:
            if a["name"] not in attrs or not _json_type_ok(attrs[a["name"]], a["type"]):
                problems.append(f"{rel}: attribute '{a['name']}' missing or not a JSON {a['type']}")
        sizes = {"N": entry.get("points", -1), "I": entry.get("instances", -1),
                 "P": entry.get("samples", -1), "K": nsweeps}
        arrays: dict[str, Any] = {}
        for spec in shard_arrays():
            name = spec["name"]
            try:
                arr = group[name]
            except KeyError:
                problems.append(f"{rel}: array '{name}' missing")
                continue
            if not isinstance(arr, zarr.Array):
                problems.append(f"{rel}: '{name}' is a group, schema says an array")
                continue
            arrays[name] = arr
            if np.dtype(arr.dtype) != np.dtype(spec["dtype"]):
                problems.append(f"{rel}: array '{name}' has dtype {arr.dtype}, schema says {spec['dtype']}")
            want = array_shape(spec, sizes)
            if tuple(arr.shape) != want:
                problems.append(f"{rel}: array '{name}' has shape {tuple(arr.shape)}, expected {want}")
        if problems:
            return problems
        # Per-sample layout: contiguous, covering every row, matching the infos rows.
        p_off, p_cnt = arrays["point_offset"][:], arrays["point_count"][:]
        i_off, i_cnt = arrays["instance_offset"][:], arrays["instance_count"][:]
        for off, cnt, total, what in ((p_off, p_cnt, sizes["N"], "point"), (i_off, i_cnt, sizes["I"], "instance")):
            starts = np.concatenate([[0], np.cumsum(cnt)[:-1]]) if len(cnt) else np.zeros(0, np.int64)
            if not np.array_equal(off, starts) or int(cnt.sum()) != total:
                problems.append(f"{rel}: {what}_offset/{what}_count are not contiguous over the {total} rows")
        tokens = attrs.get("sample_tokens", [])
        if len(tokens) != sizes["P"]:
            problems.append(f"{rel}: {len(tokens)} sample_tokens, manifest says {sizes['P']} samples")
        for row in rows:
            si = row["shard_sample_index"]
            if not 0 <= si < len(tokens) or tokens[si] != row["token"]:
                problems.append(f"{rel}: infos row of sample {row['token']} points at shard sample {si}, "
                                "which is another sample")
                continue
            if (row["point_offset"], row["point_count"], row["instance_offset"], row["instance_count"]) != (
                    int(p_off[si]), int(p_cnt[si]), int(i_off[si]), int(i_cnt[si])):
                problems.append(f"{rel}: offsets/counts of sample {row['token']} differ between infos and shard")
        if len(rows) != len(tokens):
            problems.append(f"{rel}: {len(tokens)} samples in the shard but {len(rows)} infos rows point at it")
    finally:
        store.close()
    return problems


def validate_build(out: Path | str, *, deep: bool = True,
                   progress: Callable[[int, int], None] | None = None) -> list[str]:
    """Check a build folder against ``data_schema/`` and its manifest's checksums and counts.

    The steps, in order: the manifest itself (:func:`_manifest_problems`; nothing else is checked
    when it fails), the infos files (:func:`_check_infos`), the manifest's counts against its
    entries and the infos rows (:func:`_count_problems`), the shard files (:func:`_check_shards`),
    files in ``shards/`` and ``infos/`` the manifest does not list (:func:`_unlisted_files`).

    Args:
        out: the build folder (holding ``manifest.json``).
        deep: also open every shard and check arrays, dtypes, shapes and per-sample offsets.
        progress: called as ``progress(files_checked, files_listed)`` (infos and shards).

    Returns:
        Human-readable problems, one per line (relative paths); empty when the build is valid.
    """
    out = Path(out)
    manifest, problems = _manifest_problems(out)
    if manifest is None or problems:
        return problems
    config = manifest["config"]
    if manifest["config_sha256"] != hashlib.sha256(canonical_json(config).encode()).hexdigest():
        problems.append(f"{MANIFEST_NAME}: config_sha256 does not match config")
    nsweeps = int(config.get("nsweeps", -1))
    files = _FileProgress(len(manifest["infos"]) + len(manifest["shards"]), progress)
    infos_problems, rows_by_shard, n_rows = _check_infos(out, manifest, files)
    problems += infos_problems
    problems += _count_problems(manifest, rows_by_shard, n_rows, problems)
    problems += _check_shards(out, manifest, files, nsweeps, rows_by_shard, deep)
    problems += _unlisted_files(out, manifest)
    return problems


def _manifest_problems(out: Path) -> tuple[dict[str, Any] | None, list[str]]:
    """The build's manifest and the problems of the manifest itself: unreadable (then None), a field
    missing or of the wrong JSON type, another format or schema version."""
    manifest, problems = read_json_object(out / MANIFEST_NAME, MANIFEST_NAME,
                                          f"{out.name} is not a finished flowgt build")
    if manifest is None:
        return None, problems
    problems = json_field_problems(manifest, load_schema("manifest")["fields"], "manifest")
    if manifest.get("format") != BUILD_FORMAT:
        problems.append(f"{MANIFEST_NAME}: format is {manifest.get('format')!r}, expected {BUILD_FORMAT!r}")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        problems.append(f"{MANIFEST_NAME}: schema_version {manifest.get('schema_version')!r}, "
                        f"this software reads {SCHEMA_VERSION!r}: rebuild it with `flowgt build-infos ... "
                        f"--out {out} --overwrite`")
    return manifest, problems


class _FileProgress:
    """The ``progress`` of :func:`validate_build`: told ``(0, total)`` at once, then ``(checked, total)``
    as the check of each file listed in the manifest ends."""

    def __init__(self, total: int, progress: Callable[[int, int], None] | None) -> None:
        self.total, self.checked, self.progress = total, 0, progress
        if progress is not None:
            progress(0, total)

    def each(self, entries: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        """The entries; ``progress`` is told as each one's check ends."""
        for entry in entries:
            yield entry
            self.checked += 1
            if self.progress is not None:
                self.progress(self.checked, self.total)


def _check_infos(out: Path, manifest: dict[str, Any], files: _FileProgress
                 ) -> tuple[list[str], dict[str, list[dict[str, Any]]], int]:
    """The infos files of the manifest: present, checksum, Parquet schema, row count, classes, split of
    each row. Returns the problems, the readable files' rows by shard (``token``, ``split``, ``shard``,
    ``shard_sample_index`` and the offsets / counts) and the number of rows read."""
    problems: list[str] = []
    rows_by_shard: dict[str, list[dict[str, Any]]] = {}
    n_rows = 0
    for entry in files.each(manifest["infos"]):
        path = out / entry["path"]
        if not path.is_file():
            problems.append(f"{entry['path']}: missing")
            continue
        if file_digest(path) != entry[DIGEST]:
            problems.append(f"{entry['path']}: {DIGEST} checksum differs from the manifest (file changed or corrupted)")
        pq_problems, table = _check_parquet(path, entry)
        problems += pq_problems
        if table is None or pq_problems:
            continue
        n_rows += table.num_rows
        problems += _check_classes(table, entry["path"])
        cols = table.select(["token", "split", "shard", "shard_sample_index", "point_offset", "point_count",
                             "instance_offset", "instance_count"]).to_pylist()
        for row in cols:
            if row["split"] != entry["split"]:
                problems.append(f"{entry['path']}: row of sample {row['token']} has split {row['split']!r}")
            rows_by_shard.setdefault(row["shard"], []).append(row)
    return problems, rows_by_shard, n_rows


def _count_problems(manifest: dict[str, Any], rows_by_shard: dict[str, list[dict[str, Any]]], n_rows: int,
                    found: list[str]) -> list[str]:
    """The manifest's splits and ``counts`` against its entries, and the shards the infos rows point at
    against those it lists. ``counts.samples`` is checked against the ``n_rows`` infos rows only where
    the problems ``found`` so far name no infos file (otherwise the rows are short for that reason)."""
    problems: list[str] = []
    counts = manifest["counts"]
    if sorted(manifest["splits"]) != sorted(e["split"] for e in manifest["infos"]):
        problems.append(f"{MANIFEST_NAME}: splits {manifest['splits']} differ from the infos entries")
    shard_paths = {e["path"] for e in manifest["shards"]}
    for rel in sorted(set(rows_by_shard) - shard_paths):
        problems.append(f"infos: rows point at shard {rel}, which the manifest does not list")
    for key, total in (("samples", sum(e["samples"] for e in manifest["shards"])),
                       ("points", sum(e["points"] for e in manifest["shards"])),
                       ("instances", sum(e["instances"] for e in manifest["shards"])),
                       ("shard_bytes", sum(e["bytes"] for e in manifest["shards"])),
                       ("scenes", len(manifest["shards"])),
                       ("skipped_samples", len(manifest["skipped_samples"]))):
        if counts[key] != total:
            problems.append(f"{MANIFEST_NAME}: counts.{key} is {counts[key]}, the entries add up to {total}")
    if n_rows != counts["samples"] and not any("infos" in p or ".parquet" in p for p in found + problems):
        problems.append(f"{MANIFEST_NAME}: counts.samples is {counts['samples']}, the infos hold {n_rows} rows")
    return problems


def _check_shards(out: Path, manifest: dict[str, Any], files: _FileProgress, nsweeps: int,
                  rows_by_shard: dict[str, list[dict[str, Any]]], deep: bool) -> list[str]:
    """The shard files of the manifest: present, size, checksum, and with ``deep`` their contents
    (:func:`_check_shard`, against the infos rows that point at each)."""
    problems: list[str] = []
    for entry in files.each(manifest["shards"]):
        path = out / entry["path"]
        if not path.is_file():
            problems.append(f"{entry['path']}: missing")
            continue
        if path.stat().st_size != entry["bytes"]:
            problems.append(f"{entry['path']}: {path.stat().st_size} bytes, manifest says {entry['bytes']}")
        if file_digest(path) != entry[DIGEST]:
            problems.append(f"{entry['path']}: {DIGEST} checksum differs from the manifest (file changed or corrupted)")
            continue
        if deep:
            problems += _check_shard(out, entry, nsweeps, rows_by_shard.get(entry["path"], []))
    return problems


def _unlisted_files(out: Path, manifest: dict[str, Any]) -> list[str]:
    """Files in ``shards/`` and ``infos/`` that the manifest does not list."""
    listed = {e["path"] for e in manifest["shards"]} | {e["path"] for e in manifest["infos"]}
    problems: list[str] = []
    for sub in ("shards", "infos"):
        for f in sorted((out / sub).glob("*")) if (out / sub).is_dir() else []:
            rel = f"{sub}/{f.name}"
            if rel not in listed:
                problems.append(f"{rel}: not listed in the manifest (left over from another build?)")
    return problems
