"""Helpers shared by the training tests: reading a run folder."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def train_steps(run: Path) -> list[dict[str, Any]]:
    """The per-step records of ``RUN/metrics.jsonl`` (``event == "step"``), in order."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["event"] == "step"]
