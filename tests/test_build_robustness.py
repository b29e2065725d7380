"""build-infos robustness: preflight, skip-invalid, bad inputs, config clash, NaN points,
SIGKILL + resume byte identity, workers 1 vs 2, validate catching damage."""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _build_support import (SPLITS, VERSION, cached_build, materialize, mirror_dataroot, other_cpu_env,
                            tree_digest)

from nusc_flowgt.build import BuildConfig, BuildProgress, build_infos
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.io import BuildReader, ShardCodec
from nusc_flowgt.lock import LOCK_NAME
from nusc_flowgt.schema import file_digest, validate_build


@pytest.fixture(scope="module")
def ref(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    """The uninterrupted single-worker reference build."""
    return cached_build(tmp_path_factory, synthetic_mini)


@pytest.fixture(scope="module")
def nusc(synthetic_mini_nusc: Any) -> Any:
    return synthetic_mini_nusc


def _window_files(nusc: Any, sample_token: str, nsweeps: int) -> list[str]:
    """Files of a sample's window by the devkit's own prev walk (independent of nusc_flowgt.plan)."""
    sd = nusc.get("sample_data", nusc.get("sample", sample_token)["data"]["LIDAR_TOP"])
    files = [sd["filename"]]
    while sd["prev"] and len(files) < nsweeps:
        sd = nusc.get("sample_data", sd["prev"])
        files.append(sd["filename"])
    return files


def _val_samples(nusc: Any) -> list[str]:
    from nuscenes.utils.splits import create_splits_scenes

    names = set(create_splits_scenes()[SPLITS[0]])
    out = []
    for scene in sorted(nusc.scene, key=lambda s: s["name"]):
        if scene["name"] in names:
            tok = scene["first_sample_token"]
            while tok:
                out.append(tok)
                tok = nusc.get("sample", tok)["next"]
    return out


def _damaged(tmp_path: Path, synthetic_mini: Path, nusc: Any) -> tuple[Path, dict[str, list[str]], list[str]]:
    """A mirror with one sweep file deleted and one truncated, in two different samples.

    Returns the dataroot, the expected bad samples -> files, and the damaged full paths.
    """
    root = mirror_dataroot(synthetic_mini, tmp_path / "damaged")
    tokens = _val_samples(nusc)
    a = _window_files(nusc, tokens[2], 10)[3]   # a sweep (not a keyframe) of the third sample
    b = _window_files(nusc, tokens[-1], 10)[0]  # the keyframe of the last sample
    (root / a).unlink()
    materialize(root / b)
    with open(root / b, "r+b") as f:
        f.truncate((root / b).stat().st_size - 7)
    bad = {t: [f for f in _window_files(nusc, t, 10) if f in (a, b)] for t in tokens}
    return root, {t: v for t, v in bad.items() if v}, [str(root / a), str(root / b)]


# ------------------------------------------------------------------ preflight and --skip-invalid

def test_preflight_reports_every_problem_and_writes_nothing(tmp_path: Path, synthetic_mini: Path, nusc: Any) -> None:
    root, _, paths = _damaged(tmp_path, synthetic_mini, nusc)
    out = tmp_path / "out"
    with pytest.raises(FlowGTError) as err:
        build_infos(root, VERSION, out, splits=list(SPLITS))
    msg = str(err.value)
    for p in paths:
        assert p in msg
    assert "missing" in msg and "not a multiple of 20" in msg and "--skip-invalid" in msg
    assert not out.exists()


def test_skip_invalid_skips_affected_samples_and_records_them(tmp_path: Path, synthetic_mini: Path,
                                                              nusc: Any) -> None:
    root, bad, _ = _damaged(tmp_path, synthetic_mini, nusc)
    out = tmp_path / "out"
    m = build_infos(root, VERSION, out, splits=list(SPLITS), skip_invalid=True)
    assert {e.token for e in m.skipped_samples} == set(bad)
    assert m.counts.skipped_samples == len(bad)
    for e in m.skipped_samples:
        assert all(any(p.startswith(f) for p in e.problems) for f in bad[e.token])
    r = BuildReader(out)
    kept = set(r.sample_tokens(SPLITS[0]))
    assert kept == set(_val_samples(nusc)) - set(bad)
    assert validate_build(out) == []


# ------------------------------------------------------------------ bad inputs: clear message, nothing written

def test_wrong_dataroot(tmp_path: Path) -> None:
    with pytest.raises(FlowGTError, match="does not exist"):
        build_infos(tmp_path / "nope", VERSION, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_missing_version_folder(tmp_path: Path, synthetic_mini: Path) -> None:
    with pytest.raises(FlowGTError, match=r"v1\.0-trainval.*not found.*v1\.0-mini"):
        build_infos(synthetic_mini, "v1.0-trainval", tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("table", ["sample_annotation", "ego_pose"])
def test_unreadable_table(tmp_path: Path, synthetic_mini: Path, table: str) -> None:
    root = mirror_dataroot(synthetic_mini, tmp_path / "root")
    path = root / VERSION / f"{table}.json"
    path.write_text('[{"token": "abc", ')  # truncated JSON
    with pytest.raises(FlowGTError) as err:
        build_infos(root, VERSION, tmp_path / "out")
    assert str(path) in str(err.value)
    assert not (tmp_path / "out").exists()


def test_missing_table(tmp_path: Path, synthetic_mini: Path) -> None:
    root = mirror_dataroot(synthetic_mini, tmp_path / "root")
    (root / VERSION / "sample_data.json").unlink()
    with pytest.raises(FlowGTError, match="sample_data.json"):
        build_infos(root, VERSION, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_out_with_another_config_is_refused_untouched(tmp_path: Path, ref: Path, synthetic_mini: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    before = tree_digest(out)
    for kwargs in ({"config": BuildConfig(nsweeps=5)}, {"config": BuildConfig(nsweeps=5), "resume": True}):
        with pytest.raises(FlowGTError, match="another config.*nsweeps"):
            build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), **kwargs)
    assert tree_digest(out) == before


def test_a_rebuild_with_another_nsweeps_is_refused_unless_overwrite(tmp_path: Path, ref: Path, synthetic_mini: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from cli import cmd_build
    from cli._common import new_app, run_app

    app = new_app("test")
    cmd_build.register(app)

    def run(*extra: str) -> int:
        try:
            run_app(app, ["build-infos", "--dataroot", str(synthetic_mini), "--version", VERSION, "--out", str(out),
                          "--splits", SPLITS[0], "--nsweeps", "5", *extra])
        except SystemExit as ex:
            return int(ex.code or 0)
        return 0

    out = tmp_path / "out"
    shutil.copytree(ref, out)
    (out / "gtdb").mkdir()
    (out / "gtdb" / "manifest.json").write_text("{}")               # a database of the old build
    (out / "notes.txt").write_text("mine")
    before = tree_digest(out)
    assert run() == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "another config (nsweeps: 10 there, 5 now)" in err and "--overwrite" in err
    assert tree_digest(out) == before
    assert run("--overwrite") == 0, capsys.readouterr().err
    m = json.loads((out / "manifest.json").read_text())
    assert m["config"]["nsweeps"] == 5 and validate_build(out) == []
    assert not (out / "gtdb").exists() and (out / "notes.txt").read_text() == "mine"
    assert BuildReader(out).read(BuildReader(out).sample_tokens(SPLITS[0])[-1]).nsweeps == 5
    # the same config again: the build runs again and writes the same bytes
    once = tree_digest(out)
    assert run() == 0
    assert tree_digest(out) == once


def test_identity_diff_names_each_setting() -> None:
    from nusc_flowgt.build.journal import _identity, identity_diff
    from nusc_flowgt.gt import GTConfig

    a = _identity(BuildConfig(), VERSION, ["mini_val"])
    b = _identity(BuildConfig(nsweeps=5, gt=GTConfig(box_margin=0.2), codec=ShardCodec(uncompressed=())),
                  "v1.0-trainval", ["mini_val", "mini_train"])
    assert identity_diff(a, a) == []
    assert identity_diff(a, b) == ["nsweeps: 10 there, 5 now", "gt.box_margin: 0.1 there, 0.2 now",
                                   "codec.uncompressed: ['xyz'] there, [] now",
                                   "dataset version: 'v1.0-mini' there, 'v1.0-trainval' now",
                                   "splits: ['mini_val'] there, ['mini_val', 'mini_train'] now"]


def test_a_config_recorded_without_box_margin_below_reads_as_every_face_alike(tmp_path: Path) -> None:
    """Builds from before ``gt.box_margin_below`` enlarged the bottom face by ``box_margin`` too: their
    recorded config reads so, and a build over one names the setting that differs (it still needs
    --overwrite: its manifest is not the one this config writes)."""
    from nusc_flowgt.build.journal import _as_recorded_now, _check_out, _identity, identity_diff
    from nusc_flowgt.gt import GTConfig

    now = _identity(BuildConfig(), VERSION, ["mini_val"])
    old = json.loads(json.dumps(now))
    del old["config"]["gt"]["box_margin_below"]
    old["config"]["gt"]["box_margin"] = 0.2
    cfg = BuildConfig.from_dict(old["config"])
    assert (cfg.gt.box_margin, cfg.gt.box_margin_below) == (0.2, 0.2)
    assert GTConfig.from_dict({"box_margin": 0.1}).box_margin_below == 0.1
    assert GTConfig.from_dict({"box_margin": 0.1, "box_margin_below": 0.0}).box_margin_below == 0.0
    assert identity_diff(_as_recorded_now(old), now) == ["gt.box_margin: 0.2 there, 0.1 now",
                                                         "gt.box_margin_below: 0.2 there, 0.0 now"]
    same = _identity(BuildConfig(gt=GTConfig(box_margin=0.2, box_margin_below=0.2)), VERSION, ["mini_val"])
    assert identity_diff(_as_recorded_now(old), same) == []
    broken = {**old, "config": {"gt": "?"}}
    assert _as_recorded_now(broken) is broken                        # left as found where it does not parse
    (tmp_path / "manifest.json").write_text(json.dumps({"config": old["config"], "dataset": {"version": VERSION},
                                                        "splits": old["splits"], "schema_version": old["schema_version"]}))
    with pytest.raises(FlowGTError, match=r"gt.box_margin_below: 0.2 there, 0.0 now"):
        _check_out(tmp_path, now)
    with pytest.raises(FlowGTError, match=r"gt.box_margin_below: None there, 0.2 now"):
        _check_out(tmp_path, same)
    assert _check_out(tmp_path, same, overwrite=True) is True


@pytest.mark.parametrize("code, full", [(errno.ENOENT, False), (errno.EACCES, False), (errno.EIO, False),
                                        (errno.ENOSPC, True), (errno.EDQUOT, True)])
def test_an_io_error_names_its_errno_and_file_and_only_enospc_is_a_full_disk(code: int, full: bool) -> None:
    from nusc_flowgt.build.run import _os_error_message

    path = "/data/out/shards/.tmp-scene-0553.zarr.zip"
    msg = _os_error_message(OSError(code, os.strerror(code), path))
    assert f"{errno.errorcode[code]} ({os.strerror(code)}: {path})" in msg and "--resume" in msg
    assert ("full" in msg) is full


def test_a_config_round_trips_through_json_and_bad_codec_names_are_refused() -> None:
    config = BuildConfig(codec=ShardCodec(uncompressed=("xyz", "flow")))
    back = BuildConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert back == config and back.sha256() == config.sha256() and back.codec.uncompressed == ("xyz", "flow")
    assert BuildConfig().to_dict()["codec"]["uncompressed"] == ["xyz"]
    older = BuildConfig().to_dict()
    del older["codec"]["uncompressed"]                              # a manifest from before the option
    assert BuildConfig.from_dict(older).codec.uncompressed == ()
    with pytest.raises(FlowGTError, match="uncompressed names boxes.*per-point"):
        BuildConfig(codec=ShardCodec(uncompressed=("xyz", "boxes")))


def test_out_that_is_not_a_build_is_refused(tmp_path: Path, synthetic_mini: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FlowGTError, match="not empty"):
        build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS))
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_cli_prints_user_errors_without_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli import cmd_build
    from cli._common import new_app, run_app

    app = new_app("test")
    cmd_build.register(app)
    with pytest.raises(SystemExit) as ex:
        run_app(app, ["build-infos", "--dataroot", str(tmp_path / "nope"), "--version", VERSION,
                      "--out", str(tmp_path / "out")])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err


# ------------------------------------------------------------------ NaN / inf points

def test_non_finite_points_are_dropped_and_counted(tmp_path: Path, synthetic_mini: Path, nusc: Any) -> None:
    root = mirror_dataroot(synthetic_mini, tmp_path / "root")
    token = _val_samples(nusc)[1]
    rel = _window_files(nusc, token, 10)[2]
    path = materialize(root / rel)
    pts = np.fromfile(path, np.float32).reshape(-1, 5)
    n_before = pts.shape[0]
    pts[[0, 5, 9], 0] = np.nan
    pts[[11, 12], 2] = np.inf
    pts[20, 3] = -np.inf
    pts[30, 4] = np.nan  # the ring index is not used: this point is kept
    pts.tofile(path)
    out = tmp_path / "out"
    m = build_infos(root, VERSION, out, splits=list(SPLITS))
    assert m.counts.dropped_nan_points == 6
    r = BuildReader(out)
    info = r.info(token)
    assert info["num_dropped_points"] == 6
    assert info["sweep_num_points"][2] == n_before - 6
    s = r.read(token)
    assert np.isfinite(s.points).all()
    assert validate_build(out) == []


def test_a_sweep_file_that_grows_during_the_build_is_reported(tmp_path: Path, synthetic_mini: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    # The rows of each sample are sized from the files before they are read: a file that changes in
    # between must stop the build with its name (and never write past the sample's rows).
    import nusc_flowgt.build.scene as build_mod

    read = build_mod.read_pcd_bin
    victim: list[Path] = []

    def growing(path: str | Path, out: np.ndarray | None = None) -> np.ndarray:
        raw = read(path)
        if not victim and Path(path).parent.parent.name == "sweeps":
            victim.append(Path(path))
            return np.concatenate([raw, raw[:7]])
        return raw

    monkeypatch.setattr(build_mod, "read_pcd_bin", growing)
    with pytest.raises(FlowGTError, match="changed size") as err:
        build_infos(synthetic_mini, VERSION, tmp_path / "out", splits=list(SPLITS))
    assert str(victim[0]) in str(err.value) and "--resume" in str(err.value)
    assert not (tmp_path / "out" / "manifest.json").exists()
    import gc

    assert gc.get_freeze_count() == 0          # what the build froze for its duration is thawed again


def test_a_disk_error_while_a_shard_is_synced_stops_the_build_clearly(tmp_path: Path, ref: Path,
                                                                      synthetic_mini: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    # A full disk met by a shard's sync: a message with the file and what to do, no half-written shard,
    # and a rerun with --resume gives the uninterrupted build.
    import errno

    import nusc_flowgt.io.durable as io_mod

    real = os.fsync
    failed: list[int] = []

    def full(fd: int) -> None:
        name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        if not failed and name.startswith(".tmp-") and name.endswith(".zarr.zip"):
            failed.append(fd)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd)

    monkeypatch.setattr(io_mod, "SYNC_BYTES", 1 << 40)   # the shard's own fsync is its only sync
    monkeypatch.setattr(os, "fsync", full)
    out = tmp_path / "out"
    with pytest.raises(FlowGTError, match=r"ENOSPC \(No space left on device: .*shards/\.tmp-.*\.zarr\.zip\)"
                                          r".*full.*--resume"):
        build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS))
    assert failed and not (out / "manifest.json").exists() and not list((out / "shards").glob(".tmp-*"))
    monkeypatch.undo()
    build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), resume=True)
    assert tree_digest(out) == tree_digest(ref)


