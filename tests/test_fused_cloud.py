"""The episode's returns fused around a candidate, and the learned detector's second look."""

import numpy as np
import pytest
import torch

from detector.scoring import Detector, DetectorNet
from inspect_env.env.environment import InspectStationEnv
from tests.test_detector import TINY

pytestmark = pytest.mark.usefixtures("torch_one_thread")

ENV = {"n_viewpoints": 24, "lidar": {"rows": 48, "cols": 48}, "damage_sites": 2}


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return Detector(DetectorNet(TINY), threshold=0.5)


def _surveyed(detector, scans=(3, 4, 5)):
    env = InspectStationEnv(detector=detector, **ENV)
    env.reset(seed=0)
    kept = []
    for k in scans:
        env.step(k)
        kept.append(env.last_scan)
    return env, kept


def test_the_fused_cloud_holds_every_scan_s_returns_near_the_point(tiny):
    env, scans = _surveyed(tiny)
    first = scans[0]
    c = int(np.bincount(first.component_id).argmax())
    center = first.points_reported()[first.component_id == c][0]
    cloud = env.fused_cloud(center, c, radius=0.5)
    expected = []
    for scan in scans:
        points = scan.points_reported()
        near = (scan.component_id == c) & (np.linalg.norm(points - center, axis=1) <= 0.5)
        expected.append(points[near])
    np.testing.assert_allclose(cloud.points_world, np.concatenate(expected), atol=1e-5)
    for point, s, i in zip(cloud.points_world, cloud.scan, cloud.index, strict=True):
        np.testing.assert_allclose(point, scans[s].points_reported()[i], atol=1e-5)
    assert cloud.n_scans == sum(len(e) > 0 for e in expected)
    weights = [len(e) for e in expected]
    sensors = [s.sensor_position for s in scans]
    np.testing.assert_allclose(cloud.sensor_world, np.average(sensors, axis=0, weights=weights))
    env.reset(seed=1)
    assert len(env.fused_cloud(center, c, radius=0.5)) == 0  # a new episode forgets


def test_rescoring_scores_the_fused_cloud_from_where_it_was_seen(tiny):
    from detector.scan_scoring import ScanScoringConfig, score_scan

    env, scans = _surveyed(tiny)
    c = int(np.bincount(scans[0].component_id).argmax())
    center = scans[0].points_reported()[scans[0].component_id == c][0]
    result = env.rescore(center, c, radius=0.5)
    cloud = env.fused_cloud(center, c, radius=0.5)
    expected = score_scan(
        tiny, cloud.points_world, ScanScoringConfig(sensor=tuple(cloud.sensor_world))
    )
    np.testing.assert_allclose(result.point_scores, expected.point_scores)
    assert result.point_scores.shape == (len(cloud),)
    with pytest.raises(ValueError, match="radius=0.3 m .* the detector needs 16"):
        env.rescore(center + 100.0, c)


def test_rescoring_needs_a_learned_detector():
    env, scans = _surveyed("oracle", scans=(3,))
    with pytest.raises(ValueError, match="rescore needs a learned detector.*'oracle'"):
        env.rescore(scans[0].points_reported()[0], int(scans[0].component_id[0]))


def test_rescoring_with_another_model_judges_the_same_cloud(tiny):
    torch.manual_seed(1)
    other = Detector(DetectorNet(TINY), threshold=0.5)
    oracle_env, scans = _surveyed("oracle", scans=(3, 4))
    c = int(np.bincount(scans[0].component_id).argmax())
    center = scans[0].points_reported()[scans[0].component_id == c][0]
    result = oracle_env.rescore(center, c, radius=0.5, model=other)
    learned_env, _ = _surveyed(tiny, scans=(3, 4))
    np.testing.assert_allclose(
        result.point_scores, learned_env.rescore(center, c, radius=0.5, model=other).point_scores
    )
    own = learned_env.rescore(center, c, radius=0.5).point_scores
    assert not np.allclose(result.point_scores, own)  # another model, another verdict
