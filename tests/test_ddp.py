"""flowdet training under torchrun: 2 processes, gloo, CPU.

Both ranks hold identical parameters (and BatchNorm statistics) after training on different
samples, rank 0 alone writes the run folder, and a checkpoint written mid-epoch by a 2-process run
resumes, in a fresh torchrun job, to exactly the parameters of an uninterrupted run.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from nusc_flowgt.errors import FlowGTError

from flowdet.data import EpochSampler
from flowdet.distributed import DistContext, DistributedEpochSampler, make_sampler

#: One rank of the job: trains a tiny model on 5 synthetic samples and dumps its parameters and buffers.
_RANK = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np
    import torch
    torch.set_num_threads(1)
    import flowdet.train as T
    from flowdet.config import apply_overrides, tiny_config
    from flowdet.data import ListSource
    from flowdet.distributed import init_from_env, shutdown
    sys.path.insert(0, sys.argv[3])                  # tests/, the home of _gt_samples
    from _gt_samples import make_synthetic_sample

    out, mode = Path(sys.argv[1]), sys.argv[2]
    ctx = init_from_env("cpu")
    models = []
    build = T.build_model
    T.build_model = lambda cfg, dev: models.append(build(cfg, dev)) or models[-1]
    rng = np.random.default_rng(4)
    src = ListSource([make_synthetic_sample(rng, token=f"t{i}", num_objects=3, num_background=600,
                                            points_per_sweep=20) for i in range(5)])
    cfg = apply_overrides(tiny_config(), ["train.epochs=2", "train.batch_size=1", "train.num_workers=0"])

    def dump(name):
        m = models[-1]
        state = {**{"p." + k: v.detach().clone() for k, v in m.named_parameters()},
                 **{"b." + k: v.clone() for k, v in m.named_buffers()}}
        torch.save(state, out / f"{name}-rank{ctx.rank}.pt")

    if mode == "first":
        T.train(cfg, src, out / "full", progress=False)
        dump("full")
        T.train(cfg, src, out / "part", max_steps=4, progress=False)
    else:
        T.train(cfg, src, out / "part", resume=True, progress=False)
        dump("resumed")
    shutdown()
""")


