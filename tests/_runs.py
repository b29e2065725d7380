"""Helpers shared by the training tests: reading a run folder."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def train_steps(run: Path) -> list[dict[str, Any]]:
    """The per-step records of ``RUN/metrics.jsonl`` (``event == "step"``), in order."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["event"] == "step"]


def overfit_one_sample(cfg: Any, sample: Any, steps: int, run: Path) -> tuple[float, float, float, float, Any]:
    """Train ``cfg`` on ``steps`` copies of one ``Sample``, then predict it with the saved model.

    Returns:
        the first step's total loss, the mean of the last 5, the dynamic-point EPE of the predicted
        flow (metres, points with GT segment dynamic and valid flow), that of zero flow, and the model.
    """
    import numpy as np
    import torch

    from flowdet.data import ListSource, collate
    from flowdet.predict import load_run
    from flowdet.train import train

    train(cfg, ListSource([sample] * steps), run, progress=False)
    log = train_steps(run)
    assert len(log) == steps
    first, last = log[0]["total"], float(np.mean([r["total"] for r in log[-5:]]))
    _, model = load_run(run)                       # eval mode, weights from last.pt
    with torch.no_grad():
        out = model(collate([sample]))
    flow = out.full_flow(len(sample.points)).numpy()
    dyn = (sample.segment == 2) & sample.flow_valid
    assert dyn.sum() > 500
    epe = float(np.linalg.norm(flow[dyn] - sample.flow[dyn], axis=1).mean())
    zero_epe = float(np.linalg.norm(sample.flow[dyn], axis=1).mean())
    return first, last, epe, zero_epe, model
