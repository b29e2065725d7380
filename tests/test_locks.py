"""One writer per folder: nusc_flowgt.lock, and every writing command refusing a second writer.

The first writer always runs in another process (a flock conflicts between open files, so a second
open in one process would conflict too, but two processes are what users run): either a small holder
of the lock, or the real command paused in its progress callback until the test lets it go on.
"""
from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from _build_support import SPLITS, VERSION, cached_build, link_build, tree_digest

import nusc_flowgt.lock as lock_mod
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.lock import (LOCK_NAME, FolderBusyError, FolderLock, LockHolder, UnlockedFolderWarning,
                              ensure_unlocked)

#: Holds a lock until its stdin closes: ``holder.py PATH folder|file WHAT``.
_HOLDER = textwrap.dedent("""
    import sys
    from nusc_flowgt.lock import FolderLock
    path, kind, what = sys.argv[1:4]
    lock = FolderLock(path, what) if kind == "folder" else FolderLock.for_file(path, what)
    with lock:
        print("ready", flush=True)
        sys.stdin.read()
""")

#: Prelude of a paused command: ``pause()`` tells the test it got there and waits for its go-ahead,
#: ``die()`` ends the process as SIGKILL does. argv[1:3] are the two signal files.
_PRELUDE = textwrap.dedent("""
    import os, signal, sys, time
    from pathlib import Path
    _ready, _go = Path(sys.argv[1]), Path(sys.argv[2])
    args = sys.argv[3:]

    def pause():
        _ready.write_text(str(os.getpid()))
        t0 = time.monotonic()
        while not _go.exists():
            if time.monotonic() - t0 > 300:
                sys.exit(3)
            time.sleep(0.02)

    def die():
        os.kill(os.getpid(), signal.SIGKILL)
""")


@contextmanager
def holding(path: Path, kind: str = "folder", what: str = "test holder") -> Iterator[subprocess.Popen[str]]:
    """Another process holding the lock of ``path`` (a folder, or a file's lock beside it)."""
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(path), kind, what], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready", proc.stderr
        yield proc
    finally:
        if proc.stdin is not None:
            proc.stdin.close()
        proc.wait(timeout=30)


