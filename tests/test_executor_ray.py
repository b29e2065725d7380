"""The task executors: Ray builds equal local builds byte for byte, with the same resume and checksums.

The Ray tests run on a local Ray instance with 2 CPUs (``ray.init(num_cpus=2)``), started once for
the module; they are skipped only where Ray is not installed (it is the optional extra ``.[ray]``).
"""
from __future__ import annotations

import builtins
import importlib.util
import json
import shutil
from pathlib import Path
from typing import Any, Iterator

import pytest
import typer
from _build_support import SPLITS, VERSION, cached_build, tree_digest

from cli import cmd_build, cmd_gtdb
from cli._common import new_app, run_app
from nusc_flowgt.build import BuildConfig, BuildProgress, build_infos
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.executor import ExecutorConfig, check_reachable, run_tasks
from nusc_flowgt.gtdb import build_gtdb
from nusc_flowgt.schema import file_digest

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (optional extra: pip install .[ray])")


@pytest.fixture(scope="module")
def ref(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    """The single-process local reference build."""
    return cached_build(tmp_path_factory, synthetic_mini)


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[Any]:
    """A local Ray instance with 2 CPUs for this module (shut down afterwards)."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


def _run(app: typer.Typer, argv: list[str]) -> int:
    try:
        run_app(app, argv)
    except SystemExit as ex:
        return int(ex.code or 0)
    return 0


def _link_build(build: Path, out: Path) -> None:
    """A private copy of a build (symlinked files, no gtdb) for build_gtdb to write into."""
    for p in sorted(build.rglob("*")):
        if p.is_file() and not p.relative_to(build).as_posix().startswith("gtdb"):
            dst = out / p.relative_to(build)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(p)


# ------------------------------------------------------------------ without Ray

def test_executor_config_rejects_bad_options() -> None:
    with pytest.raises(FlowGTError, match="use one of local, ray"):
        ExecutorConfig("dask")
    with pytest.raises(FlowGTError, match="--workers must be >= 1"):
        ExecutorConfig("local", 0)
    with pytest.raises(FlowGTError, match="--ray-address needs --executor ray"):
        ExecutorConfig("local", 2, "auto")


def test_missing_ray_is_a_user_error_before_anything_is_written(tmp_path: Path, synthetic_mini: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_ray(name: str, *args: Any, **kwargs: Any) -> Any:
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    out = tmp_path / "out"
    with pytest.raises(FlowGTError, match=r"pip install \.\[ray\]"):
        build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), executor="ray")
    assert not out.exists()


def test_an_unreachable_ray_address_fails_fast() -> None:
    for address in ("127.0.0.1:1", "ray://127.0.0.1:1"):   # loopback, nothing listens on port 1
        with pytest.raises(FlowGTError, match="cannot reach the Ray cluster at"):
            check_reachable(address, timeout_s=2.0)
    check_reachable("auto")                                  # left to Ray


def test_local_pool_maps_results_to_their_tasks() -> None:
    got: dict[int, int] = {}
    run_tasks(pow, [(3, k) for k in range(6)], got.__setitem__, ExecutorConfig("local", 2))
    assert got == {k: 3 ** k for k in range(6)}


# ------------------------------------------------------------------ on a local Ray instance (2 CPUs)

@needs_ray
def test_ray_maps_results_and_reraises_task_errors_as_their_type(ray_instance: Any) -> None:
    got: dict[int, int] = {}
    run_tasks(pow, [(2, k) for k in range(5)], got.__setitem__, ExecutorConfig("ray", 1))
    assert got == {k: 2 ** k for k in range(5)}
    bad = {"nsweeps": 0, "gt": {}, "codec": {}}            # BuildConfig raises FlowGTError in the task
    with pytest.raises(FlowGTError, match="--nsweeps must be an integer from 1 to 255"):
        run_tasks(BuildConfig.from_dict, [(bad,)], lambda i, r: None, ExecutorConfig("ray", 0))


@needs_ray
def test_ray_build_is_byte_identical_to_the_local_build(ray_instance: Any, ref: Path, synthetic_mini: Path,
                                                        tmp_path: Path) -> None:
    """Shards, infos and manifest (with its checksums) equal the local build; progress arrives per sample."""
    out = tmp_path / "ray"
    events: list[BuildProgress] = []
    build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), executor="ray", workers=2,
                progress=events.append)
    assert tree_digest(out) == tree_digest(ref)
    done = [e.done for e in events if e.stage == "build"]
    total = json.loads((ref / "manifest.json").read_text())["counts"]["samples"]
    assert done == list(range(total + 1))                    # one event per sample, from the Ray tasks


@needs_ray
def test_ray_resume_keeps_good_shards_and_rebuilds_a_corrupted_one(ray_instance: Any, ref: Path,
                                                                   synthetic_mini: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    shards = sorted((out / "shards").glob("*.zarr.zip"))
    assert len(shards) == 2
    bad, good = shards
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    good_mtime = good.stat().st_mtime_ns
    build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), resume=True, executor="ray", workers=0)
    assert good.stat().st_mtime_ns == good_mtime             # checksum matched: kept, not rebuilt
    assert file_digest(bad) == file_digest(ref / "shards" / bad.name)
    assert tree_digest(out) == tree_digest(ref)


@needs_ray
def test_cli_executor_ray_for_build_gtdb_equals_local(ray_instance: Any, ref: Path, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    import nusc_flowgt.gtdb.build as gtdb_build

    monkeypatch.setattr(gtdb_build, "SAMPLES_PER_PART", 4)   # several parts, so several Ray tasks
    local, remote = tmp_path / "local", tmp_path / "ray"
    _link_build(ref, local)
    _link_build(ref, remote)
    build_gtdb(local, split=SPLITS[0])
    app = new_app("test")
    cmd_gtdb.register(app)
    code = _run(app, ["--out", str(remote), "--split", SPLITS[0], "--executor", "ray",
                      "--workers", "2"])
    assert code == 0, capsys.readouterr().err
    assert tree_digest(remote / "gtdb") == tree_digest(local / "gtdb")


@needs_ray
def test_cli_build_infos_executor_ray(ray_instance: Any, ref: Path, synthetic_mini: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    app = new_app("test")
    cmd_build.register(app)
    out = tmp_path / "out"
    code = _run(app, ["build-infos", "--dataroot", str(synthetic_mini), "--version", VERSION, "--out", str(out),
                      "--splits", SPLITS[0], "--executor", "ray", "--workers", "1"])
    assert code == 0, capsys.readouterr().err
    assert tree_digest(out) == tree_digest(ref)
    code = _run(app, ["build-infos", "--dataroot", str(synthetic_mini), "--version", VERSION, "--out",
                      str(tmp_path / "x"), "--ray-address", "auto"])
    assert code == 2 and "--ray-address needs --executor ray" in capsys.readouterr().err
