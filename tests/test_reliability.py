"""The reliability (calibration) table of per-point probabilities in ``detector eval``."""

import numpy as np
import pytest
import torch

from detector.dataset import write_dataset
from detector.evaluate import evaluate, write_report
from detector.metrics import reliability
from detector.scoring import Detector, DetectorNet
from tests.test_detector import TINY, records

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_exact_bins_and_calibration_error():
    p = np.array([0.0, 0.0, 0.2, 0.2, 0.95, 0.95, 1.0, 1.0])
    y = np.array([0, 0, 1, 0, 1, 1, 1, 0], bool)
    bins, ece = reliability(p, y)
    assert [(b.low, b.n) for b in bins] == [(0.0, 2), (0.1, 2), (0.9, 4)]
    assert bins[1].observed_frequency == 0.5 and bins[2].mean_probability == pytest.approx(0.975)
    # |0 - 0| * 2 + |0.2 - 0.5| * 2 + |0.975 - 0.75| * 4, over 8 points
    assert ece == pytest.approx((0.6 + 0.9) / 8)


def test_a_calibrated_scorer_has_a_small_error_and_an_overconfident_one_a_large_one():
    rng = np.random.default_rng(0)
    p = rng.random(50_000)
    y = rng.random(50_000) < p
    assert reliability(p, y)[1] < 0.01
    assert reliability(np.where(p > 0.5, 1.0, 0.0), y)[1] > 0.2


def test_bad_probabilities_are_refused():
    with pytest.raises(ValueError, match="within \\[0, 1\\]"):
        reliability(np.array([0.5, 1.5]), np.array([0, 1]))
    with pytest.raises(ValueError, match="differ in length"):
        reliability(np.array([0.5]), np.array([0, 1]))


def test_eval_reports_the_point_reliability(tmp_path):
    data = write_dataset(
        tmp_path / "data",
        records(np.random.default_rng(5), 16, 0.5),
        generator={"name": "skins"},
        seed=0,
        sources=["synthetic"],
    )
    torch.manual_seed(0)
    result = evaluate(Detector(DetectorNet(TINY), threshold=0.5), data)
    rel = result["point_reliability"]
    scores = result["_scores"]
    assert sum(b["n"] for b in rel["bins"]) == len(scores["point_scores"])
    assert rel["ece"] == pytest.approx(reliability(scores["point_scores"], scores["point_mask"])[1])
    report = write_report(result, tmp_path / "report").read_text()
    assert "expected calibration error" in report and "| predicted probability |" in report
    assert (tmp_path / "report" / "reliability.png").exists()