class Paused:
    """A command run by ``body`` (Python after :data:`_PRELUDE`) in another process, until it calls
    ``pause()``; :meth:`go_on` lets it go on, :meth:`wait` waits for its end."""

    def __init__(self, tmp: Path, body: str, *args: str) -> None:
        self.ready, self.go = tmp / "ready", tmp / "go"
        self.proc = subprocess.Popen([sys.executable, "-c", _PRELUDE + textwrap.dedent(body), str(self.ready),
                                      str(self.go), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)

    def wait_paused(self, timeout: float = 300.0) -> None:
        t0 = time.monotonic()
        while not self.ready.exists():
            if self.proc.poll() is not None:
                pytest.fail(f"the first writer ended before its pause: {self.proc.stderr.read()[-3000:]}")  # type: ignore[union-attr]
            assert time.monotonic() - t0 < timeout, "the first writer took too long"
            time.sleep(0.05)

    def go_on(self) -> None:
        self.go.write_text("go")

    def wait(self, timeout: float = 300.0) -> int:
        _, err = self.proc.communicate(timeout=timeout)
        self.stderr = err
        return self.proc.returncode


def _busy_line(err: str, target: Path, pid: int, what: str) -> None:
    """The second writer's message: one line naming the target, the holder's pid, host and command."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    line = lines[0]
    assert "Traceback" not in err and str(target) in line and "being written by another process" in line
    assert f"pid {pid} on host {socket.gethostname()}" in line and what in line and "nothing was changed" in line


def _run_cli(app: Any, argv: list[str]) -> int:
    from cli._common import run_app

    try:
        run_app(app, argv)
    except SystemExit as ex:
        return int(ex.code or 0)
    return 0


# ------------------------------------------------------------------ the lock itself

def test_a_second_process_is_refused_with_the_holders_pid_host_and_command(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    with holding(folder, what="flowgt build-infos") as proc:
        record = (folder / LOCK_NAME).read_bytes()
        holder = LockHolder.from_bytes(record)
        assert holder is not None and (holder.pid, holder.host) == (proc.pid, socket.gethostname())
        t0 = time.monotonic()
        with pytest.raises(FolderBusyError) as err:
            FolderLock(folder, "second").acquire()
        assert time.monotonic() - t0 < 5
        assert err.value.target == folder and err.value.holder == holder
        msg = str(err.value)
        assert "\n" not in msg and str(folder) in msg and f"pid {proc.pid} on host {socket.gethostname()}" in msg
        assert "flowgt build-infos" in msg and "wait until it has finished" in msg
        with pytest.raises(FolderBusyError, match=f"pid {proc.pid}"):
            ensure_unlocked(folder)
        assert (folder / LOCK_NAME).read_bytes() == record          # the holder's record is untouched
    with FolderLock(folder, "second") as lock:                     # free once the holder has ended
        assert lock.held
        assert LockHolder.from_bytes((folder / LOCK_NAME).read_bytes()).pid == os.getpid()  # type: ignore[union-attr]
    assert not folder.exists()                                     # each lock created it and left it empty
    ensure_unlocked(folder)


def test_a_killed_holder_leaves_its_file_but_not_its_lock(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(folder), "folder", "killed"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    proc.kill()
    assert proc.wait(timeout=30) == -signal.SIGKILL
    assert (folder / LOCK_NAME).is_file()                          # a file is left behind, no lock
    ensure_unlocked(folder)
    with FolderLock(folder, "after the kill") as lock:
        assert lock.held
        assert json.loads((folder / LOCK_NAME).read_text())["what"] == "after the kill"


def test_a_forked_child_does_not_keep_its_parents_lock(tmp_path: Path) -> None:
    """A DataLoader worker forked by a holder that is then killed must not keep the folder locked."""
    folder = tmp_path / "out"
    body = """
        from nusc_flowgt.lock import FolderLock
        FolderLock(args[0], "parent").acquire()
        child = os.fork()
        if child == 0:
            quiet = os.open(os.devnull, os.O_WRONLY)
            os.dup2(quiet, 1)
            os.dup2(quiet, 2)
            time.sleep(60)
            os._exit(0)
        print(child, flush=True)
        pause()
    """
    first = Paused(tmp_path, body, str(folder))
    first.wait_paused()
    child = int(first.proc.stdout.readline())  # type: ignore[union-attr]
    try:
        os.kill(first.proc.pid, signal.SIGKILL)
        assert first.proc.wait(timeout=30) == -signal.SIGKILL
        os.kill(child, 0)                                          # the child still lives ...
        with FolderLock(folder, "next") as lock:                   # ... and holds no lock
            assert lock.held
    finally:
        os.kill(child, signal.SIGKILL)


def test_two_locks_of_one_folder_conflict_even_in_one_process(tmp_path: Path) -> None:
    with FolderLock(tmp_path, "first"):
        with pytest.raises(FolderBusyError, match=r"\(this process\)"):
            FolderLock(tmp_path, "second").acquire()
    with FolderLock(tmp_path, "third"):
        pass


def test_release_removes_the_lock_file_and_the_folders_it_created(tmp_path: Path) -> None:
    deep = tmp_path / "a" / "b" / "c"
    with FolderLock(deep, "empty"):
        assert (deep / LOCK_NAME).is_file()
    assert not (tmp_path / "a").exists()                           # created for the lock, left empty
    with FolderLock(deep, "writes"):
        (deep / "result.txt").write_text("x")
    assert sorted(p.name for p in deep.iterdir()) == ["result.txt"]
    (tmp_path / "file").write_text("")
    with pytest.raises(FlowGTError, match="not a folder"):
        FolderLock(tmp_path / "file", "x").acquire()


def test_the_lock_of_one_output_file(tmp_path: Path) -> None:
    out = tmp_path / "res" / "results.json"
    with holding(out, kind="file", what="flowdet predict") as proc:
        assert (out.parent / ".results.json.lock").is_file()
        with pytest.raises(FolderBusyError) as err:
            FolderLock.for_file(out, "second").acquire()
        assert str(out) in str(err.value) and f"pid {proc.pid}" in str(err.value)
        FolderLock.for_file(out.with_name("other.json"), "other file").acquire().release()  # not the folder
    assert not out.parent.exists()                                 # the holder created it and left it empty


def test_an_unreadable_record_still_gives_a_message(tmp_path: Path) -> None:
    with FolderLock(tmp_path, "first"):
        (tmp_path / LOCK_NAME).write_text("")                      # as before the holder wrote it
        with pytest.raises(FolderBusyError, match="pid and host unknown"):
            FolderLock(tmp_path, "second").acquire()
    assert LockHolder.from_bytes(b"\xff not json") is None and LockHolder.from_bytes(b"[1]") is None


def test_a_file_system_without_locks_warns_and_goes_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_locks(fd: int, op: int) -> None:
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(lock_mod.fcntl, "flock", no_locks)
    with pytest.warns(UnlockedFolderWarning, match="ENOLCK"):
        with FolderLock(tmp_path / "out", "unlocked") as lock:
            assert not lock.held
            (tmp_path / "out" / "x").write_text("x")
    ensure_unlocked(tmp_path / "out")


# ------------------------------------------------------------------ build-infos

@pytest.fixture(scope="module")
def ref(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    return cached_build(tmp_path_factory, synthetic_mini)


_BUILD = f"""
    from nusc_flowgt.build import build_infos
    def progress(ev):
        if ev.stage == "build" and ev.done == 1:
            pause()                                  # one sample of the first shard written
    build_infos(args[0], {VERSION!r}, args[1], splits={list(SPLITS)!r}, progress=progress)
"""


def test_a_second_build_into_a_running_build_is_refused_and_the_first_finishes(
        tmp_path: Path, ref: Path, synthetic_mini: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli.flowgt import app

    from nusc_flowgt.build import BuildConfig, build_infos
    from nusc_flowgt.schema import validate_build

    out = tmp_path / "out"
    first = Paused(tmp_path, _BUILD, str(synthetic_mini), str(out))
    first.wait_paused()
    assert list((out / "shards").glob(".tmp-*.zarr.zip"))          # its shard is being written
    before = tree_digest(out)
    for nsweeps in ("10", "5"):                                    # the same command, or another config
        code = _run_cli(app, ["build-infos", "--dataroot", str(synthetic_mini), "--version", VERSION,
                              "--out", str(out), "--splits", SPLITS[0], "--nsweeps", nsweeps])
        assert code == 2
        _busy_line(capsys.readouterr().err, out, first.proc.pid, "flowgt build-infos")
    for kwargs in ({}, {"resume": True}, {"config": BuildConfig(nsweeps=5), "overwrite": True}):
        with pytest.raises(FolderBusyError, match="--resume"):
            build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), **kwargs)
    assert tree_digest(out) == before                              # nothing of the first build touched
    first.go_on()
    assert first.wait() == 0, first.stderr[-3000:]
    assert validate_build(out) == []
    assert tree_digest(out) == tree_digest(ref)                    # no lock file left either


# ------------------------------------------------------------------ build-gtdb

_GTDB = """
    import nusc_flowgt.gtdb.build as G
    G.SAMPLES_PER_PART = 4                           # several parts, so a kill leaves some finished
    mode = args[1]
    def progress(done, total):
        if mode == "pause" and done == 4:
            pause()
        if mode == "kill" and done == 8:
            die()
    G.build_gtdb(args[0], split=args[2], min_points=5, progress=progress)
"""


def test_a_second_gtdb_build_is_refused_and_the_first_finishes(tmp_path: Path, ref: Path, synthetic_mini: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from cli.flowgt import app

    from nusc_flowgt.gtdb import build_gtdb, validate_gtdb

    out = link_build(ref, tmp_path / "build")
    first = Paused(tmp_path, _GTDB, str(out), "pause", SPLITS[0])
    first.wait_paused()
    before = tree_digest(out)
    assert any(k.startswith(".gtdb-tmp/parts/") for k in before)
    assert _run_cli(app, ["build-gtdb", "--build", str(out), "--split", SPLITS[0]]) == 2
    _busy_line(capsys.readouterr().err, out, first.proc.pid, "flowgt build-gtdb")
    with pytest.raises(FolderBusyError, match="--resume"):
        build_gtdb(out, split=SPLITS[0], resume=True)
    with pytest.raises(FolderBusyError):                           # nor the build itself, meanwhile
        from nusc_flowgt.build import build_infos

        build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS))
    assert tree_digest(out) == before
    first.go_on()
    assert first.wait() == 0, first.stderr[-3000:]
    assert validate_gtdb(out) == [] and not (out / LOCK_NAME).exists()


def test_a_killed_gtdb_build_resumes_at_once(tmp_path: Path, ref: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import nusc_flowgt.gtdb.build as gtdb_build
    from nusc_flowgt.gtdb import validate_gtdb

    out = link_build(ref, tmp_path / "build")
    first = Paused(tmp_path, _GTDB, str(out), "kill", SPLITS[0])
    assert first.wait() == -signal.SIGKILL, first.stderr[-3000:]
    assert (out / LOCK_NAME).is_file() and len(list((out / gtdb_build.TMP_DIR / "parts").glob("part-*"))) == 2
    monkeypatch.setattr(gtdb_build, "SAMPLES_PER_PART", 4)
    seen: list[int] = []
    gtdb_build.build_gtdb(out, split=SPLITS[0], min_points=5, resume=True, progress=lambda d, t: seen.append(d))
    assert seen[0] == 8                                            # the killed run's parts were kept
    assert validate_gtdb(out) == [] and not (out / LOCK_NAME).exists()


# ------------------------------------------------------------------ flowdet train

_TRAIN = """
    import numpy as np
    import torch
    torch.set_num_threads(1)
    import flowdet.train as T
    from flowdet.config import apply_overrides, tiny_config
    from flowdet.data import ListSource
    sys.path.insert(0, args[2])                      # tests/, the home of _gt_samples
    from _gt_samples import make_synthetic_sample
    rng = np.random.default_rng(4)
    src = ListSource([make_synthetic_sample(rng, token=f"t{i}", num_objects=3, num_background=800,
                                            points_per_sweep=20) for i in range(2)])
    cfg = apply_overrides(tiny_config(), ["train.epochs=2", "train.batch_size=1"])
    save, mode = T._atomic_save, args[1]
    def hooked(obj, path):
        save(obj, path)
        if path.name == "last.pt" and obj["progress"]["global_step"] == 2:
            pause() if mode == "pause" else die()
    T._atomic_save = hooked
    T.train(cfg, src, args[0], progress=False)
"""


def _train_inputs() -> tuple[Any, Any]:
    import numpy as np

    from flowdet.config import apply_overrides, tiny_config
    from flowdet.data import ListSource
    from _gt_samples import make_synthetic_sample

    rng = np.random.default_rng(4)
    src = ListSource([make_synthetic_sample(rng, token=f"t{i}", num_objects=3, num_background=800,
                                            points_per_sweep=20) for i in range(2)])
    return apply_overrides(tiny_config(), ["train.epochs=2", "train.batch_size=1"]), src


def _steps(run: Path) -> list[int]:
    return [r["global_step"] for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
            if r["event"] == "step"]


def test_a_second_training_into_a_running_run_is_refused_and_the_first_finishes(
        tmp_path: Path, ref: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli.flowdet import app

    from flowdet.train import load_checkpoint, train

    run = tmp_path / "run"
    first = Paused(tmp_path, _TRAIN, str(run), "pause", str(Path(__file__).resolve().parent))
    first.wait_paused()
    before = tree_digest(run)
    for extra in ([], ["--resume"]):
        assert _run_cli(app, ["train", "--shards", str(ref), "--out", str(run), "--config", "tiny", "--epochs", "1",
                              "--quiet", *extra]) == 2
        _busy_line(capsys.readouterr().err, run, first.proc.pid, "flowdet train")
    cfg, src = _train_inputs()
    for resume in (False, True):
        with pytest.raises(FolderBusyError, match="--resume"):
            train(cfg, src, run, resume=resume, progress=False)
    assert tree_digest(run) == before                              # the run folder was not removed or changed
    first.go_on()
    assert first.wait() == 0, first.stderr[-3000:]
    assert load_checkpoint(run / "last.pt")["progress"]["global_step"] == 4 and _steps(run) == [1, 2, 3, 4]
    assert not (run / LOCK_NAME).exists()


def test_a_killed_training_resumes_at_once(tmp_path: Path) -> None:
    from flowdet.train import train

    run = tmp_path / "run"
    first = Paused(tmp_path, _TRAIN, str(run), "kill", str(Path(__file__).resolve().parent))
    assert first.wait() == -signal.SIGKILL, first.stderr[-3000:]
    assert (run / LOCK_NAME).is_file() and (run / "last.pt").is_file()
    cfg, src = _train_inputs()
    state = train(cfg, src, run, resume=True, progress=False)
    assert (state.epoch, state.global_step) == (2, 4) and _steps(run) == [1, 2, 3, 4]
    assert not (run / LOCK_NAME).exists()


# ------------------------------------------------------------------ make-synthetic, eval, predict

def test_make_synthetic_into_a_folder_being_written_is_refused(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from cli.flowgt import app

    from nusc_flowgt.synthetic import make_synthetic

    out = tmp_path / "data"
    with holding(out, what="flowgt make-synthetic") as proc:
        for overwrite in ([], ["--overwrite"]):
            assert _run_cli(app, ["make-synthetic", "--out", str(out), "--scenes", "1", "--duration", "0.5",
                                  *overwrite]) == 2
            _busy_line(capsys.readouterr().err, out, proc.pid, "flowgt make-synthetic")
        with pytest.raises(FolderBusyError):
            make_synthetic(out, scenes=1, duration=0.5)
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]
    make_synthetic(out, scenes=1, duration=0.5)
    assert (out / "v1.0-mini" / "scene.json").is_file() and not (out / LOCK_NAME).exists()


def test_eval_and_predict_into_an_output_being_written_are_refused(tmp_path: Path, ref: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from cli.flowdet import app

    from flowdet.config import tiny_config
    from flowdet.data import ListSource
    from flowdet.evaluate import evaluate_run
    from flowdet.model import FlowDet
    from flowdet.predict import predict

    results = tmp_path / "results.json"
    with holding(results, kind="file", what="flowdet predict") as proc:
        # the CLI refuses before it reads the run (there is none here) or loads a model
        assert _run_cli(app, ["predict", "--run", str(tmp_path / "no-run"), "--shards", str(ref), "--split",
                              SPLITS[0], "--out", str(results), "--quiet"]) == 2
        _busy_line(capsys.readouterr().err, results, proc.pid, "flowdet predict")
        with pytest.raises(FolderBusyError):
            predict(FlowDet(tiny_config()), ListSource([]), results)
    assert not results.exists()
    out = tmp_path / "eval"
    with holding(out, what="flowdet eval") as proc:
        with pytest.raises(FolderBusyError, match=f"pid {proc.pid}"):  # before the (missing) run is read
            evaluate_run(tmp_path / "no-run", ref, SPLITS[0], out_dir=out)
    with pytest.raises(FlowGTError, match="config.json"):          # a failure before writing leaves nothing
        evaluate_run(tmp_path / "no-run", ref, SPLITS[0], out_dir=tmp_path / "eval2")
    assert not (tmp_path / "eval2").exists()
