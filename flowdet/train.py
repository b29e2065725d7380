"""Training loop: AdamW + one-cycle, gradient clipping, checkpoints, exact resume, JSON-lines metrics.

A run folder holds ``config.json`` (the whole config), ``metrics.jsonl`` (one JSON object per
step and per epoch), ``last.pt`` (the newest checkpoint) and ``checkpoints/epoch_NNN.pt``.
A checkpoint holds the model, optimizer and scheduler states, the position (epoch, step in the
epoch, global step) and every RNG state, so resuming continues exactly where the run stopped:
the sample order of an epoch and each sample's augmentation are functions of the seed, the
epoch and the sample index (:mod:`flowdet.data`), and the sampler skips the batches already done.

Under ``torchrun --nproc-per-node N`` (a process group joined by :func:`flowdet.distributed.init_from_env`)
the same function trains data-parallel: DistributedDataParallel, SyncBatchNorm on CUDA, each rank
its share of the epoch's order, effective batch ``batch_size x N``; rank 0 alone writes the run
folder, which then also holds ``train_setup.json`` (world size, batch sizes, steps, LR schedule).
See :mod:`flowdet.distributed`.
"""
from __future__ import annotations

import json
import math
import os
import random
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable

import numpy as np
import torch
from torch.utils.data import DataLoader

from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.lock import FolderLock, busy_hint
from nusc_flowgt.progress import progress_bar

from flowdet.augment import GTSampler
from flowdet.config import FlowDetConfig, config_from_dict
from flowdet.data import FlowDetDataset, SampleSource, collate
from flowdet.distributed import DistContext
from flowdet.distributed import context as dist_context
from flowdet.distributed import describe, make_sampler, training_setup, wrap_model
from flowdet.losses import FlowDetLoss
from flowdet.model import FlowDet

CHECKPOINT_VERSION = 1


@dataclass
class TrainProgress:
    """Where a run is: epochs done, batches done in the current epoch, optimizer steps in all."""

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0


def resolve_device(device: str) -> torch.device:
    """``"cpu"``, ``"cuda"`` (``"cuda:N"``) or ``"auto"`` -> a torch device; CUDA must exist if asked for."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise FlowGTError(f"--device {device}: this torch build sees no CUDA device; use --device cpu")
    try:
        return torch.device(device)
    except RuntimeError:
        raise FlowGTError(f"--device {device!r}: use cpu, cuda or auto") from None


def build_model(cfg: FlowDetConfig, device: torch.device) -> FlowDet:
    """A freshly initialised model (initialisation seeded from ``cfg.train.seed``)."""
    torch.manual_seed(cfg.train.seed)
    return FlowDet(cfg).to(device)


def steps_per_epoch(num_samples: int, batch_size: int) -> int:
    """Batches per epoch (the last one may be smaller)."""
    return math.ceil(num_samples / batch_size)


def _rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """This process's RNG states; with a CUDA ``device`` (one rank of several) only that GPU's."""
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                             "python": random.getstate()}
    if device is not None and device.type == "cuda":
        state["cuda_device"] = torch.cuda.get_rng_state(device)
    elif torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any], device: torch.device | None = None) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda_device" in state and device is not None and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda_device"], device)
    elif "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint (on CPU); FlowGTError if missing or unreadable."""
    if not path.is_file():
        raise FlowGTError(f"checkpoint {path} does not exist; train first (flowdet train) or pass --run RUN")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - a truncated or foreign file
        raise FlowGTError(f"checkpoint {path} cannot be read ({err}); delete it and resume from an epoch file") from None
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise FlowGTError(f"checkpoint {path} has version {ckpt.get('version')}, expected {CHECKPOINT_VERSION}")
    return ckpt


def read_run_config(run_dir: Path) -> FlowDetConfig:
    """The config a run was trained with (``RUN/config.json``)."""
    path = run_dir / "config.json"
    if not path.is_file():
        raise FlowGTError(f"{path} is missing: {run_dir} is not a flowdet run folder")
    return config_from_dict(json.loads(path.read_text()), where=str(path))


