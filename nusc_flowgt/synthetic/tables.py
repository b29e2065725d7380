"""nuScenes v1.0 table records for the synthetic world, and byte-stable writers (JSON, npz, PNG).

Tokens are the first 32 hex digits of a SHA-256 of a namespace and the record's identity, so the
same seed and options give the same tokens (and bytes) whatever the order or number of workers.
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from nusc_flowgt._types import NDArrayAny, NDArrayF64
from nusc_flowgt.synthetic.catalog import ATTRIBUTES, CATEGORIES, VISIBILITIES

Record = dict[str, Any]

#: The 13 tables of a nuScenes v1.0 release, in the devkit's load order.
TABLE_NAMES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)

#: LIDAR_TOP mounting, nuScenes-like: 0.94 m ahead of the rear axle, 1.84 m up, about -90 deg yaw
#: with a small mounting tilt. Rotation is ``(w, x, y, z)``.
LIDAR_TRANSLATION: tuple[float, float, float] = (0.943713, 0.0, 1.84023)
LIDAR_YAW_PITCH_ROLL_DEG: tuple[float, float, float] = (-90.0, 0.6, -0.9)


def make_token(*parts: object) -> str:
    """A 32-hex-digit token from the identity of a record (stable across runs and processes)."""
    text = "\x1f".join(str(p) for p in parts)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:32]


def category_token(name: str) -> str:
    """Token of a category (the same in every synthetic dataset)."""
    return make_token("category", name)


def attribute_token(name: str) -> str:
    """Token of an attribute (the same in every synthetic dataset)."""
    return make_token("attribute", name)


def sensor_token(channel: str) -> str:
    """Token of a sensor (the same in every synthetic dataset)."""
    return make_token("sensor", channel)


def fixed_tables() -> dict[str, list[Record]]:
    """The tables that do not depend on the scenes: category, attribute, visibility, sensor."""
    return {
        "category": [{"token": category_token(n), "name": n, "description": d} for n, d in CATEGORIES],
        "attribute": [{"token": attribute_token(n), "name": n, "description": d} for n, d in ATTRIBUTES],
        "visibility": [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITIES],
        "sensor": [{"token": sensor_token("LIDAR_TOP"), "channel": "LIDAR_TOP", "modality": "lidar"}],
    }


def visibility_token(fraction: float) -> str:
    """Official visibility token (``"1"``..``"4"``) of the visible fraction of an object (0..1)."""
    if fraction <= 0.4:
        return "1"
    if fraction <= 0.6:
        return "2"
    if fraction <= 0.8:
        return "3"
    return "4"


def attribute_name(category: str, speed: float, parked: bool, rider: bool) -> str:
    """The nuScenes attribute consistent with an object's motion (``""`` for none).

    Vehicles: ``vehicle.parked`` if parked for the scene, else ``vehicle.moving`` above 0.2 m/s,
    else ``vehicle.stopped``; bicycles/motorcycles: ``cycle.with_rider``/``without_rider``;
    pedestrians: ``pedestrian.moving`` above 0.2 m/s, else ``pedestrian.standing``; none for
    movable and static objects.
    """
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider" if rider else "cycle.without_rider"
    if category.startswith("vehicle."):
        if parked:
            return "vehicle.parked"
        return "vehicle.moving" if speed > 0.2 else "vehicle.stopped"
    if category.startswith("human.pedestrian."):
        return "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
    return ""


def chain(records: Sequence[Record]) -> None:
    """Set ``prev``/``next`` of records that form one time-ordered chain (in place)."""
    for i, r in enumerate(records):
        r["prev"] = records[i - 1]["token"] if i > 0 else ""
        r["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""


def floats(a: Iterable[float]) -> list[float]:
    """A JSON-ready list of Python floats (exact float64 values; ``json`` writes the shortest repr)."""
    return [float(x) for x in a]


# ----------------------------------------------------------------------------------------------
# Writers (the only I/O here)
# ----------------------------------------------------------------------------------------------
def write_table(path: Path, records: Sequence[Mapping[str, Any]]) -> None:
    """Write one table as JSON: sorted keys, ``indent=0``, ASCII (byte-stable)."""
    text = json.dumps(list(records), indent=0, sort_keys=True, ensure_ascii=True, allow_nan=False)
    path.write_text(text + "\n", encoding="ascii")


def write_json(path: Path, obj: Any) -> None:
    """Write a small JSON document with sorted keys and 2-space indentation (byte-stable)."""
    path.write_text(json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=True) + "\n", encoding="ascii")


def write_npz(path: Path, arrays: Mapping[str, NDArrayAny]) -> None:
    """Write a compressed ``.npz`` that ``np.load(path)`` reads, byte-identical for equal arrays.

    ``numpy.savez_compressed`` stamps the current time into the zip entries; this writer uses a
    fixed date and the given key order instead. No object arrays (no pickles).
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            arr = np.asarray(arr)
            if arr.dtype.hasobject:
                raise ValueError(f"{name}: object arrays are not allowed in the truth file")
            buf = io.BytesIO()
            # numpy 1.x stubs declare np.lib.format.write_array without annotations
            np.lib.format.write_array(buf, np.ascontiguousarray(arr),  # type: ignore[no-untyped-call]
                                      allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=1)


def write_map_png(path: Path, size_px: tuple[int, int], tiles: Sequence[tuple[int, int, list[NDArrayF64]]],
                  tile_px: int, resolution: float) -> None:
    """Write a binary semantic-prior map (255 = road and sidewalk) as an 8-bit PNG.

    The devkit's ``MapMask`` convention: pixel ``(col, row)`` covers global
    ``x = col * resolution``, ``y = (height - row) * resolution``.

    Args:
        path: output file.
        size_px: ``(width, height)`` of the whole map in pixels.
        tiles: ``(tile_col, tile_row_from_bottom, polygons)``; each polygon ``(K, 2)`` in global
            metres, drawn clipped to its tile.
        tile_px: tile side in pixels.
        resolution: metres per pixel.
    """
    from PIL import Image, ImageDraw

    width, height = size_px
    img = Image.new("L", (width, height), 0)
    for tc, tr, polys in tiles:
        tile = Image.new("L", (tile_px, tile_px), 0)
        draw = ImageDraw.Draw(tile)
        x0 = tc * tile_px * resolution
        y_top = (tr + 1) * tile_px * resolution
        for poly in polys:
            px = (poly[:, 0] - x0) / resolution
            py = (y_top - poly[:, 1]) / resolution
            draw.polygon([(float(a), float(b)) for a, b in zip(px, py)], fill=255)
        img.paste(tile, (tc * tile_px, height - (tr + 1) * tile_px))
    img.save(path, format="PNG", optimize=False, compress_level=6)
