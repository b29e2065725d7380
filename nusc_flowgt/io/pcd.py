"""Reading nuScenes LiDAR ``.pcd.bin`` sweeps, and page-cache advice on input files."""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nusc_flowgt._types import NDArrayF32
from nusc_flowgt.constants import PCD_BIN_FIELDS, PCD_BIN_POINT_BYTES
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.io.durable import datasync as _datasync


def read_pcd_bin(path: Path | str, out: NDArrayF32 | None = None) -> NDArrayF32:
    """``(n, 5)`` float32 ``x, y, z, intensity, ring`` of a nuScenes LiDAR ``.pcd.bin`` (sensor frame).

    ``out``: a C-contiguous float32 buffer to read into, reused from file to file (about a quarter faster
    than a new array per file, which pays its page faults again); the rows read are a view of it. At most
    ``out.size // 5`` rows are read: give it a row more than the file should hold to see that it grew.
    """
    if out is None:
        return np.fromfile(path, dtype=np.float32).reshape(-1, PCD_BIN_FIELDS)
    view = out.reshape(-1).data.cast("B")
    cap = view.nbytes - view.nbytes % PCD_BIN_POINT_BYTES
    got = 0
    with open(path, "rb", buffering=0) as f:
        while got < cap:
            n = f.readinto(view[got:cap])
            if not n:
                break
            got += n
    if got % PCD_BIN_POINT_BYTES:
        raise FlowGTError(f"{path}: {got} bytes read, not a whole number of {PCD_BIN_POINT_BYTES}-byte points "
                          "(truncated, or changed while it was read); restore the file and rerun")
    return out.reshape(-1)[:got // out.itemsize].reshape(-1, PCD_BIN_FIELDS)


def advise_files(paths: Sequence[str | os.PathLike[str]], advice: int, datasync: bool = False) -> None:
    """``posix_fadvise(advice)`` on whole files (after ``fdatasync`` with ``datasync``); a no-op where
    unsupported, and files that cannot be opened or advised are skipped."""
    if not hasattr(os, "posix_fadvise"):
        return
    for p in paths:
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError:
            continue
        try:
            if datasync:
                _datasync(fd)
            os.posix_fadvise(fd, 0, 0, advice)
        except OSError:
            pass
        finally:
            os.close(fd)


def prefetch(paths: Sequence[str | os.PathLike[str]]) -> None:
    """Ask the OS to start reading files into the page cache now (``POSIX_FADV_WILLNEED``), so that
    reading them later does not wait for the disk."""
    if hasattr(os, "POSIX_FADV_WILLNEED"):
        advise_files(paths, os.POSIX_FADV_WILLNEED)