# ------------------------------------------------------------------ determinism: SIGKILL + resume, workers

_KILLER = textwrap.dedent("""
    import os, signal, sys
    from nusc_flowgt.build import build_infos
    kill_at = int(sys.argv[3])
    def progress(ev):
        if ev.stage == "build" and ev.done >= kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
    build_infos(sys.argv[1], "{version}", sys.argv[2], splits={splits}, progress=progress)
""")


def test_sigkill_then_resume_is_byte_identical(tmp_path: Path, ref: Path, synthetic_mini: Path) -> None:
    manifest = json.loads((ref / "manifest.json").read_text())
    first = manifest["shards"][0]
    kill_at = first["samples"] + 1  # one shard finished, the next one half-written
    out = tmp_path / "out"
    script = _KILLER.format(version=VERSION, splits=list(SPLITS))
    proc = subprocess.run([sys.executable, "-c", script, str(synthetic_mini), str(out), str(kill_at)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert not (out / "manifest.json").exists()              # nothing looks finished
    assert (out / first["path"]).is_file()
    assert not (out / manifest["shards"][1]["path"]).exists()
    assert list((out / "shards").glob(".tmp-*"))            # the half-written one is a temporary
    assert file_digest(out / first["path"]) == first["xxh3_128"]
    assert (out / LOCK_NAME).is_file()                       # left by the kill; its lock went with the process
    mtime = (out / first["path"]).stat().st_mtime_ns

    events: list[BuildProgress] = []
    build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), resume=True, progress=events.append)
    builds = [e for e in events if e.stage == "build"]
    assert builds[0].done == first["samples"]                # the finished shard was kept ...
    assert (out / first["path"]).stat().st_mtime_ns == mtime  # ... not rewritten
    assert tree_digest(out) == tree_digest(ref)