def _trim_metrics(path: Path, global_step: int) -> None:
    """Drop metric lines written after the checkpoint being resumed (they will be written again)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("global_step", 0) <= global_step:
            keep.append(line)
    path.write_text("".join(k + "\n" for k in keep))


def train(cfg: FlowDetConfig, source: SampleSource, run_dir: str | Path, *, device: str = "cpu",
          resume: bool = False, max_steps: int | None = None, gt_sampler: GTSampler | None = None,
          progress: bool = True) -> TrainProgress:
    """Train (or resume training) a model and write the run folder (see :func:`_train`).

    ``cfg.train.deterministic`` switches torch's deterministic algorithms on for the call only. The
    run folder is locked (:class:`nusc_flowgt.lock.FolderLock`) by the process that writes it (rank 0
    under torchrun) before it is looked at, until training ends: a second training into it raises
    :class:`nusc_flowgt.lock.FolderBusyError` at once (under torchrun the job then ends with rank 0).
    """
    import torch.utils.deterministic as tud

    main = dist_context().is_main
    lock: AbstractContextManager[object] = (FolderLock(run_dir, what="flowdet train", hint=busy_hint(resume=True))
                                            if main else nullcontext())
    with lock:
        was = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
               tud.fill_uninitialized_memory)
        torch.use_deterministic_algorithms(cfg.train.deterministic, warn_only=True)
        tud.fill_uninitialized_memory = False  # every output we read is written first; filling only costs time
        try:
            return _train(cfg, source, run_dir, device=device, resume=resume, max_steps=max_steps,
                          gt_sampler=gt_sampler, progress=progress)
        finally:
            torch.use_deterministic_algorithms(was[0], warn_only=was[1])
            tud.fill_uninitialized_memory = was[2]


class RunFolder:
    """The files of one run folder and the rules for writing it.

    ``config.json`` (the whole config), ``metrics.jsonl`` (one JSON object per step and per epoch),
    ``train_setup.json``, ``last.pt`` (the newest checkpoint) and ``checkpoints/epoch_NNN.pt`` (the
    newest ``keep`` epoch checkpoints). Only the main process writes (rank 0 under torchrun).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.last = self.path / "last.pt"
        self.metrics = self.path / "metrics.jsonl"
        self.checkpoints = self.path / "checkpoints"

    def check(self, cfg: FlowDetConfig, resume: bool) -> None:
        """Refuse a resume whose config differs from the run's, and a new run into a used folder."""
        if resume:
            saved = read_run_config(self.path)
            if saved.to_dict() != cfg.to_dict():
                raise FlowGTError(f"{self.path / 'config.json'} differs from the config given; resume with the "
                                  "run's own config (omit --config) or train into a new --out")
        elif self.last.exists():
            raise FlowGTError(f"{self.path} already holds a run ({self.last}); pass --resume to continue it or "
                              "choose another --out")

    def create(self, cfg: FlowDetConfig) -> None:
        """Make the folder and write ``config.json``."""
        self.path.mkdir(parents=True, exist_ok=True)
        self.checkpoints.mkdir(exist_ok=True)
        (self.path / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")

    def write_setup(self, setup: dict[str, Any]) -> None:
        """Write ``train_setup.json`` (world size, batch sizes, steps, LR schedule)."""
        (self.path / "train_setup.json").write_text(json.dumps(setup, indent=2) + "\n")

    def save(self, ckpt: dict[str, Any], epoch: int | None, keep: int) -> None:
        """Write ``last.pt``; with ``epoch`` also ``checkpoints/epoch_NNN.pt``, keeping the newest ``keep``."""
        _atomic_save(ckpt, self.last)
        if epoch is not None:
            _atomic_save(ckpt, self.checkpoints / f"epoch_{epoch:03d}.pt")
            files = sorted(self.checkpoints.glob("epoch_*.pt"))
            for old in files[:max(0, len(files) - keep)]:
                old.unlink()


@dataclass
class _Training:
    """What one training holds: the model (``net`` is what is called: ``model`` wrapped for
    data parallelism, or ``model`` itself), its optimizer and one-cycle schedule, and the position."""

    model: FlowDet
    net: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.OneCycleLR
    state: TrainProgress
    steps_per_epoch: int
    total_steps: int

    def checkpoint(self, cfg: FlowDetConfig, rng_ranks: list[dict[str, Any]], world_size: int) -> dict[str, Any]:
        """The checkpoint of this moment (``rng_ranks``: every rank's RNG states, by rank)."""
        return {"version": CHECKPOINT_VERSION, "config": cfg.to_dict(), "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "progress": vars(self.state).copy(), "rng": rng_ranks[0], "rng_ranks": rng_ranks,
                "world_size": world_size}

    def restore(self, ckpt: dict[str, Any]) -> None:
        """Load the model, optimizer, schedule and position of ``ckpt`` (RNG states: the caller)."""
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.state = TrainProgress(**ckpt["progress"])


def _start_training(cfg: FlowDetConfig, n_samples: int, ctx: DistContext, dev: torch.device) -> tuple[_Training, bool]:
    """A new model (seeded), its AdamW optimizer and one-cycle schedule over the run's steps.

    Returns the training and whether SyncBatchNorm is used.
    """
    tc = cfg.train
    model = build_model(cfg, dev)
    net, sync_bn = wrap_model(model, ctx, dev)
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr_max / tc.div_factor,
                                  weight_decay=tc.weight_decay, betas=(0.95, 0.99))
    spe = steps_per_epoch(ctx.samples_per_rank(n_samples), tc.batch_size)
    total = spe * tc.epochs
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=tc.lr_max, total_steps=total, pct_start=tc.pct_start, div_factor=tc.div_factor,
        final_div_factor=tc.final_div_factor, base_momentum=0.85, max_momentum=0.95)
    return _Training(model, net, optimizer, scheduler, TrainProgress(), spe, total), sync_bn


