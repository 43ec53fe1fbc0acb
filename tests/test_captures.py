"""The LiDAR capture dataset generator, with resume."""

import numpy as np
import pytest

import inspect_env.captures as captures
from inspect_env.captures import CaptureConfig, capture

SMALL = CaptureConfig(stations=2, scans_per_station=4, seed=3, min_points=64)


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    return capture(tmp_path_factory.mktemp("cap") / "whole", SMALL, False, chunk_size=5)


def test_capture_segments_carry_consistent_ground_truth(small_capture):
    ds = small_capture
    assert len(ds) >= 4 and ds.complete
    for i in range(len(ds)):
        record = ds[i]
        assert len(record.points) >= SMALL.min_points
        n_damage = int(record.damage_mask.sum())
        assert record.damaged == (n_damage >= SMALL.min_damage_points)
        assert n_damage == 0 or n_damage >= SMALL.min_damage_points
        # points are in the sensor frame: in front of the sensor, within range
        ranges = np.linalg.norm(record.points, axis=1)
        assert np.all(record.points[:, 2] > 0) and ranges.max() <= SMALL.lidar.max_range + 0.01


def test_capture_resumes_where_it_stopped(small_capture, tmp_path, monkeypatch):
    real, seen = captures.capture_station, []

    def interrupted(config, j):
        for k, record in enumerate(real(config, j)):
            if j == 1 and k == 2:
                raise KeyboardInterrupt
            seen.append((j, k))
            yield record

    monkeypatch.setattr(captures, "capture_station", interrupted)
    with pytest.raises(KeyboardInterrupt):
        capture(tmp_path / "part", SMALL, False, chunk_size=5)
    monkeypatch.setattr(captures, "capture_station", real)
    resumed = capture(tmp_path / "part", SMALL, False, chunk_size=5)
    assert len(resumed) == len(small_capture)
    for i in range(len(resumed)):
        np.testing.assert_array_equal(resumed[i].points, small_capture[i].points)
        np.testing.assert_array_equal(resumed[i].damage_mask, small_capture[i].damage_mask)


def test_capture_config_errors_name_the_field():
    with pytest.raises(ValueError, match="tiers"):
        CaptureConfig(tiers=("brutal",))
    with pytest.raises(ValueError, match="n_sites"):
        CaptureConfig(n_sites=(3, 1))
    with pytest.raises(ValueError, match=r"CaptureConfig.scans_per_station must be .* got -1"):
        CaptureConfig(scans_per_station=-1)
    with pytest.raises(ValueError, match=r"CaptureConfig.stations must be .* got 0"):
        CaptureConfig(stations=0)
    with pytest.raises(ValueError, match=r"clean_fraction must be in \[0, 1\], got 1.5"):
        CaptureConfig(clean_fraction=1.5)
