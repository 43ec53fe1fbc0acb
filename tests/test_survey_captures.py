"""Survey captures (agents.captures): planner views, labelling rule, resume, bad config."""

import numpy as np
import pytest

import agents.captures as survey
from agents.captures import BlindDetector, SurveyCaptureConfig, survey_capture
from inspect_env.lidar import LidarConfig

TINY = SurveyCaptureConfig(
    stations=2,
    episodes_per_station=2,
    scans=3,
    n_sites=(2, 3),
    clean_fraction=0.0,
    pose_error_fraction=0.5,
    seed=5,
    lidar=LidarConfig(rows=32, cols=32),
)


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    root = tmp_path_factory.mktemp("survey")
    return root, survey_capture(root / "data", TINY, root / "layouts", show_progress=False)


def test_records_follow_the_labelling_rule(captured):
    _, data = captured
    assert len(data) > 0
    assert data.meta["generator"]["labelling"] == survey.LABELLING
    for record in data:
        assert record.n_points >= TINY.min_points
        assert record.damaged == bool(record.damage_mask.any())  # no ambiguous skip


def assert_resumes_to_the_same_records(module, capture, whole, monkeypatch):
    """``capture()`` interrupted in its second station, then rerun, gives ``whole``'s records
    (``module.capture_station`` is what it calls per station)."""
    real, calls = module.capture_station, []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "capture_station", flaky)
    with pytest.raises(KeyboardInterrupt):
        capture()
    monkeypatch.setattr(module, "capture_station", real)
    resumed = capture()
    assert len(calls) == 2 and len(resumed) == len(whole)
    for a, b in zip(resumed, whole, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.damage_mask, b.damage_mask)


def test_survey_capture_resumes_to_the_same_records(captured, tmp_path, monkeypatch):
    root, whole = captured

    def capture():
        return survey_capture(tmp_path / "d", TINY, root / "layouts", show_progress=False)

    assert_resumes_to_the_same_records(survey, capture, whole, monkeypatch)


def test_blind_detector_sees_nothing():
    (result,) = BlindDetector().score_batch([np.zeros((20, 3), np.float32)])
    assert not result.is_damaged and result.point_scores.shape == (20,)
    assert not result.point_scores.any()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("planners", ("greedy", "psychic")),
        ("tiers", ("tiny",)),
        ("pose_error_fraction", 1.5),
        ("min_points", 8),
        ("first_layout_seed", 999_990),
        ("stations", 0),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SurveyCaptureConfig(**{field: value})


def test_cli_reports_a_bad_planner(tmp_path, capsys):
    assert survey.main(["--out", str(tmp_path / "x"), "--planners", "psychic"]) == 2
    assert "planners" in capsys.readouterr().err