class _MetricsLog:
    """``metrics.jsonl`` lines (one per step, one per finished epoch) and the progress bar's losses."""

    def __init__(self, file: IO[str], bar: Any, task: Any) -> None:
        self.file, self.bar, self.task = file, bar, task
        self.t0 = time.time()

    def _write(self, rec: dict[str, Any]) -> None:
        self.file.write(json.dumps(rec) + "\n")
        self.file.flush()

    def step(self, state: TrainProgress, logs: dict[str, float], lr: float, grad_norm: float) -> None:
        """After an optimizer step: its position, learning rate, gradient norm, time and losses."""
        self._write({"event": "step", "epoch": state.epoch, "step": state.step_in_epoch,
                     "global_step": state.global_step, "lr": lr, "grad_norm": grad_norm,
                     "time_s": round(time.time() - self.t0, 3), **logs})
        self.bar.update(self.task, advance=1, losses=" ".join(
            f"{k}={logs[k]:.3f}" for k in ("total", "heatmap", "box", "offset", "seg_ce") if k in logs))

    def epoch(self, state: TrainProgress, means: dict[str, float]) -> None:
        """After the epoch ``state.epoch - 1`` ended: the mean of each loss over its steps."""
        self._write({"event": "epoch", "epoch": state.epoch - 1, "global_step": state.global_step,
                     "time_s": round(time.time() - self.t0, 3), **means})


