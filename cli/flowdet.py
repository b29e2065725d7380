"""`flowdet`: train the PointPillars + scene-flow correction detector on a build and predict with it."""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, List, Optional

import typer

from nusc_flowgt.errors import FlowGTError

from ._common import new_app, require_build, require_run, run_app

app = new_app(
    "PointPillars + CenterPoint detector with a scene-flow correction module, trained on the output of "
    "[bold]flowgt build-infos[/bold].\n\n"
    "Typical use: [bold]flowdet train --shards OUT --config cpu --out RUN[/bold] -> "
    "[bold]flowdet predict --run RUN --shards OUT --split mini_val --out results.json[/bold]."
)


def _build_config(config: Optional[str], out: Path, resume: bool, overrides: list[str]) -> Any:
    """The run's config (no torch import: a wrong --config fails at once)."""
    import json

    from flowdet.config import apply_overrides, config_from_dict, load_config

    if resume and config is None:
        path = out / "config.json"
        if not path.is_file():
            raise FlowGTError(f"{path} is missing: {out} is not a flowdet run folder")
        return apply_overrides(config_from_dict(json.loads(path.read_text()), where=str(path)), overrides)
    return load_config(config or "cpu", overrides)


def _remove_failed_run(out: Path) -> None:
    """Remove a run folder this command created when training stopped on an error before any checkpoint."""
    if out.is_dir() and not (out / "last.pt").exists():
        shutil.rmtree(out, ignore_errors=True)


@app.command()
def train(
    shards: Path = typer.Option(..., "--shards", help="Build folder written by flowgt build-infos."),
    out: Path = typer.Option(..., "--out", help="Run folder (config, metrics.jsonl, checkpoints)."),
    config: Optional[str] = typer.Option(None, "--config", help="cpu (2-core CPU sized), paper, tiny (tests), "
                                         "second (SECOND, the paper's), second-cpu, or a JSON/YAML file "
                                         "(default cpu; on --resume the run's own config)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="Override train.epochs."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", min=1, help="Override train.batch_size."),
    workers: Optional[int] = typer.Option(None, "--workers", min=0, help="Override train.num_workers."),
    split: Optional[str] = typer.Option(None, "--split", help="Training split (default: train or mini_train)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    no_corrector: bool = typer.Option(False, "--no-corrector", help="Plain baseline: I0 straight to the head."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or auto."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1,
                                            help="Stop (with a checkpoint) after this many steps in all."),
    set_: List[str] = typer.Option([], "--set", help="Config override section.key=value (repeatable)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train a model on a build (AdamW, one-cycle, checkpoint every epoch, exact --resume).

    Multi-GPU: [bold]torchrun --nproc-per-node N -m nusc_flowgt_cli.flowdet train --device cuda ...[/bold]
    (DDP + SyncBatchNorm; effective batch = --batch-size x N; rank 0 writes the run folder).
    """
    from nusc_flowgt.lock import busy_hint, ensure_unlocked

    ensure_unlocked(out, hint=busy_hint(resume=True))  # before the checks below, which would mislead then
    require_build(shards, "--shards")
    last = out / "last.pt"
    if resume and not last.is_file():
        raise FlowGTError(f"--resume: {last} not found, so there is no run to continue in {out}; train "
                          "without --resume")
    if not resume and last.exists():
        raise FlowGTError(f"{out} already holds a run ({last}); pass --resume to continue it or choose another --out")
    overrides = list(set_)
    if epochs is not None:
        overrides.append(f"train.epochs={epochs}")
    if batch_size is not None:
        overrides.append(f"train.batch_size={batch_size}")
    if workers is not None:
        overrides.append(f"train.num_workers={workers}")
    if no_corrector:
        overrides.append("model.corrector=false")
    cfg = _build_config(config, out, resume, overrides)
    from flowdet.data import BuildSource, make_gt_sampler
    from flowdet.distributed import init_from_env, shutdown
    from flowdet.train import train as run_train
    from nusc_flowgt.lock import FolderBusyError

    source = BuildSource(shards, split or cfg.data.train_split or None)
    sampler = make_gt_sampler(shards, cfg.data)
    created = not out.exists()
    ctx = init_from_env(device)  # under torchrun: this rank of the process group; else one process
    try:
        if sampler is not None and not quiet and ctx.is_main:
            typer.echo(f"GT sampling from {shards / 'gtdb'}")
        state = run_train(cfg, source, out, device=device, resume=resume, max_steps=max_steps,
                          gt_sampler=sampler, progress=not quiet)
    except FolderBusyError:
        raise  # the folder is another process's: leave it alone
    except FlowGTError:
        if created and ctx.is_main:
            _remove_failed_run(out)
        raise
    finally:
        shutdown()
    if ctx.is_main:
        typer.echo(f"stopped at epoch {state.epoch}/{cfg.train.epochs}, step {state.global_step}; run in {out}")


@app.command()
def predict(
    run: Path = typer.Option(..., "--run", help="Run folder written by flowdet train."),
    shards: Path = typer.Option(..., "--shards", help="Build folder written by flowgt build-infos."),
    split: str = typer.Option(..., "--split", help="Split to predict, e.g. val or mini_val."),
    out: Path = typer.Option(..., "--out", help="nuScenes result JSON to write."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="A checkpoint (default: RUN/last.pt)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or auto."),
    batch_size: int = typer.Option(1, "--batch-size", min=1),
    workers: int = typer.Option(0, "--workers", min=0),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Write a nuScenes detection result JSON (global frame, one entry per sample of the split)."""
    from nusc_flowgt.lock import ensure_file_unlocked

    ensure_file_unlocked(out)
    require_build(shards, "--shards")
    require_run(run, checkpoint)
    from flowdet.data import BuildSource
    from flowdet.predict import load_run, predict as run_predict

    source = BuildSource(shards, split)  # the build's infos are read before the model is loaded
    _, model = load_run(run, device, checkpoint)
    doc = run_predict(model, source, out, batch_size=batch_size, num_workers=workers,
                      progress=not quiet)
    n = sum(len(v) for v in doc["results"].values())
    typer.echo(f"wrote {out}: {len(doc['results'])} samples, {n} boxes")


# More commands live in their own modules and register themselves on `app`.
from . import cmd_eval  # noqa: E402

cmd_eval.register(app)


def main() -> None:
    """Console-script entry point."""
    run_app(app)


if __name__ == "__main__":
    main()
