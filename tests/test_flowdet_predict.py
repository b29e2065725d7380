"""flowdet predict: nuScenes result JSON in the global frame, checked against the devkit's Box."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from nuscenes.eval.common.loaders import load_prediction
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from nusc_flowgt.constants import DETECTION_CLASSES

from _gt_samples import make_synthetic_sample
from flowdet.config import apply_overrides, tiny_config
from flowdet.data import ListSource, collate
from flowdet.model import Detections
from flowdet.predict import default_attribute, detections_to_nusc, load_run, predict
from flowdet.train import train


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _devkit_global(box_w: np.ndarray, vel_w: np.ndarray, global_T_W: np.ndarray) -> Box:
    """The devkit's way: a Box in W, rotated then translated into the global frame."""
    box = Box(box_w[:3], box_w[3:6], Quaternion(axis=[0, 0, 1], angle=float(box_w[6])),
              velocity=(float(vel_w[0]), float(vel_w[1]), 0.0))
    box.rotate(Quaternion(matrix=global_T_W[:3, :3], atol=1e-6))
    box.translate(global_T_W[:3, 3])
    return box


def test_detections_to_global_match_the_devkit() -> None:
    rng = np.random.default_rng(0)
    g = make_synthetic_sample(rng, num_objects=1, num_background=1).global_T_W
    det = Detections(boxes=np.array([[10.0, -3.0, -0.8, 1.9, 4.6, 1.7, 0.7], [-20.0, 5.0, 0.2, 0.7, 0.8, 1.8, -2.9]],
                                    dtype=np.float32),
                     scores=np.array([0.9, 0.4], dtype=np.float32), labels=np.array([0, 8]),
                     velocity=np.array([[5.0, 1.0], [0.05, 0.0]], dtype=np.float32))
    recs = detections_to_nusc(det, "tok", g)
    assert [r["detection_name"] for r in recs] == ["car", "pedestrian"]
    assert [r["attribute_name"] for r in recs] == ["vehicle.moving", "pedestrian.standing"]
    for rec, b, v in zip(recs, det.boxes, det.velocity):
        ref = _devkit_global(b.astype(np.float64), v, g)
        assert np.allclose(rec["translation"], ref.center, atol=1e-5)
        assert np.allclose(rec["size"], ref.wlh, atol=1e-6)
        q = Quaternion(rec["rotation"])
        assert abs(abs(np.dot(q.elements, ref.orientation.elements)) - 1) < 1e-9   # same rotation
        assert np.allclose(rec["velocity"], ref.velocity[:2], atol=1e-5)
        DetectionBox.deserialize(rec)   # the devkit accepts the record


def test_default_attributes() -> None:
    assert default_attribute("car", 0.0) == "vehicle.parked" and default_attribute("car", 3.0) == "vehicle.moving"
    assert default_attribute("bus", 0.1) == "vehicle.stopped" and default_attribute("bicycle", 2.0) == "cycle.with_rider"
    assert default_attribute("barrier", 5.0) == "" and default_attribute("pedestrian", 1.0) == "pedestrian.moving"
    for name in DETECTION_CLASSES:
        for speed in (0.0, 5.0):
            DetectionBox(sample_token="t", detection_name=name, attribute_name=default_attribute(name, speed))


def test_predict_writes_a_result_for_every_sample(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    samples = [make_synthetic_sample(rng, token=f"tok{i}", num_objects=3, num_background=500) for i in range(3)]
    cfg = apply_overrides(tiny_config(), ["train.epochs=1", "train.batch_size=2", "model.score_threshold=0.0",
                                          "model.max_detections=40"])
    train(cfg, ListSource(samples[:2]), tmp_path / "run", progress=False)
    _, model = load_run(tmp_path / "run")
    out_json = tmp_path / "res" / "results.json"
    doc = predict(model, ListSource(samples), out_json, batch_size=2)
    assert sorted(doc["results"]) == ["tok0", "tok1", "tok2"]
    on_disk = json.loads(out_json.read_text())
    assert on_disk == json.loads(json.dumps(doc))
    assert on_disk["meta"]["use_lidar"] is True
    boxes, meta = load_prediction(str(out_json), 500, DetectionBox)
    assert sorted(boxes.sample_tokens) == ["tok0", "tok1", "tok2"]
    # the records are the model's own W detections mapped with each sample's global_T_W
    with torch.no_grad():
        dets = model.detect(model(collate([samples[2]])))[0]
    recs = doc["results"]["tok2"]
    assert 0 < len(recs) == len(dets.scores) <= 40
    for rec, b, v, s in zip(recs, dets.boxes, dets.velocity, dets.scores):
        ref = _devkit_global(b.astype(np.float64), v, samples[2].global_T_W)
        assert rec["detection_score"] == pytest.approx(float(s))
        assert np.allclose(rec["translation"], ref.center, atol=1e-3)
        assert np.allclose(rec["velocity"], ref.velocity[:2], atol=1e-4)
