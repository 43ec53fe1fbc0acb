"""Fused captures (agents.fused_captures): clouds as rescore sees them, labels, resume, config."""

import numpy as np
import pytest

import agents.fused_captures as fused
from agents.captures import SurveyCaptureConfig, station_scans
from agents.fused_captures import FusedCaptureConfig, fused_capture
from detector.scan_io import check_cloud
from inspect_env.lidar import LidarConfig
from tests.test_survey_captures import assert_resumes_to_the_same_records

TINY = FusedCaptureConfig(
    survey=SurveyCaptureConfig(
        stations=2,
        episodes_per_station=1,
        scans=4,
        n_sites=(2, 3),
        clean_fraction=0.0,
        pose_error_fraction=0.0,
        seed=5,
        lidar=LidarConfig(rows=48, cols=48),
    ),
    radius=0.5,
    candidates=4,
    random_anchors=3,
)


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    root = tmp_path_factory.mktemp("fused")
    return root, fused_capture(root / "data", TINY, root / "layouts", show_progress=False)


def test_a_record_is_the_fused_cloud_about_its_sensor_labelled_by_the_scans(captured, tmp_path):
    root, data = captured
    assert len(data) > 0 and data.meta["generator"]["labelling"] == fused.LABELLING
    assert data.meta["sources"] == ["lidar_fused"]
    steps = list(station_scans(TINY.survey, 0, root / "layouts", detector=TINY.detector))
    scans = [s.scan for s in steps]
    env = steps[-1].env  # closed, but its scan log and station are still there
    site = env.station.sites[0]
    cloud = env.fused_cloud(site.center_world, site.component_id, TINY.radius)
    first = data[0]  # the first anchor is the first site
    placed = first.points + first.sensor_pose[:3, 3]
    np.testing.assert_allclose(placed, cloud.points_world, atol=1e-5)
    np.testing.assert_allclose(first.sensor_pose[:3, 3], cloud.sensor_world, atol=1e-6)
    expected = [scans[s].site_id[i] >= 0 for s, i in zip(cloud.scan, cloud.index, strict=True)]
    np.testing.assert_array_equal(first.damage_mask, expected)
    assert first.damaged == bool(first.damage_mask.any())
    assert first.damage_mask.any(), "a site's own fused cloud holds its returns"
    for record in data:
        assert record.n_points >= TINY.survey.min_points
        check_cloud(record.points)


def test_anchors_are_sites_candidates_and_random_returns_each_once(captured):
    root, _ = captured
    steps = list(station_scans(TINY.survey, 1, root / "layouts", detector=TINY.detector))
    env = steps[-1].env
    rng = np.random.default_rng(0)
    found = fused.anchors(env, [s.scan for s in steps], rng, TINY)
    n_sites = len(env.station.sites)
    assert 2 <= n_sites <= 3
    for (centre, component), site in zip(found, env.station.sites, strict=False):
        np.testing.assert_array_equal(centre, site.center_world)
        assert component == site.component_id
    keys = {(c, *np.round(p, 6)) for p, c in found}
    assert len(keys) == len(found)
    assert n_sites + TINY.random_anchors <= len(found) <= n_sites + 4 + TINY.random_anchors


def test_fused_capture_resumes_to_the_same_records(captured, tmp_path, monkeypatch):
    root, whole = captured

    def capture():
        return fused_capture(tmp_path / "d", TINY, root / "layouts", show_progress=False)

    assert_resumes_to_the_same_records(fused, capture, whole, monkeypatch)


@pytest.mark.parametrize(
    ("field", "value"),
    [("radius", 0.0), ("candidates", -1), ("random_anchors", -2), ("detector", "oracle")],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        FusedCaptureConfig(**{field: value})


def test_cli_writes_fused_clouds_and_names_a_bad_field(tmp_path, capsys):
    from agents.fused_captures import main

    out, layouts = str(tmp_path / "d"), str(tmp_path / "layouts")
    common = ["--out", out, "--stations", "1", "--episodes", "1", "--scans", "2"]
    assert main([*common, "--layouts", layouts, "--random-anchors", "2"]) == 0
    assert "fused clouds" in capsys.readouterr().out
    assert main([*common, "--layouts", layouts, "--radius", "-1"]) == 2
    assert "FusedCaptureConfig.radius" in capsys.readouterr().err
