"""Durable writes: a file made durable behind its writer (:class:`BackgroundSync`, :class:`SyncedWriter`),
atomic whole-file writes (temporary name, fsync, rename) and removal of build outputs."""
from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path
from typing import Any, Final

import pyarrow as pa
import pyarrow.parquet as pq


#: Bytes written between two background ``fdatasync`` calls of a shard (:class:`BackgroundSync`).
SYNC_BYTES: Final[int] = 8 << 20


def datasync(fd: int) -> None:
    """``fdatasync`` where the OS has it (not macOS), else ``fsync``."""
    getattr(os, "fdatasync", os.fsync)(fd)


class BackgroundSync:
    """Makes a file being written durable behind its writer: a thread ``fdatasync``s it up to the
    latest position handed to :meth:`advance`, then drops the synced pages from the page cache
    (``POSIX_FADV_DONTNEED``: they are clean, the build never reads them back).

    Why: the disk's work (on a VM, the host writing the bytes out) then overlaps with the writer's
    computing, and the writer's final ``fsync`` waits only for what came after the last sync instead
    of for the whole shard.
    The thread holds no lock while it syncs (``fdatasync`` releases the GIL) and never touches the
    writer's buffer, only the file descriptor; the writer must flush its buffer before :meth:`advance`.
    """

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._cv = threading.Condition()
        self._target = 0         # bytes handed over (flushed to the OS) so far
        self._synced = 0         # bytes made durable so far
        self._closing = False
        self._error: OSError | None = None
        self._thread = threading.Thread(target=self._run, name="flowgt-shard-sync", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._target == self._synced and not self._closing:
                    self._cv.wait()
                if self._target == self._synced:
                    return
                target = self._target
            try:
                datasync(self._fd)
            except OSError as e:       # raised by close(), in the writer's thread
                with self._cv:
                    self._error = e
                return
            if hasattr(os, "posix_fadvise"):
                try:
                    os.posix_fadvise(self._fd, 0, target, os.POSIX_FADV_DONTNEED)
                except OSError:        # advice only
                    pass
            with self._cv:
                self._synced = target

    def advance(self, pos: int) -> None:
        """Ask for the first ``pos`` bytes (already flushed to the OS) to be made durable."""
        with self._cv:
            self._target = max(self._target, pos)
            self._cv.notify()

    def close(self) -> None:
        """Wait for the thread to sync what it was given and stop; raises the ``OSError`` a sync met."""
        with self._cv:
            self._closing = True
            self._cv.notify()
        self._thread.join()
        if self._error is not None:
            raise self._error


class SyncedWriter:
    """A forward-only binary file made durable behind its writes: every :data:`SYNC_BYTES` written,
    the bytes are flushed to the OS and handed to a :class:`BackgroundSync`, so the final ``fsync``
    (:meth:`close`) waits for the last few MB rather than the whole file. The shards' writer (and the
    I/O floor of ``bench/bench_build.py``, which must write the way the build does).

    Args:
        f: a binary file open for writing, written only through this object from now on.
    """

    def __init__(self, f: Any) -> None:
        self._f = f
        self._pos = 0
        self._handed = 0
        self._sync = BackgroundSync(f.fileno())

    def write(self, data: Any) -> int:
        self._f.write(data)
        n = memoryview(data).nbytes
        self._pos += n
        if self._pos - self._handed >= SYNC_BYTES:
            self._f.flush()
            self._sync.advance(self._pos)
            self._handed = self._pos
        return n

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        """Flush, wait for the background sync, ``fsync`` the rest and close the file (the sync thread
        is stopped and the file closed whatever fails). An ``OSError`` of the syncs names the file."""
        try:
            try:
                self._f.flush()
            finally:
                self._sync.close()
            os.fsync(self._f.fileno())
        except OSError as e:
            if e.filename is None:
                raise OSError(e.errno, e.strerror, getattr(self._f, "name", None)) from e
            raise
        finally:
            self._f.close()

    def abort(self) -> None:
        """Stop the background sync (errors ignored: the file is being given up) and close the file."""
        try:
            self._sync.close()
        except OSError:
            pass
        finally:
            self._f.close()


def remove_path(p: Path) -> None:
    """Remove a file or folder if it exists."""
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists() or p.is_symlink():
        p.unlink()


def fsync_dir(path: Path) -> None:
    """fsync a folder so a rename inside it is durable (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Write a file under a temporary name, fsync, and rename it into place."""
    tmp = path.with_name(f".tmp-{path.name}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def write_parquet_atomic(table: pa.Table, path: Path) -> None:
    """Write a Parquet file (zstd, no statistics-dependent metadata beyond pyarrow's) atomically."""
    tmp = path.with_name(f".tmp-{path.name}")
    pq.write_table(table, tmp, compression="zstd", row_group_size=4096)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