def _torchrun(tmp_path: Path, mode: str) -> None:
    script = tmp_path / "rank.py"
    script.write_text(_RANK)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           str(script), str(tmp_path), mode, str(Path(__file__).resolve().parent)],
                          capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-step run, and a 4-step run resumed to 6 steps by a second torchrun job."""
    out = tmp_path_factory.mktemp("ddp")
    _torchrun(out, "first")
    assert (out / "part" / "last.pt").is_file()
    _torchrun(out, "resume")
    return out


def _load(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)


def test_both_ranks_hold_identical_parameters(runs: Path) -> None:
    r0, r1 = _load(runs / "full-rank0.pt"), _load(runs / "full-rank1.pt")
    _assert_same(r0, r1)
    assert any(k.startswith("b.") and k.endswith("running_mean") for k in r0)
    ckpt = _load(runs / "full" / "last.pt")
    _assert_same({"p." + k: v for k, v in ckpt["model"].items() if "p." + k in r0},
                 {k: v for k, v in r0.items() if k.startswith("p.")})


def test_rank0_writes_the_run_and_states_the_setup(runs: Path) -> None:
    recs = [json.loads(x) for x in (runs / "full" / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in recs if r["event"] == "step"]
    assert [r["global_step"] for r in steps] == [1, 2, 3, 4, 5, 6]   # written once, not once per rank
    assert [r["epoch"] for r in recs if r["event"] == "epoch"] == [0, 1]
    setup = json.loads((runs / "full" / "train_setup.json").read_text())
    # 5 samples over 2 ranks: 3 per rank (padded), batch 1 per rank -> 3 steps per epoch, effective batch 2.
    assert (setup["world_size"], setup["backend"], setup["samples_per_rank"]) == (2, "gloo", 3)
    assert (setup["batch_size_per_rank"], setup["effective_batch_size"]) == (1, 2)
    assert (setup["steps_per_epoch"], setup["total_steps"]) == (3, 6)
    assert "per rank" in setup["batchnorm"] and setup["lr_schedule"]["scaled_with_world_size"] is False
    ckpt = _load(runs / "full" / "last.pt")
    assert ckpt["world_size"] == 2 and len(ckpt["rng_ranks"]) == 2
    assert ckpt["progress"] == {"epoch": 2, "step_in_epoch": 0, "global_step": 6}
    assert ckpt["scheduler"]["total_steps"] == 6


def test_a_checkpoint_resumes_to_the_uninterrupted_result(runs: Path) -> None:
    _assert_same(_load(runs / "resumed-rank0.pt"), _load(runs / "resumed-rank1.pt"))
    _assert_same(_load(runs / "resumed-rank0.pt"), _load(runs / "full-rank0.pt"))
    steps = [json.loads(x) for x in (runs / "part" / "metrics.jsonl").read_text().splitlines()]
    assert [r["global_step"] for r in steps if r["event"] == "step"] == [1, 2, 3, 4, 5, 6]


def test_resume_with_another_world_size_is_refused(runs: Path) -> None:
    from flowdet.train import read_run_config, train

    run = runs / "full"
    with pytest.raises(FlowGTError, match="same torchrun --nproc-per-node"):
        train(read_run_config(run), _FiveSamples(), run, resume=True, progress=False)


class _FiveSamples:
    """A source of 5 samples that are never read (the run is refused before)."""

    def __len__(self) -> int:
        return 5

    def tokens(self) -> list[str]:
        return [f"t{i}" for i in range(5)]

    def read(self, index: int):  # type: ignore[no-untyped-def]
        raise AssertionError("not reached")


# ------------------------------------------------------------------ the sampler (no processes)

def test_distributed_sampler_splits_the_single_process_order() -> None:
    n, seed = 5, 3
    ref = EpochSampler(n, seed=seed)
    ref.set_epoch(2)
    full = ref.order()
    shares = []
    for rank in range(2):
        s = DistributedEpochSampler(n, rank, 2, seed=seed)
        s.set_epoch(2)
        shares.append(list(s))
    assert [len(x) for x in shares] == [3, 3]
    padded = full + full[:1]                                 # 6 = 2 x ceil(5 / 2): wraps to the start
    assert shares[0] == padded[0::2] and shares[1] == padded[1::2]
    assert sorted(set(shares[0] + shares[1])) == list(range(n))
    s = DistributedEpochSampler(n, 1, 2, seed=seed)
    s.set_epoch(2, start=2)                                  # resume after this rank's first 2 samples
    assert list(s) == shares[1][2:] and len(s) == 1
    one = DistributedEpochSampler(n, 0, 1, seed=seed)
    one.set_epoch(2)
    assert list(one) == full
    assert isinstance(make_sampler(n, seed, DistContext()), EpochSampler)
    assert isinstance(make_sampler(n, seed, DistContext(rank=1, world_size=4)), DistributedEpochSampler)
    many = DistributedEpochSampler(3, 6, 8, seed=seed)       # more ranks than samples: still one each
    many.set_epoch(0)
    assert len(list(many)) == 1


def test_syncbatchnorm_conversion_keeps_checkpoints_and_outputs() -> None:
    """What wrap_model does on CUDA: same state-dict keys (checkpoints load into a plain model) and,
    in eval mode (BatchNorm folded into the linear maps), the same outputs."""
    import numpy as np
    from torch import nn

    from flowdet.config import tiny_config
    from flowdet.data import collate
    from _gt_samples import make_synthetic_sample
    from flowdet.train import build_model

    cfg = tiny_config()
    plain = build_model(cfg, torch.device("cpu"))
    synced = nn.SyncBatchNorm.convert_sync_batchnorm(build_model(cfg, torch.device("cpu")))
    assert any(isinstance(m, nn.SyncBatchNorm) for m in synced.modules())
    assert not any(type(m) in (nn.BatchNorm1d, nn.BatchNorm2d) for m in synced.modules())
    with torch.no_grad():                                    # non-trivial running statistics
        for m in synced.modules():
            if isinstance(m, nn.SyncBatchNorm):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    assert list(plain.state_dict()) == list(synced.state_dict())
    plain.load_state_dict(synced.state_dict(), strict=True)
    batch = collate([make_synthetic_sample(np.random.default_rng(2), num_background=500, points_per_sweep=20)])
    plain.eval()
    synced.eval()
    with torch.no_grad():
        a, b = plain(batch), synced(batch)
    for (hm_a, box_a), (hm_b, box_b) in zip(a.heads, b.heads):
        assert torch.equal(hm_a, hm_b) and torch.equal(box_a, box_b)
