"""Every command that reads a build, on a build with a truncated infos file or damaged shards: one error
line naming the file and what to do, exit status 2, no traceback, nothing written."""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from _build_support import SPLITS, cached_build

from nusc_flowgt.io import BuildReader

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]

SPLIT = SPLITS[0]


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    return cached_build(tmp_path_factory, synthetic_mini)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny model trained for one step on in-memory samples (eval and predict only need a checkpoint)."""
    from flowdet.config import apply_overrides, tiny_config
    from flowdet.data import ListSource
    from _gt_samples import make_synthetic_sample
    from flowdet.train import train

    rng = np.random.default_rng(3)
    samples = [make_synthetic_sample(rng, token=f"t{i}", num_objects=3, num_background=300) for i in range(2)]
    out = tmp_path_factory.mktemp("run") / "run"
    train(apply_overrides(tiny_config(), ["train.epochs=1", "train.batch_size=1"]), ListSource(samples), out,
          max_steps=1, progress=False)
    return out


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _overwrite_middle(path: Path) -> None:
    """Same size, the zip directory at the end intact, the entries in between overwritten."""
    data = bytearray(path.read_bytes())
    a, b = len(data) // 16, len(data) * 15 // 16
    data[a:b] = bytes(range(256)) * ((b - a) // 256) + bytes((b - a) % 256)
    path.write_bytes(bytes(data))


def _damaged_copy(build: Path, dst: Path, kind: str) -> tuple[Path, list[str]]:
    """A private copy of the build with ``kind`` damage; the names of the damaged files."""
    shutil.copytree(build, dst)
    reader = BuildReader(dst)
    if kind == "infos":
        rel = next(e["path"] for e in reader.manifest["infos"] if e["split"] == SPLIT)
        _truncate(dst / rel)
        return dst, [Path(rel).name]
    shards = [e["path"] for e in reader.manifest["shards"]]
    for rel in shards:
        (_truncate if kind == "shard" else _overwrite_middle)(dst / rel)
    return dst, [Path(rel).name for rel in shards]


def _tree(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")}


Argv = Callable[[Path, Path, Path, Path, str], list[str]]

#: (program, argv(build, tmp, run, dataroot, token)) for every command that reads a build.
COMMANDS: dict[str, tuple[str, Argv]] = {
    "inspect": ("flowgt", lambda b, t, r, d, tok: ["inspect", str(b)]),
    "inspect --sample": ("flowgt", lambda b, t, r, d, tok: ["inspect", str(b), "--sample", tok]),
    "render": ("flowgt", lambda b, t, r, d, tok: ["render", "--build", str(b), "--png", str(t / "f.png")]),
    "build-gtdb": ("flowgt", lambda b, t, r, d, tok: ["build-gtdb", "--build", str(b), "--split", SPLIT]),
    "audit": ("flowgt", lambda b, t, r, d, tok: ["audit", "--dataroot", str(d), "--build", str(b),
                                                 "--save", str(t / "audit")]),
    "train": ("flowdet", lambda b, t, r, d, tok: ["train", "--shards", str(b), "--out", str(t / "run2"),
                                                  "--split", SPLIT, "--max-steps", "2", "--quiet"]),
    "train --workers 1": ("flowdet", lambda b, t, r, d, tok: ["train", "--shards", str(b), "--out",
                                                              str(t / "run2"), "--split", SPLIT, "--max-steps",
                                                              "2", "--workers", "1", "--quiet"]),
    "eval": ("flowdet", lambda b, t, r, d, tok: ["eval", "--run", str(r), "--shards", str(b), "--split", SPLIT,
                                                 "--out", str(t / "ev"), "--quiet"]),
    "predict": ("flowdet", lambda b, t, r, d, tok: ["predict", "--run", str(r), "--shards", str(b), "--split",
                                                    SPLIT, "--out", str(t / "p.json"), "--quiet"]),
}
CASES = [(cmd, "infos") for cmd in COMMANDS if cmd not in ("inspect --sample", "train --workers 1")] + \
        [(cmd, "shard") for cmd in COMMANDS if cmd != "inspect"] + \
        [("inspect --sample", "shard bytes"), ("train", "shard bytes")]


@pytest.mark.parametrize("command, kind", CASES)
def test_damaged_build_gives_one_error_line(command: str, kind: str, build: Path, run: Path, synthetic_mini: Path,
                                            tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli._common import run_app

    if COMMANDS[command][0] == "flowgt":
        from cli.flowgt import app
    else:
        from cli.flowdet import app
    token = BuildReader(build).sample_tokens(SPLIT)[0]
    damaged, names = _damaged_copy(build, tmp_path / "build", kind)
    argv = COMMANDS[command][1](damaged, tmp_path, run, synthetic_mini, token)
    before, run_before = _tree(tmp_path), _tree(run)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        run_app(app, argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and any(name in err for name in names), err
    assert "flowgt validate" in err and "rebuild" in err
    assert _tree(tmp_path) == before and _tree(run) == run_before   # nothing written, nothing left behind


def test_validate_names_the_damaged_file(build: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """What the error message advises: `flowgt validate` lists the damaged file (exit 1)."""
    from cli._common import run_app
    from cli.flowgt import app

    damaged, names = _damaged_copy(build, tmp_path / "build", "infos")
    with pytest.raises(SystemExit) as exc:
        run_app(app, ["validate", str(damaged)])
    assert exc.value.code == 1 and names[0] in capsys.readouterr().out