def test_resume_rebuilds_a_corrupted_finished_shard(tmp_path: Path, ref: Path, synthetic_mini: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    shard = next((out / "shards").glob("*.zarr.zip"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), resume=True)
    assert tree_digest(out) == tree_digest(ref)


def test_resume_rebuilds_a_scene_whose_inputs_changed(tmp_path: Path, ref: Path, synthetic_mini: Path,
                                                      nusc: Any) -> None:
    root = mirror_dataroot(synthetic_mini, tmp_path / "root")
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    manifest = json.loads((ref / "manifest.json").read_text())
    token = _val_samples(nusc)[-1]
    rel = _window_files(nusc, token, 10)[1]
    path = materialize(root / rel)
    path.write_bytes(path.read_bytes()[:-20])  # one point less, still a valid file
    m = build_infos(root, VERSION, out, splits=list(SPLITS), resume=True)
    changed = [e.scene for e in m.shards
               if e.digest != next(r["xxh3_128"] for r in manifest["shards"] if r["scene"] == e.scene)]
    assert changed == [nusc.get("scene", nusc.get("sample", token)["scene_token"])["name"]]
    assert BuildReader(out).info(token)["point_count"] == BuildReader(ref).info(token)["point_count"] - 1
    assert validate_build(out) == []


def test_workers_1_and_2_give_identical_builds(tmp_path: Path, ref: Path, synthetic_mini: Path) -> None:
    out = tmp_path / "out"
    build_infos(synthetic_mini, VERSION, out, splits=list(SPLITS), workers=2)
    assert tree_digest(out) == tree_digest(ref)


def test_other_cpu_code_paths_give_identical_builds(tmp_path: Path, ref: Path, synthetic_mini: Path) -> None:
    """The bytes of a build do not depend on which SIMD / BLAS code the machine runs: a build with OpenBLAS
    forced to its oldest x86-64 kernels, numpy's dispatched SIMD loops switched off and numba compiling for
    a generic x86-64 equals the reference build (before geometry.matmul replaced `@`, OpenBLAS's kernels
    alone changed boxes, motions, flows and the infos' transforms in the last bits)."""
    out = tmp_path / "out"
    code = ("import sys; from nusc_flowgt.build import build_infos; "
            f"build_infos(sys.argv[1], {VERSION!r}, sys.argv[2], splits={list(SPLITS)!r})")
    run = subprocess.run([sys.executable, "-c", code, str(synthetic_mini), str(out)], env=other_cpu_env(tmp_path),
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert tree_digest(out) == tree_digest(ref)


# ------------------------------------------------------------------ validate catches damage

def test_validate_catches_a_corrupted_shard(tmp_path: Path, ref: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    shard = sorted((out / "shards").glob("*.zarr.zip"))[-1]
    data = bytearray(shard.read_bytes())
    data[100] ^= 0x01
    shard.write_bytes(bytes(data))
    problems = validate_build(out)
    assert any(shard.name in p and "xxh3_128" in p for p in problems)


def test_validate_catches_a_wrong_column_even_with_a_fixed_checksum(tmp_path: Path, ref: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    path = out / "infos" / f"{SPLITS[0]}.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index("timestamp")
    table = table.set_column(i, pa.field("timestamp", pa.float64()), table.column(i).cast(pa.float64()))
    table = table.rename_columns([("point_cnt" if n == "point_count" else n) for n in table.schema.names])
    pq.write_table(table, path)
    problems = validate_build(out)
    assert any("xxh3_128" in p and path.name in p for p in problems)
    m = json.loads((out / "manifest.json").read_text())
    for e in m["infos"]:
        if e["path"].endswith(path.name):
            e["xxh3_128"] = file_digest(path)  # a consistent checksum: only the schema check can tell
    (out / "manifest.json").write_text(json.dumps(m))
    problems = validate_build(out)
    assert any("'timestamp'" in p and "double" in p for p in problems)
    assert any("point_count" in p and "missing" in p for p in problems)


def test_validate_catches_a_missing_shard_and_bad_counts(tmp_path: Path, ref: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    m = json.loads((out / "manifest.json").read_text())
    m["counts"]["points"] += 1
    (out / "manifest.json").write_text(json.dumps(m))
    os.remove(out / m["shards"][0]["path"])
    problems = validate_build(out)
    assert any(m["shards"][0]["path"] in p and "missing" in p for p in problems)
    assert any("counts.points" in p for p in problems)
