"""The evidence map, the finding rule and scan registration, on hand-built cases."""

import math

import numpy as np
import pytest

from inspect_env.env.detectors import BatchDetector
from inspect_env.env.evidence import EvidenceConfig, EvidenceMap
from inspect_env.env.registration import scan_correction
from inspect_env.env.task import average_precision, match_detections, segment_verdict
from tests.fakes import FakeDetector

RES = 0.02


def _patch(center, half=0.05, step=0.005, z=0.0):
    """A flat square of points (z = const) around ``center`` (x, y)."""
    xs = np.arange(-half, half + 1e-9, step)
    x, y = np.meshgrid(xs + center[0], xs + center[1])
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def _map(evidence: float = 4.0, **overrides) -> EvidenceMap:
    config = EvidenceConfig(**{"resolution": RES, **overrides})
    return EvidenceMap(config, detection_evidence=evidence)


def _add(evidence_map, points, log_odds, independent=False, component=0):
    n = len(points)
    evidence_map.add_scan(points, np.full(n, component), np.full(n, float(log_odds)), independent)


def test_two_looks_give_more_evidence_than_one_and_clean_stays_clean():
    points = _patch((0.0, 0.0))
    one, two = _map(), _map()
    _add(one, points, 1.5)
    _add(two, points, 1.5)
    _add(two, points, 1.5)
    assert np.all(two.log_odds > one.log_odds)
    np.testing.assert_allclose(two.log_odds, 3.0)  # a look adds its mean log-odds per cell
    clean = _map()
    for _ in range(10):
        _add(clean, points, -2.0)
    assert np.all(clean.log_odds < 0) and not clean.detections
    assert np.all(clean.log_odds >= -clean.config.clamp)  # kept within the clamp
    assert np.all(clean.scans == 10)


def test_mean_per_look_for_correlated_detectors_sum_for_independent_ones():
    points = np.repeat(np.array([[0.001, 0.001, 0.0]]), 5, axis=0)  # five returns, one cell
    mean, total = _map(), _map()
    _add(mean, points, 1.0)
    _add(total, points, 1.0, independent=True)
    assert len(mean) == len(total) == 1
    assert mean.log_odds[0] == pytest.approx(1.0) and total.log_odds[0] == pytest.approx(5.0)
    assert mean.returns[0] == 5


def test_memory_grows_with_the_surface_seen_not_the_scans_taken():
    evidence_map = _map()
    points = _patch((0.0, 0.0))
    _add(evidence_map, points, -1.0)
    cells = len(evidence_map)
    for _ in range(20):
        _add(evidence_map, points, -1.0)
    assert len(evidence_map) == cells
    _add(evidence_map, _patch((1.0, 0.0)), -1.0, component=2)
    assert len(evidence_map) == 2 * cells
    summary = evidence_map.component_summary(3)
    assert summary["cells"].tolist() == np.bincount(evidence_map.component, minlength=3).tolist()
    assert summary["max_log_odds"].tolist() == [0.0, 0.0, 0.0]  # nothing positive


def test_a_growing_detection_keeps_its_id_and_merges_keep_the_oldest():
    evidence_map = _map()
    _add(evidence_map, _patch((0.0, 0.0), half=0.02), 3.0)
    (first,) = evidence_map.detections
    assert first.first_scan == 1 and first.scans == 1
    _add(evidence_map, _patch((0.04, 0.0), half=0.03), 3.0)  # overlaps and extends it
    (grown,) = evidence_map.detections
    assert grown.id == first.id and grown.cells > first.cells and grown.scans == 2
    _add(evidence_map, _patch((0.5, 0.0), half=0.02), 3.0)  # a second, separate one
    assert {d.id for d in evidence_map.detections} == {first.id, first.id + 1}
    _add(evidence_map, _patch((0.25, 0.0), half=0.23), 3.0)  # bridges both
    (merged,) = evidence_map.detections
    assert merged.id == first.id


def test_returns_that_move_a_cells_centre_relink_the_detections():
    """Clusters are recomputed when a scan moves their cells' centres, though no cell changed
    its evidence (the map reuses a clustering only while nothing it depends on changed)."""
    evidence_map = _map()
    spot = np.array([[0.001, 0.01, 0.01], [0.139, 0.01, 0.01]])  # cells 0.138 m apart
    _add(evidence_map, spot, 5.0)
    assert len(evidence_map.detections) == 2  # beyond the link distance of 0.12 m
    _add(evidence_map, spot, 0.0)  # nothing changed: the same two
    assert len(evidence_map.detections) == 2
    inner = np.repeat([[0.0199, 0.01, 0.01], [0.1201, 0.01, 0.01]], 20, axis=0)
    _add(evidence_map, inner, 0.0)  # no evidence, but the centres now lie 0.10 m apart
    (linked,) = evidence_map.detections
    assert linked.cells == 2


