"""CAD registration and the side-by-side baselines of ``python -m inspect_env baselines``."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import detector
from inspect_env.baselines import BaselineConfig, markdown, score_segments, summarize
from inspect_env.cad_registration import CadRegistrationConfig, cad_correction, registered_depth
from inspect_env.captures import capture_station
from inspect_env.layout import Component

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _cylinder_view(rng, n=3000):
    """Returns on a quarter of a cylinder's side and its top: every direction constrained."""
    part = Component(
        "m", "cylinder", (1.0, 3.0), np.array([1.0, 2.0, 0.5]), np.array([1.0, 0, 0, 0])
    )
    theta, z = rng.uniform(0, np.pi / 2, n), rng.uniform(-1.4, 1.4, n)
    side = np.column_stack([np.cos(theta), np.sin(theta), z])
    r, phi = np.sqrt(rng.uniform(0, 1, n // 3)), rng.uniform(0, np.pi / 2, n // 3)
    top = np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(n // 3, 1.5)])
    return part, part.to_world(np.vstack([side, top]))


def _displace(points, rng, position=0.01, angle=0.005):
    turn = Rotation.from_rotvec(rng.normal(0, angle, 3)).as_matrix()
    center = points.mean(axis=0)
    return (points - center) @ turn.T + center + rng.normal(0, position, 3)


def test_registration_takes_a_pose_error_out():
    rng = np.random.default_rng(0)
    part, points = _cylinder_view(rng)
    moved = _displace(points, rng)
    assert np.abs(part.signed_distance(moved)).mean() > 3e-3
    assert np.abs(registered_depth(moved, part)).max() < 1e-6


def test_registration_keeps_most_of_a_crater():
    rng = np.random.default_rng(1)
    part, points = _cylinder_view(rng)
    radial = points - part.pos
    radial[:, 2] = 0
    crater = np.arange(150)  # side returns pushed 5 mm into the surface
    points[crater] -= 0.005 * radial[crater] / np.linalg.norm(radial[crater], axis=1)[:, None]
    depth = registered_depth(_displace(points, rng), part)
    assert depth[crater].mean() > 0.004
    assert np.abs(depth[150:]).mean() < 5e-4


def test_an_implausible_correction_is_refused():
    rng = np.random.default_rng(2)
    part, points = _cylinder_view(rng)
    far = _displace(points, rng, position=0.0, angle=0.3)  # 17 degrees: not a pose error
    config = CadRegistrationConfig(max_distance=1.0)
    np.testing.assert_array_equal(cad_correction(far, part, config), np.eye(4))


def test_bad_registration_settings_name_the_field():
    with pytest.raises(ValueError, match="CadRegistrationConfig.huber"):
        CadRegistrationConfig(huber=0.0)
    with pytest.raises(ValueError, match="BaselineConfig.stations"):
        BaselineConfig(stations=0)


def test_baselines_score_the_capture_segments_with_every_scorer():
    config = BaselineConfig(
        stations=1, scans_per_station=3, pose_error_position=0.0, pose_error_angle=0.0
    )
    scores = score_segments(detector.load(device="cpu"), config, show_progress=False)
    records = list(capture_station(config.capture, 0))
    assert len(scores["damaged"]) == len(records) > 0
    np.testing.assert_array_equal(scores["damaged"], [r.damaged for r in records])
    assert len(scores["point_mask"]) == sum(r.n_points for r in records)
    for name in ("learned", "thesis_zscore", "cad", "cad_registered"):
        np.testing.assert_array_equal(scores[f"{name}/exact"], scores[f"{name}/error"])
    assert len(scores["cad/exact/points"]) == len(scores["point_mask"])


def test_the_summary_ranks_a_perfect_scorer_first():
    damaged = np.array([0, 0, 0, 1, 1, 0, 1], bool)
    tier = np.array([0, 0, 0, 1, 2, 0, 2])
    mask = np.array([0, 1, 1, 0], bool)
    scores = {"damaged": damaged, "tier": tier, "point_mask": mask}
    for pose in ("exact", "error"):
        scores[f"cad/{pose}"] = damaged.astype(float)
        scores[f"cad/{pose}/points"] = mask.astype(float)
        scores[f"learned/{pose}"] = np.linspace(1, 0, 7)
    summary = summarize(scores)
    assert summary["n_damaged"] == {"easy": 1, "medium": 2}
    assert summary["cad/exact"]["medium"] == {"auroc": 1.0, "recall_at_5_fpr": 1.0}
    assert summary["cad/error"]["per_point_auroc"] == 1.0
    assert summary["learned/exact"]["easy"]["auroc"] < 1.0
    table = markdown(summary, BaselineConfig())
    assert "| cad | exact | 1.000 | 100.0% | 1.000 | 100.0% | 1.000 |" in table