def _train(cfg: FlowDetConfig, source: SampleSource, run_dir: str | Path, *, device: str,
           resume: bool, max_steps: int | None, gt_sampler: GTSampler | None,
           progress: bool) -> TrainProgress:
    """Train (or resume training) a model and write the run folder.

    Args:
        cfg: the configuration (on resume it must equal the run's ``config.json``).
        source: training samples.
        run_dir: the run folder.
        device: ``cpu``, ``cuda`` or ``auto``.
        resume: continue from ``RUN/last.pt``.
        max_steps: stop (with a checkpoint) after this many optimizer steps in all.
        gt_sampler: GT-database sampler for augmentation, or None.
        progress: show the progress with the losses (a bar on a terminal, else a line at a steady interval).

    Returns:
        Where the run stopped.
    """
    run = RunFolder(run_dir)
    ctx = dist_context()                       # one process, or this rank of a torchrun job
    dev = ctx.device(resolve_device(device))
    tc = cfg.train
    if len(source) == 0:
        raise FlowGTError("the training split has no samples; check --shards and --split")
    run.check(cfg, resume)
    ctx.barrier()                              # every rank has checked the folder before rank 0 writes
    if ctx.is_main:
        run.create(cfg)
    tr, sync_bn = _start_training(cfg, len(source), ctx, dev)
    if resume:
        _resume(tr, run, ctx, dev)
    else:
        if ctx.is_main:
            run.metrics.write_text("")
        torch.manual_seed(tc.seed)
    setup = training_setup(len(source), tc.batch_size, tc.epochs, {
        "lr_max": tc.lr_max, "pct_start": tc.pct_start, "div_factor": tc.div_factor,
        "final_div_factor": tc.final_div_factor}, ctx, sync_bn, dev)
    if ctx.is_main:
        run.write_setup(setup)
        if progress and ctx.enabled:
            print(describe(setup), flush=True)

    dataset = FlowDetDataset(source, cfg.data, train=True, seed=tc.seed, gt_sampler=gt_sampler)
    sampler = make_sampler(len(source), tc.seed, ctx)
    criterion = FlowDetLoss(cfg)

    def save(epoch_file: bool) -> None:
        rng = ctx.gather(_rng_state(dev if ctx.enabled else None))  # every rank's, by rank
        if ctx.is_main:
            run.save(tr.checkpoint(cfg, rng, ctx.world_size), tr.state.epoch if epoch_file else None,
                     tc.keep_checkpoints)
        ctx.barrier()                          # the checkpoint exists before any rank goes on

    tr.model.train()
    log_path = run.metrics if ctx.is_main else Path(os.devnull)   # rank 0 logs
    with progress_bar(enabled=progress and ctx.is_main, unit="steps", fields=("losses",)) as bar, \
            log_path.open("a") as log_file:
        log = _MetricsLog(log_file, bar, bar.add_task("train", total=tr.total_steps,
                                                      completed=tr.state.global_step, losses=""))
        while tr.state.epoch < tc.epochs and (max_steps is None or tr.state.global_step < max_steps):
            dataset.set_epoch(tr.state.epoch)
            sampler.set_epoch(tr.state.epoch, start=tr.state.step_in_epoch * tc.batch_size)
            loader = DataLoader(dataset, batch_size=tc.batch_size, sampler=sampler, collate_fn=collate,
                                num_workers=tc.num_workers, pin_memory=dev.type == "cuda",
                                generator=torch.Generator().manual_seed(tc.seed + tr.state.epoch))
            means = _train_epoch(tr, loader, criterion, cfg, ctx, dev, max_steps,
                                 lambda logs, lr, gn: log.step(tr.state, logs, lr, gn))
            finished = tr.state.step_in_epoch >= tr.steps_per_epoch
            if finished:
                tr.state.epoch += 1
                tr.state.step_in_epoch = 0
                log.epoch(tr.state, means)
            save(epoch_file=finished)
    ctx.broadcast_buffers(tr.model)            # every rank ends with rank 0's BatchNorm statistics
    return tr.state


def _resume(tr: _Training, run: RunFolder, ctx: DistContext, dev: torch.device) -> None:
    """Continue from ``RUN/last.pt``: states, position, this rank's RNG; metrics after it dropped."""
    ckpt = load_checkpoint(run.last)
    if int(ckpt.get("world_size", 1)) != ctx.world_size:
        raise FlowGTError(f"{run.last} was written by a run of {ckpt.get('world_size', 1)} process(es), this one "
                          f"has {ctx.world_size}: resume with the same torchrun --nproc-per-node (the epoch "
                          "position counts per-process batches)")
    tr.restore(ckpt)
    ranks = ckpt.get("rng_ranks")
    _set_rng_state(ranks[ctx.rank] if ranks else ckpt["rng"], dev if ctx.enabled else None)
    if ctx.is_main:
        _trim_metrics(run.metrics, tr.state.global_step)


def _train_epoch(tr: _Training, loader: DataLoader[Any], criterion: FlowDetLoss, cfg: FlowDetConfig, ctx: DistContext,
                 dev: torch.device, max_steps: int | None,
                 on_step: Callable[[dict[str, float], float, float], None]) -> dict[str, float]:
    """The optimizer steps of one epoch (from where ``tr.state`` stands), until the loader or ``max_steps``
    ends; ``on_step(logs, lr, grad_norm)`` after each. Returns the mean of every logged loss over them."""
    sums: dict[str, float] = {}
    n_batches = 0
    for batch in loader:
        batch = batch.to(dev)
        criterion.progress = tr.state.global_step / tr.total_steps
        out = tr.net(batch)
        loss, logs = criterion(tr.model, out, batch)
        tr.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(tr.model.parameters(), cfg.train.grad_clip)
        lr = tr.optimizer.param_groups[0]["lr"]          # the rate this step uses
        tr.optimizer.step()
        tr.scheduler.step()
        tr.state.global_step += 1
        tr.state.step_in_epoch += 1
        n_batches += 1
        logs = ctx.mean_logs(logs)             # means over the ranks
        for k, v in logs.items():
            sums[k] = sums.get(k, 0.0) + v
        on_step(logs, lr, float(grad_norm))
        if max_steps is not None and tr.state.global_step >= max_steps:
            break
    return {k: v / max(n_batches, 1) for k, v in sums.items()}
