"""flowdet training: overfitting one sample, exact resume, run-folder rules."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from nusc_flowgt.errors import FlowGTError

from _gt_samples import make_synthetic_sample
from _runs import overfit_one_sample, train_steps
from flowdet.config import apply_overrides, tiny_config
from flowdet.data import ListSource
from flowdet.predict import load_run
from flowdet.train import load_checkpoint, train


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_overfit_one_sample(tmp_path: Path) -> None:
    """Total loss falls >= 80 %; the predicted flow's EPE on dynamic points < half the zero-flow EPE."""
    steps = 100
    sample = make_synthetic_sample(np.random.default_rng(1), num_objects=5, num_background=3000)
    cfg = apply_overrides(tiny_config(), ["train.epochs=1", "train.batch_size=1", "data.augment=false",
                                          "train.lr_max=0.003"])
    first, last, epe, zero_epe, _ = overfit_one_sample(cfg, sample, steps, tmp_path / "run")
    assert last <= 0.2 * first, (first, last)
    assert epe < 0.5 * zero_epe, (epe, zero_epe)


def _resume_cfg():  # type: ignore[no-untyped-def]
    return apply_overrides(tiny_config(), ["train.epochs=3", "train.batch_size=1", "train.keep_checkpoints=2"])


def _resume_source() -> ListSource:
    rng = np.random.default_rng(4)
    return ListSource([make_synthetic_sample(rng, token=f"t{i}", num_objects=3, num_background=800,
                                             points_per_sweep=20) for i in range(2)])


def test_resume_is_exact(tmp_path: Path) -> None:
    """6 steps in one go == 3 steps, stop (mid-epoch), resume for the rest: same parameters, bit for bit."""
    src = _resume_source()
    full = train(_resume_cfg(), src, tmp_path / "full", progress=False)
    assert (full.epoch, full.global_step) == (3, 6)
    part = train(_resume_cfg(), src, tmp_path / "part", max_steps=3, progress=False)
    assert (part.epoch, part.step_in_epoch, part.global_step) == (1, 1, 3)
    done = train(_resume_cfg(), src, tmp_path / "part", resume=True, progress=False)
    assert (done.epoch, done.global_step) == (3, 6)

    a = load_checkpoint(tmp_path / "full" / "last.pt")
    b = load_checkpoint(tmp_path / "part" / "last.pt")
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[n], sb[n]) for n in sa)
    la, lb = train_steps(tmp_path / "full"), train_steps(tmp_path / "part")
    assert [r["global_step"] for r in lb] == list(range(1, 7))
    assert [r["total"] for r in la] == [r["total"] for r in lb]
    assert [r["lr"] for r in la] == [r["lr"] for r in lb]
    # per-epoch checkpoints, the oldest pruned
    assert sorted(p.name for p in (tmp_path / "full" / "checkpoints").iterdir()) == ["epoch_002.pt", "epoch_003.pt"]


def test_run_folder_rules(tmp_path: Path) -> None:
    src = _resume_source()
    cfg = _resume_cfg()
    train(cfg, src, tmp_path / "r", max_steps=1, progress=False)
    with pytest.raises(FlowGTError, match="--resume"):
        train(cfg, src, tmp_path / "r", max_steps=1, progress=False)
    other = apply_overrides(_resume_cfg(), ["train.lr_max=0.01"])
    with pytest.raises(FlowGTError, match="differs"):
        train(other, src, tmp_path / "r", resume=True, progress=False)
    with pytest.raises(FlowGTError, match="not a flowdet run"):
        load_run(tmp_path / "nothing")
