"""What the commands print: progress off a terminal, early errors, help and table layout."""
from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _build_support import SPLITS, cached_build

from nusc_flowgt.io import BuildReader
from nusc_flowgt.progress import LineProgress, progress_bar

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    return cached_build(tmp_path_factory, synthetic_mini)


def _run(app_name: str, argv: list[str]) -> int:
    from cli._common import run_app

    app = __import__(f"cli.{app_name}", fromlist=["app"]).app
    try:
        run_app(app, argv)
    except SystemExit as ex:
        return int(ex.code or 0)
    return 0


def test_line_progress_prints_at_a_steady_interval() -> None:
    buf = io.StringIO()
    with LineProgress(buf, unit="steps", fields=("losses",), interval_s=3600) as p:
        task = p.add_task("train", total=10, losses="")
        for i in range(10):
            p.update(task, advance=1, losses=f"total={1.0 / (i + 1):.3f}")
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2                                 # the first step, then the end (interval not reached)
    assert lines[0].startswith("train: 1/10 steps (10.0%), ") and "left ~" in lines[0] and "total=1.000" in lines[0]
    assert lines[1].startswith("train: 10/10 steps (100.0%), ") and "steps/s" in lines[1] and "left" not in lines[1]
    buf = io.StringIO()
    with LineProgress(buf, unit="files", interval_s=0.05) as p:
        task = p.add_task("validating", total=None)
        for i in range(4):
            time.sleep(0.06)
            p.update(task, completed=i + 1, total=4)
    assert [re.match(r"validating: (\d)/4", line).group(1) for line in buf.getvalue().splitlines()] == list("1234")


def test_progress_bar_is_lines_off_a_terminal_and_nothing_when_disabled() -> None:
    from rich.console import Console

    buf = io.StringIO()
    with progress_bar(unit="samples", console=Console(file=buf)) as p:
        p.update(p.add_task("predict", total=2), advance=2)
    assert buf.getvalue() == buf.getvalue().strip() + "\n" and buf.getvalue().startswith("predict: 2/2 samples")
    buf = io.StringIO()
    with progress_bar(enabled=False, console=Console(file=buf)) as p:
        p.update(p.add_task("predict", total=2), advance=2)
    assert buf.getvalue() == ""


def test_progress_bar_on_a_terminal_is_cleared_when_the_work_fails() -> None:
    from rich.console import Console

    buf = io.StringIO()
    with pytest.raises(RuntimeError):
        with progress_bar(console=Console(file=buf, force_terminal=True, width=80)) as p:
            p.update(p.add_task("generating", total=10), advance=3)
            raise RuntimeError("stop")
    done = io.StringIO()
    with progress_bar(console=Console(file=done, force_terminal=True, width=80)) as p:
        p.update(p.add_task("generating", total=10), advance=3)
    # a failed run ends by erasing its line (cursor up, erase line), so the error starts on a clean line;
    # a finished one leaves its bar
    erase = "\r\x1b[1A\x1b[2K"
    assert buf.getvalue().endswith(erase)
    assert not done.getvalue().endswith(erase) and "3/10" in done.getvalue()


@pytest.mark.usefixtures("one_torch_thread")
def test_training_prints_progress_lines_off_a_terminal(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from flowdet.config import apply_overrides, tiny_config
    from flowdet.data import ListSource
    from _gt_samples import make_synthetic_sample
    from flowdet.train import train

    monkeypatch.setenv("FLOWGT_PROGRESS_SECONDS", "0")
    rng = np.random.default_rng(5)
    samples = [make_synthetic_sample(rng, token=f"t{i}", num_objects=2, num_background=200) for i in range(3)]
    train(apply_overrides(tiny_config(), ["train.epochs=1", "train.batch_size=1"]), ListSource(samples),
          tmp_path / "run", progress=True)
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("train: ")]
    assert [ln.split(",")[0] for ln in lines] == ["train: 1/3 steps (33.3%)", "train: 2/3 steps (66.7%)",
                                                  "train: 3/3 steps (100.0%)"]
    assert "steps/s" in lines[0] and "left ~" in lines[0] and "total=" in lines[0]


def test_validate_shows_progress_off_a_terminal(build: Path, capsys: pytest.CaptureFixture[str],
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLOWGT_PROGRESS_SECONDS", "0")
    assert _run("flowgt", ["validate", str(build)]) == 0
    out = capsys.readouterr().out
    n = len(BuildReader(build).manifest["shards"]) + len(BuildReader(build).manifest["infos"])
    assert f"validating: {n}/{n} files (100.0%)" in out and "is a valid build" in out


def test_make_synthetic_checks_its_options_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for argv, words in ((["--version", "v2.0", "--out", str(tmp_path / "a")], "--version 'v2.0' is not supported"),
                        (["--out", str(tmp_path / "f")], "is a file")):
        (tmp_path / "f").write_text("x")
        t0 = time.monotonic()
        assert _run("flowgt", ["make-synthetic", *argv]) == 2
        captured = capsys.readouterr()
        assert words in captured.err and len(captured.err.strip().splitlines()) == 1
        assert "generating" not in captured.out and not (tmp_path / "a").exists()
        assert time.monotonic() - t0 < 5


def test_help_shows_no_value_type_for_flags(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run("flowdet", ["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--resume" in out and "--quiet" in out and "<bool>" not in out and "<int" in out


def test_inspect_titles_and_full_class_names(build: Path, tmp_path: Path) -> None:
    """At 140 columns the instance table of `inspect --sample` keeps class names whole; a build folder
    named build is not titled "build build"."""
    link = tmp_path / "build"
    link.symlink_to(build)
    reader = BuildReader(build)
    token = next(t for t in reader.sample_tokens(SPLITS[0]) if "construction_vehicle" in reader.info(t)["gt_names"])
    env = {**os.environ, "COLUMNS": "140"}
    for argv in (["inspect", str(link)], ["inspect", str(link), "--sample", token]):
        res = subprocess.run([sys.executable, "-m", "cli.flowgt", *argv], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert "build build" not in res.stdout
        assert max(len(line) for line in res.stdout.splitlines()) <= 140
    assert "construction_vehicle" in res.stdout and "construction_ve…" not in res.stdout
