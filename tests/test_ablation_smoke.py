"""bench/ablation.py: argument defaults and the table/aggregation on hand-made eval metrics (no training)."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any

import pytest

from nusc_flowgt.constants import DETECTION_CLASSES

_PATH = Path(__file__).resolve().parents[1] / "bench" / "ablation.py"
_SPEC = importlib.util.spec_from_file_location("ablation", _PATH)
assert _SPEC is not None and _SPEC.loader is not None
ablation = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(ablation)


def _flow(epe_dyn: float, epe_past: float) -> dict[str, Any]:
    seg = {"count": 10, "EPE": epe_dyn, "AccS": 0.1, "AccR": 0.2, "Outliers": 0.5, "ROutliers": 0.4}
    return {"overall": dict(seg, EPE=epe_dyn / 2), "by_segment": {"background": dict(seg, EPE=0.0),
                                                                  "static_fg": dict(seg, EPE=0.01),
                                                                  "dynamic_fg": seg},
            "dynamic_fg_past_sweeps": dict(seg, EPE=epe_past),
            "threeway": {"EPE_3way": epe_dyn / 3}, "bucketed": {"mean_dynamic_norm_EPE": 0.5}}


def _metrics(bus_dist: float, bus_iou: float | None, mean_ap: float, nds: float, epe_dyn: float) -> dict[str, Any]:
    """An eval metrics dict shaped like flowdet.evaluate.evaluate_run's (values in [0, 1])."""
    classes = {c: {"AP": 0.0, "num_gt": 3, "num_pred": 5, "iou_threshold": 0.5} for c in DETECTION_CLASSES}
    classes["bus"]["AP"] = bus_iou
    dist = {c: (bus_dist if c == "bus" else 0.0) for c in DETECTION_CLASSES}
    return {"detection": {"iou": {"mAP": 0.1, "classes": classes},
                          "nuscenes": {"mean_dist_aps": dist, "mean_ap": mean_ap, "nd_score": nds}},
            "flow": {"model": _flow(epe_dyn, 1.5 * epe_dyn), "zero_flow": _flow(2.0, 3.0)}}


def test_quick_defaults_and_explicit_values() -> None:
    a = ablation.parse_args(["--quick"])
    assert (a.seeds, a.steps, a.scenes, a.nsweeps) == ([0], 20, 4, 5)
    b = ablation.parse_args(["--seeds", "3", "4", "5", "--steps", "7"])
    assert (b.seeds, b.steps, b.scenes) == ([3, 4, 5], 7, 10)
    with pytest.raises(SystemExit):
        ablation.parse_args(["--scenes", "1"])


def test_summarize_known_values() -> None:
    s = ablation.summarize([1.0, 3.0, None])
    assert s["mean"] == 2.0 and s["n"] == 2 and math.isclose(s["std"], math.sqrt(2.0))
    assert ablation.summarize([None])["mean"] is None
    assert ablation.summarize([5.0])["std"] == 0.0


def test_aggregate_pairs_seeds_and_scales_to_percent() -> None:
    per_run = {"baseline": {0: _metrics(0.10, 0.05, 0.20, 0.30, 2.0), 1: _metrics(0.20, None, 0.30, 0.40, 2.0)},
               "learned": {0: _metrics(0.16, 0.10, 0.25, 0.35, 1.0), 1: _metrics(0.22, 0.20, 0.31, 0.41, 0.5)},
               "gt_bound": {0: _metrics(0.20, 0.10, 0.25, 0.35, 1.0), 1: _metrics(0.26, 0.20, 0.31, 0.41, 0.5)},
               "zero_bound": {0: _metrics(0.12, 0.10, 0.25, 0.35, 2.0), 1: _metrics(0.18, 0.20, 0.31, 0.41, 2.0)}}
    agg = ablation.aggregate(per_run)
    bus = agg["detection"]["dist/bus"]
    assert math.isclose(bus["baseline"]["mean"], 15.0) and math.isclose(bus["learned"]["mean"], 19.0)
    assert math.isclose(bus["learned - baseline"]["mean"], 4.0)          # (6 + 2) / 2 points
    assert math.isclose(bus["learned - baseline"]["std"], math.sqrt(8.0))  # stdev of 6 and 2
    assert math.isclose(bus["gt_bound - zero_bound"]["mean"], 8.0)
    assert math.isclose(bus["learned - zero_bound"]["mean"], 4.0)
    iou_bus = agg["detection"]["iou/bus"]
    assert iou_bus["baseline"]["n"] == 1 and iou_bus["learned - baseline"]["n"] == 1  # seed 1 baseline AP missing
    assert math.isclose(iou_bus["learned - baseline"]["mean"], 5.0)
    dyn = agg["flow"]["EPE dynamic foreground (m)"]
    assert math.isclose(dyn["learned"]["mean"], 0.75) and math.isclose(dyn["learned/zero"]["mean"], 0.375)
    past = agg["flow"]["EPE dynamic foreground, sweeps k > 0 (m)"]
    assert math.isclose(past["learned"]["mean"], 1.125) and math.isclose(past["zero_flow"]["mean"], 3.0)
    md = ablation.table_markdown(agg)
    assert "| bus | 3 | 15.0 ± 7.1 | 19.0 ± 4.2 | 23.0 ± 4.2 | 15.0 ± 4.2 |" in md
    assert "| bus | +4.0 ± 2.8 | +8.0 ± 2.8 | +8.0 ± 0.0 | +4.0 ± 0.0 |" in md
    assert "| EPE dynamic foreground (m) | 2.000 ± 0.000 | 0.750 ± 0.354 | 0.38 ± 0.18 |" in md
    claims = ablation.claims_markdown(agg)
    assert "| bus | +8.0 ± 0.0 | +4.0 ± 0.0 | 0.50 |" in claims