def test_a_scan_that_touches_no_hot_cell_leaves_the_detections_standing(monkeypatch):
    """The detections are recomputed only where a scan touched a cell that was or is hot
    (or a verifier may change its mind)."""
    evidence_map = _map()
    _add(evidence_map, _patch((0.0, 0.0)), 3.0)
    standing = evidence_map.detections
    assert len(standing) == 1
    updates: list[int] = []
    update = evidence_map._update_detections
    monkeypatch.setattr(evidence_map, "_update_detections", lambda: updates.append(1) or update())
    _add(evidence_map, _patch((1.0, 0.0)), 0.5)  # warm, never hot (threshold 1.0)
    assert updates == [] and evidence_map.detections is standing
    _add(evidence_map, _patch((0.0, 0.0)), -0.5)  # cools the hot cells: recomputed
    assert updates == [1] and evidence_map.detections[0].id == standing[0].id
    evidence_map.verifier = lambda detection: True
    _add(evidence_map, _patch((1.0, 0.0)), 0.1)
    assert updates == [1, 1]


def test_a_verifier_holds_a_cluster_back_until_it_accepts_it_and_not_after():
    evidence_map, asked = _map(), []

    def verifier(detection):
        asked.append(detection.id)
        return evidence_map.n_scans >= 3

    evidence_map.verifier = verifier
    _add(evidence_map, _patch((0.0, 0.0), half=0.02), 3.0)
    assert not evidence_map.detections and asked == [0]
    (held,) = evidence_map.candidates(4)
    assert held.id == -1  # a candidate until accepted
    _add(evidence_map, _patch((0.0, 0.0), half=0.02), 3.0)
    _add(evidence_map, _patch((0.0, 0.0), half=0.02), 3.0)
    (reported,) = evidence_map.detections
    assert reported.id == 0 and reported.first_scan == 3 and reported.scans == 3
    _add(evidence_map, _patch((0.5, 0.0), half=0.02), 3.0)  # a new one is asked; the old not
    assert asked == [0, 0, 0, 1] and {d.id for d in evidence_map.detections} == {0, 1}


def test_a_merge_keeps_the_reported_id_over_an_older_unreported_one():
    evidence_map = _map()
    evidence_map.verifier = lambda d: d.center_world[0] > 0.25  # only the right-hand one
    _add(evidence_map, _patch((0.0, 0.0), half=0.02), 3.0)  # id 0, held back
    _add(evidence_map, _patch((0.5, 0.0), half=0.02), 3.0)  # id 1, reported
    assert [d.id for d in evidence_map.detections] == [1]
    _add(evidence_map, _patch((0.25, 0.0), half=0.23), 3.0)  # bridges both
    (merged,) = evidence_map.detections
    assert merged.id == 1 and merged.first_scan == 2


def test_scattered_noise_never_adds_up_to_a_detection():
    rng = np.random.default_rng(0)
    evidence_map = _map(link_distance=0.12)
    for _ in range(5):  # isolated hot cells 10 cm apart, each below the detection threshold
        points = np.array([[x, y, 0.0] for x in np.arange(0, 1, 0.1) for y in np.arange(0, 1, 0.1)])
        points[:, :2] += rng.uniform(0.002, 0.018, (len(points), 2))
        _add(evidence_map, points, 0.7)
    assert evidence_map.log_odds.max() > evidence_map.cell_threshold
    assert not evidence_map.detections


def test_a_sharp_spot_is_reported_only_with_a_peak_threshold():
    spot = np.array([[0.011, 0.011, 0.0]])  # one cell, strong but below the total evidence
    plain, peaked = _map(evidence=8.0), _map(evidence=8.0, peak_evidence=3.0)
    for evidence_map in (plain, peaked):
        _add(evidence_map, spot, 3.5)
    assert not plain.detections
    (found,) = peaked.detections
    assert found.cells == 1 and found.evidence == pytest.approx(3.5)
    weak = _map(evidence=8.0, peak_evidence=3.0)
    _add(weak, spot, 2.5)  # hot, below the peak: nothing
    assert weak.log_odds[0] > weak.cell_threshold and not weak.detections
    # the detector's default applies unless the config sets one
    default = EvidenceMap(EvidenceConfig(resolution=RES), 8.0, peak_evidence=3.0)
    assert default.peak_evidence == 3.0 and math.isinf(_map().peak_evidence)


def test_components_never_share_a_detection():
    evidence_map = _map()
    points = _patch((0.0, 0.0), half=0.02)
    _add(evidence_map, points, 3.0, component=0)
    _add(evidence_map, points + [0.0, 0.0, 0.001], 3.0, component=1)
    assert sorted(d.component_id for d in evidence_map.detections) == [0, 1]


