"""Dataset generators: thesis Simple Objects styles and LiDAR captures, with resume."""

import numpy as np
import pytest

import inspect_env.captures as captures
from detector.dataset import LABELS, Dataset
from inspect_env.captures import CaptureConfig, capture
from inspect_env.simple_objects import (
    SimpleObjectsConfig,
    generate_simple_objects,
    hidden_point_removal,
    random_slice_mask,
    simple_object_cloud,
)


def test_hidden_point_removal_keeps_the_near_side_of_a_sphere():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(4000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    visible = hidden_point_removal(points, np.array([0.0, 0.0, 10.0]), radius=1000.0)
    assert 0.3 < len(visible) / len(points) < 0.6
    assert points[visible, 2].min() > -0.2  # nothing from the far side


def test_random_slice_is_a_proper_part_of_the_cloud():
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, size=(20000, 3))
    fractions = [random_slice_mask(points, rng).mean() for _ in range(50)]
    assert 0 < np.median(fractions) < 0.9


@pytest.mark.parametrize("style", ["full", "targeted", "random", "damaged"])
def test_simple_object_styles(style):
    for shape in LABELS:
        a = simple_object_cloud(shape, style, np.random.default_rng(3), n_points=512, view=1)
        b = simple_object_cloud(shape, style, np.random.default_rng(3), n_points=512, view=1)
        np.testing.assert_array_equal(a.points, b.points)
        assert a.points.shape == (512, 3) and a.label == LABELS.index(shape)
        assert a.damaged == (style == "damaged")
        extent = np.ptp(a.points, axis=0).max()
        assert (extent > 1.9) if style == "full" else (extent > 0.2)
        if style == "damaged":
            assert a.damage_mask.sum() >= 20


def test_simple_objects_dataset_resumes_to_the_same_records(tmp_path, monkeypatch):
    config = SimpleObjectsConfig(style="random", per_object=5, n_points=128, seed=4)
    whole = generate_simple_objects(tmp_path / "whole", config, False, chunk_size=4)
    import inspect_env.simple_objects as so

    real, calls = so.simple_object_cloud, []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 11:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(so, "simple_object_cloud", flaky)
    with pytest.raises(KeyboardInterrupt):
        generate_simple_objects(tmp_path / "resumed", config, False, chunk_size=4)
    assert len(Dataset(tmp_path / "resumed")) == 8  # two complete chunks survived
    monkeypatch.setattr(so, "simple_object_cloud", real)
    resumed = generate_simple_objects(tmp_path / "resumed", config, False, chunk_size=4)
    assert len(resumed) == len(whole) == 20
    for i in range(20):
        np.testing.assert_array_equal(resumed[i].points, whole[i].points)
    np.testing.assert_array_equal(resumed.labels, np.arange(20) % 4)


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
