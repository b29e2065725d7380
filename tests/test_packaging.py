"""The installed package: the package list of pyproject.toml, and a wheel installed non-editable into a
fresh environment that runs the main commands from a folder outside the source tree."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: What the wheel is built from (everything pyproject.toml names).
_SOURCES = ("pyproject.toml", "README.md", "cli", "nusc_flowgt", "flowdet", "data_schema")


def _pyproject() -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_every_package_folder_is_listed() -> None:
    """pyproject.toml lists its packages one by one (two install under other names): a new
    sub-package folder that is not listed would be missing from the wheel."""
    st = _pyproject()["tool"]["setuptools"]
    listed = set(st["packages"])
    mapped = st["package-dir"]
    folders = {}
    for name in listed:
        top, _, rest = name.partition(".")
        base = mapped.get(name) or (str(Path(mapped[top], *rest.split("."))) if top in mapped and rest else None)
        folders[name] = ROOT / (base if base else Path(*name.split(".")))
    for name, folder in folders.items():
        assert (folder / "__init__.py").is_file(), f"{name} -> {folder} is not a package folder"
    on_disk = {p.parent.resolve() for top in ("nusc_flowgt", "flowdet", "cli") for p in (ROOT / top).rglob("__init__.py")}
    on_disk.add((ROOT / "data_schema").resolve())
    assert on_disk == {f.resolve() for f in folders.values()}


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 300) -> str:
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{' '.join(cmd)} exited {res.returncode}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res.stdout + res.stderr


@pytest.mark.slow
def test_wheel_installed_elsewhere_runs_the_main_commands(tmp_path: Path) -> None:
    """Build the wheel from a copy of the sources, install it (no deps: those of this environment) into
    a new venv, and run make-synthetic -> build-infos -> validate -> build-gtdb -> train from a folder
    that is not the source tree."""
    t0 = time.time()
    src = tmp_path / "src"
    src.mkdir()
    for name in _SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
          "-w", str(dist), str(src)], tmp_path, dict(os.environ))
    (wheel,) = dist.glob("nusc_flowgt-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for f in ("infos", "shard", "manifest", "gtdb"):
        assert f"nusc_flowgt/data_schema/v3/{f}.json" in names
    assert "nusc_flowgt_cli/flowgt.py" in names and "nusc_flowgt_cli/flowdet.py" in names
    assert not [n for n in names if n.split("/")[0] in ("cli", "data_schema")]  # no generic top-level names

    env_dir = tmp_path / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # The dependencies are those of this environment: its site-packages as plain path entries (its .pth
    # files, among them the editable install's finder, are not run).
    import site as this_site

    (site / "_deps.pth").write_text("\n".join(this_site.getsitepackages()) + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["COLUMNS"] = "160"
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--quiet", "--no-deps", "--no-index",
          str(wheel)], tmp_path, env)

    work = tmp_path / "work"
    work.mkdir()
    where = _run([str(py), "-c", "import nusc_flowgt, nusc_flowgt_cli, flowdet; from nusc_flowgt.schema import "
                  "schema_dir; print(nusc_flowgt.__file__, nusc_flowgt_cli.__file__, flowdet.__file__, schema_dir())"],
                 work, env)
    for path in where.split():
        assert Path(path).resolve().is_relative_to(site.resolve()), where
    bin_ = env_dir / "bin"
    _run([str(bin_ / "flowgt"), "make-synthetic", "--version", "v1.0-mini", "--out", "data", "--scenes", "2",
          "--duration", "2.5", "--seed", "0"], work, env)
    _run([str(bin_ / "flowgt"), "build-infos", "--dataroot", "data", "--version", "v1.0-mini", "--out", "build"],
         work, env)
    assert "is a valid build" in _run([str(bin_ / "flowgt"), "validate", "build"], work, env)
    _run([str(bin_ / "flowgt"), "build-gtdb", "--build", "build"], work, env)
    assert (work / "build" / "gtdb" / "manifest.json").is_file()
    out = _run([str(bin_ / "flowdet"), "train", "--shards", "build", "--config", "tiny", "--out", "run",
                "--epochs", "1"], work, env)
    assert "stopped at epoch 1/1" in out
    assert (work / "run" / "last.pt").is_file()
    print(f"wheel build, install and the five commands: {time.time() - t0:.1f} s")


def test_setup_installs_once_whatever_extras_alternate(tmp_path: Path) -> None:
    """scripts/setup.sh stamps each installed extra: demo.sh (test) and test.sh (test,ray) in turn install
    only what is missing, and nothing once both have run."""
    (tmp_path / "scripts").mkdir()
    shutil.copy2(ROOT / "scripts" / "setup.sh", tmp_path / "scripts" / "setup.sh")
    shutil.copy2(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    log = tmp_path / "pip.log"
    fake = tmp_path / ".venv" / "bin" / "python"
    fake.parent.mkdir(parents=True)
    fake.write_text(f'#!/bin/sh\necho "$*" >> "{log}"\n')  # records the pip calls instead of running them
    fake.chmod(0o755)

    def setup(extras: str) -> list[str]:
        before = log.read_text().splitlines() if log.exists() else []
        subprocess.run(["bash", "scripts/setup.sh"], cwd=tmp_path, env={**os.environ, "EXTRAS": extras}, check=True)
        after = log.read_text().splitlines() if log.exists() else []
        return [line for line in after[len(before):] if " -e " in f" {line} "]

    assert setup("test") == ["-m pip install --quiet -e .[test]"]
    assert setup("test,ray") == ["-m pip install --quiet -e .[ray,test]"]
    assert setup("test") == [] and setup("test,ray") == [] and setup("ray") == []
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text() + "\n# changed\n")
    assert setup("test") == ["-m pip install --quiet -e .[test]"]   # a new project state starts again
