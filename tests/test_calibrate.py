"""Calibrating a checkpoint's segment threshold on a capture, and moving a shape head."""

import numpy as np
import pytest
import torch

import detector
from detector.__main__ import main
from detector.calibrate import calibrate, with_shape_head_of
from detector.checkpoint import save_detector
from detector.dataset import CloudRecord, write_dataset
from detector.evaluate import score_dataset
from detector.scan_scoring import SEGMENT_CHUNK_EXTENT, SEGMENT_CHUNK_POINTS
from detector.scoring import Detector, DetectorNet
from detector.shape_head import ShapeHead, ShapeHeadConfig
from detector.train_classifier import with_head
from tests.test_shape_head import TINY

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _tiny(seed: int, threshold: float = 0.99) -> Detector:
    torch.manual_seed(seed)
    return Detector(DetectorNet(TINY), threshold, {"default": threshold, "thesis_p75": 0.1})


def _capture(root, n=40):
    rng = np.random.default_rng(0)
    records = []
    for i in range(n):
        xy = rng.uniform(-0.5, 0.5, (200, 2))
        z = 3.0 + rng.normal(0, 0.002, 200)
        damaged = i % 4 == 0
        mask = damaged & (np.linalg.norm(xy, axis=1) < 0.15)
        z[mask] += 0.03
        records.append(
            CloudRecord(
                points=np.c_[xy, z].astype(np.float32),
                damage_mask=mask,
                label=i % 4,
                damaged=bool(damaged),
                sensor_pose=np.eye(4),
                tier=2 if damaged else 0,
            )
        )
    return write_dataset(root, records, generator={"name": "discs"}, seed=0, sources=["synthetic"])


def test_the_threshold_flags_the_asked_share_of_normal_segments(tmp_path):
    data = _capture(tmp_path / "val")
    base = _tiny(0)
    calibrated = calibrate(base, data, fpr=0.1)
    chunks = (SEGMENT_CHUNK_POINTS, SEGMENT_CHUNK_EXTENT)
    scores = score_dataset(base, data, chunks=chunks)
    normal = scores["score"][~scores["damaged"]]
    share = np.mean(normal > calibrated.threshold)
    assert 0.1 - 1 / len(normal) - 1e-9 <= share <= 0.1  # the 90th percentile, interpolated
    assert calibrated.thresholds["default"] == calibrated.threshold != base.threshold
    assert calibrated.thresholds["thesis_p75"] == 0.1  # the other rules are kept
    meta = calibrated.metadata["threshold_calibration"]
    assert meta["normal_clouds"] == 30 and meta["previous_default"] == 0.99
    cloud = data[1].points
    np.testing.assert_array_equal(
        calibrated.score(cloud).point_scores, base.score(cloud).point_scores
    )  # the weights are untouched
    with pytest.raises(ValueError, match=r"calibrate.fpr must be a number in \(0, 1\)"):
        calibrate(base, data, fpr=1.5)


def test_a_descriptors_only_head_moves_to_other_damage_networks(tmp_path):
    head = ShapeHead(ShapeHeadConfig(widths=(8,)))
    donor = with_head(_tiny(1), head)
    donor.metadata["shape_head"] = {"chosen": "descriptors"}
    moved = with_shape_head_of(_tiny(0), donor)
    cloud = _capture(tmp_path / "val", n=4)[1].points
    a, b, d = _tiny(0).score(cloud), moved.score(cloud), donor.score(cloud)
    np.testing.assert_array_equal(b.point_scores, a.point_scores)  # damage: the recipient's
    np.testing.assert_array_equal(b.class_probs, d.class_probs)  # class: the donor's head
    assert moved.metadata["shape_head"] == {"chosen": "descriptors"}
    with pytest.raises(ValueError, match="head_from: the checkpoint has no shape head"):
        with_shape_head_of(_tiny(0), _tiny(1))
    reads_global = ShapeHead(ShapeHeadConfig(widths=(8,), use_global_feature=True, global_dim=128))
    with pytest.raises(ValueError, match="global feature"):
        with_shape_head_of(_tiny(0), with_head(_tiny(1), reads_global))


def test_the_command_writes_a_calibrated_checkpoint(tmp_path, capsys):
    _capture(tmp_path / "val")
    model = save_detector(tmp_path / "model.pt", _tiny(0), {"note": "kept"})
    donor = save_detector(
        tmp_path / "donor.pt", with_head(_tiny(1), ShapeHead(ShapeHeadConfig(widths=(8,)))), {}
    )
    out = tmp_path / "out.pt"
    argv = ["calibrate", "--model", str(model), "--data", str(tmp_path / "val"), "--out", str(out)]
    assert main([*argv, "--head-from", str(donor), "--device", "cpu"]) == 0
    assert "default threshold 0.9900 ->" in capsys.readouterr().out
    written = detector.load(out, "cpu")
    assert written.net.shape_head is not None and written.metadata["note"] == "kept"
    assert written.metadata["threshold_calibration"]["fpr"] == 0.05
    assert main([*argv[:-1], str(tmp_path / "other.pt"), "--fpr", "0"]) == 2
    assert "calibrate.fpr" in capsys.readouterr().err and not (tmp_path / "other.pt").exists()