def test_match_radius_plus_tolerance_at_the_edge():
    sites = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    radii = np.array([0.1, 0.2])
    centers = np.array(
        [[0.1499, 0, 0], [0.1501, 0, 0], [0.74, 0, 0], [0.76, 0, 0], [0.5, 0, 0], [0.9, 0, 0]]
    )
    match = match_detections(centers, sites, radii, tolerance=0.05)
    assert match.tolist() == [0, -1, -1, 1, -1, 1]
    assert match_detections(centers, sites[:0], radii[:0], 0.05).tolist() == [-1] * 6


def test_segment_rule_and_average_precision():
    assert segment_verdict(np.array([-1, 0, 0]), True, 1, 2).found == (0,)
    assert segment_verdict(np.array([-1, 0]), True, 1, 2).found == ()
    assert segment_verdict(np.array([-1, -1]), True, 1, 2).false_alarm
    assert not segment_verdict(np.array([-1, -1]), False, 1, 2).false_alarm
    assert average_precision(np.array([3.0, 2.0]), np.array([0, 1]), 2) == 1.0
    assert average_precision(np.array([]), np.array([], int), 2) == 0.0
    assert np.isnan(average_precision(np.array([1.0]), np.array([-1]), 0))


def test_bad_evidence_config_names_the_field():
    for field, value in (
        ("resolution", 0.0),
        ("clamp", float("nan")),
        ("candidates", 0),
        ("peak_evidence", -1.0),
    ):
        with pytest.raises(ValueError, match=f"EvidenceConfig.{field}"):
            EvidenceConfig(**{field: value})
    with pytest.raises(ValueError, match="cell_threshold"):
        EvidenceConfig(cell_threshold=20.0, clamp=10.0)


def _surface(rng, n=6000):
    """Points on two perpendicular planes (so a registration is constrained in 3D)."""
    a = np.c_[rng.uniform(0, 1, n // 2), rng.uniform(0, 1, n // 2), np.zeros(n // 2)]
    b = np.c_[np.zeros(n // 2), rng.uniform(0, 1, n // 2), rng.uniform(0, 1, n // 2)]
    c = np.c_[rng.uniform(0, 1, n // 4), np.zeros(n // 4), rng.uniform(0, 1, n // 4)]
    return np.concatenate([a, b, c])


def test_registration_undoes_a_small_pose_error():
    rng = np.random.default_rng(0)
    evidence_map = _map()
    truth = _surface(rng)
    _add(evidence_map, truth, -1.0)
    second = _surface(rng)
    angle = np.radians(0.5)
    rotation = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    moved = second @ rotation.T + [0.015, -0.01, 0.012]
    correction = scan_correction(moved, evidence_map)
    registered = moved @ correction[:3, :3].T + correction[:3, 3]
    before = np.linalg.norm(moved - second, axis=1).mean()
    after = np.linalg.norm(registered - second, axis=1).mean()
    assert before > 0.015 and after < 0.3 * before
    assert scan_correction(moved, _map()) is None  # nothing to register to


@pytest.mark.parametrize(
    "kind,message",
    [("short", "point scores for a cloud"), ("nan", "NaN"), ("nan-logits", "NaN point logits")],
)
def test_a_detector_with_bad_point_scores_is_named(station, site_views, kind, message):
    from inspect_env.env.detectors import split_segments
    from inspect_env.lidar import Lidar, LidarConfig

    station.set_arm(next(q for q in site_views if q is not None))
    try:
        scan = Lidar(LidarConfig(rows=64, cols=64)).scan(station)
    finally:
        station.set_arm(station.kinematics.home)
    segments = [s for s in split_segments(scan) if len(s) >= 16]
    assert segments
    fake = {
        "short": FakeDetector(short_by=1),
        "nan": FakeDetector(point_score=np.nan),
        "nan-logits": FakeDetector(point_logit=np.nan),
    }[kind]
    detector = BatchDetector(fake, name="mine")
    if kind == "nan":  # given logits are the map's log-odds, less the offset, kept in range
        fake = FakeDetector(point_logit=25.0)
        scores = BatchDetector(fake, name="mine").score_segments(station, scan, segments)
        offset = detector.log_odds_offset
        assert np.all(scores[0].point_log_odds == np.clip(10.0 - offset, -10.0, 10.0))
    with pytest.raises(ValueError, match=f"'mine'.*{message}"):
        detector.score_segments(station, scan, segments)


def test_registration_keeps_a_surface_seen_with_pose_error_in_one_place():
    from inspect_env.env.environment import InspectStationEnv

    def cells(registration: bool) -> int:
        env = InspectStationEnv(
            detector="oracle",
            damage_sites=0,
            n_viewpoints=24,
            lidar={"rows": 64, "cols": 64, "pose_error_position": 0.01},
            evidence={"registration": registration},
        )
        env.reset(seed=0)
        for _ in range(4):  # the same view four times, each with its own pose error
            env.step(3)
        return len(env.evidence_map)

    assert cells(True) < 0.8 * cells(False)
