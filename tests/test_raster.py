"""The raster scorer: pixels from directions, plane residuals, scoring, files, training, the env."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

import detector
import detector.raster as raster_module
from detector.__main__ import main
from detector.checkpoint import (
    CheckpointError,
    load_raster_detector,
    save_detector,
    save_raster_detector,
)
from detector.evaluate import evaluate, write_report
from detector.platt import LogitScaling, fit_logit_scaling
from detector.raster import TOP_K, RasterDetector, RasterNet, pack_boxes, segment_score
from detector.raster_features import (
    N_FEATURES,
    PAD,
    RESIDUAL_UNIT,
    Raster,
    _pixel_places,
    _ranges,
    index_array,
    raster_features,
    segment_features,
    segment_image,
)
from detector.scan_io import check_cloud, validate_cloud
from detector.scoring import Detector, DetectorNet
from detector.train_raster import RasterTrainConfig, train_raster
from inspect_env.captures import CaptureConfig, capture
from inspect_env.env.detectors import RasterSegmentDetector, split_segments
from inspect_env.lidar import LidarConfig
from tests.test_detector import TINY

pytestmark = pytest.mark.usefixtures("torch_one_thread")

TINY_TRAINING = RasterTrainConfig(steps=4, batch=4, crop=16, width=4, eval_every=2)


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    config = CaptureConfig(stations=2, scans_per_station=4, seed=3, min_points=64)
    return capture(tmp_path_factory.mktemp("raster") / "capture", config, False, chunk_size=5).root


@pytest.fixture(scope="module")
def tiny_raster():
    torch.manual_seed(0)
    return RasterDetector(RasterNet(4), threshold=0.5)


def plane_scan(distance: float = 3.0, tilt: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """The project LiDAR's returns (sensor frame) on a tilted plane, and their ray indices."""
    dirs = LidarConfig().ray_directions()
    normal = np.array([math.sin(tilt), 0.0, -math.cos(tilt)])  # facing the sensor
    t = distance / -(dirs @ normal)  # the plane n . p = -distance... at distance from origin
    return dirs * t[:, None], np.arange(len(dirs))


def test_pixels_invert_the_lidar_ray_directions():
    points, index = plane_scan()
    assert np.array_equal(Raster().pixels(points), index)
    assert np.array_equal(Raster().pixels(points.astype(np.float32)), index)


def test_a_plane_leaves_no_residual_and_a_dent_a_positive_one():
    raster = Raster()
    points, index = plane_scan()
    ranges = np.linalg.norm(points, axis=1)
    keep = (index // raster.cols > 20) & (index // raster.cols < 100)  # a band of rows
    keep &= (index % raster.cols > 30) & (index % raster.cols < 90)
    image, mask, (r0, c0) = segment_image(ranges[keep], index[keep], raster)
    features = raster_features(image, mask, raster, (r0, c0))
    assert features.shape == (N_FEATURES, *image.shape)
    assert np.abs(features[[0, 2, 4]][:, mask]).max() * RESIDUAL_UNIT < 1e-7  # exact, to rounding
    assert np.all(features[:, ~mask] == 0)
    dented = ranges.copy()
    centre = 60 * raster.cols + 60
    dented[centre] += 0.01  # one return 1 cm farther along its ray
    image, mask, _ = segment_image(dented[keep], index[keep], raster)
    features = raster_features(image, mask, raster, (r0, c0))
    at = (60 - r0, 60 - c0)
    for channel in (0, 2, 4):
        assert features[channel][at] * RESIDUAL_UNIT == pytest.approx(0.01, abs=1e-6)
    assert features[6][at] == pytest.approx(math.tan(0.4), rel=0.1)  # the slope channel


def test_features_do_not_depend_on_how_the_image_is_framed():
    raster = Raster()
    points, index = plane_scan()
    ranges = np.linalg.norm(points, axis=1) + 0.01 * np.sin(np.arange(len(points)) / 7.0)
    keep = np.isin(index // raster.cols, np.arange(40, 70)) & (index % raster.cols < 50)
    image, mask, (r0, c0) = segment_image(ranges[keep], index[keep], raster)
    cropped = raster_features(image, mask, raster, (r0, c0))
    # the whole raster: the returns reach its left edge, where the windows leave the image
    whole = np.zeros(raster.rows * raster.cols)
    whole[index[keep]] = ranges[keep]
    full = raster_features(
        whole.reshape(raster.rows, raster.cols),
        (whole > 0).reshape(raster.rows, raster.cols),
        raster,
    )
    rows, cols = np.nonzero(mask)
    assert c0 < 0  # the crop is padded beyond the raster
    np.testing.assert_allclose(
        full[:, rows + r0, cols + c0], cropped[:, rows, cols], rtol=1e-5, atol=1e-5
    )
    assert np.count_nonzero(full[-1]) == keep.sum()


def test_scores_are_per_return_probabilities_and_deterministic(tiny_raster):
    points, index = plane_scan()
    result = tiny_raster.score(points[:3000], index[:3000])
    assert result.point_scores.shape == (3000,)
    assert np.all((result.point_scores >= 0) & (result.point_scores <= 1))
    assert 0 <= result.score <= 1 and result.is_damaged == (result.score > 0.5)
    again = tiny_raster.score(points[:3000])  # pixels from the directions
    assert np.array_equal(result.point_scores, again.point_scores)


def test_scoring_reads_the_training_networks_logits(tiny_raster):
    """score() runs unpadded convolutions on a tighter crop: the logits training computes."""
    points, index = plane_scan()
    keep = (index // 128 > 30) & (index // 128 < 60) & (index % 128 < 70)
    points = points[keep] * (1 + 0.01 * np.sin(np.arange(keep.sum()) / 5.0))[:, None]
    features, at = segment_features(points, index[keep], tiny_raster.raster)
    with torch.no_grad():
        logits = tiny_raster.net(torch.from_numpy(features)[None])[0].numpy()[at]
    result = tiny_raster.score(points, index[keep])
    probabilities = 1 / (1 + np.exp(-tiny_raster.scaling(logits.astype(np.float64))))
    np.testing.assert_allclose(result.point_scores, probabilities, atol=1e-6)
    assert result.score == pytest.approx(segment_score(logits), abs=1e-6)
    np.testing.assert_array_equal(result.point_depths, features[0][at] * np.float32(RESIDUAL_UNIT))
    # any input, its edges included: the inner logits are the padded network's
    net = tiny_raster.net
    x = torch.randn(2, N_FEATURES, 23, 31)
    with torch.no_grad():
        inner = net.inner_logits(x)
        padded = net(x)[:, net.radius : -net.radius, net.radius : -net.radius]
    assert net.radius == 7 and inner.shape == padded.shape == (2, 9, 17)
    torch.testing.assert_close(inner, padded, atol=1e-5, rtol=1e-5)


def test_packed_boxes_lie_inside_their_canvas_without_overlap():
    rng = np.random.default_rng(0)
    for count in (1, 2, 3, 7):
        shapes = [tuple(int(v) for v in rng.integers(15, 90, 2)) for _ in range(count)]
        (height, width), corners = pack_boxes(shapes)
        occupied = np.zeros((height, width), int)
        for (h, w), (row, col) in zip(shapes, corners, strict=True):
            assert row >= 0 and col >= 0 and row + h <= height and col + w <= width
            occupied[row : row + h, col : col + w] += 1
        assert occupied.max() == 1
        assert height * width <= sum(h for h, _ in shapes) * max(w for _, w in shapes)
    assert pack_boxes([(30, 40)]) == ((30, 40), [(0, 0)])
    # a tall box and two flat ones: the flat ones stack in one column beside the tall one
    assert pack_boxes([(60, 20), (30, 50), (30, 40)]) == ((60, 70), [(0, 0), (0, 20), (30, 20)])


def test_a_batch_scores_each_segment_as_it_scores_alone(tiny_raster, monkeypatch):
    """Segments packed on one canvas (their boxes overlapping in the raster, one of them
    dented) get the scores each gets alone: no logit reads a neighbour on the canvas."""
    points, index = plane_scan()
    row, col = index // 128, index % 128
    boxes = [(10, 40, 10, 60), (50, 90, 20, 30), (35, 45, 55, 120), (30, 60, 40, 80)]
    segments = []
    for k, (r0, r1, c0, c1) in enumerate(boxes):
        keep = (row >= r0) & (row < r1) & (col >= c0) & (col < c1)
        if k == 3:  # pixels of the first box's rows too, not taken by the first segment
            keep &= ~((row < 40) & (col < 60))
        wave = 1 + 0.002 * np.sin(np.arange(keep.sum()) * (0.3 + k))
        segments.append((points[keep] * wave[:, None], index[keep]))
    alone = [tiny_raster.score(p, i) for p, i in segments]
    for canvas_pixels in (1 << 16, 3000):  # one canvas; several
        monkeypatch.setattr("detector.raster.CANVAS_PIXELS", canvas_pixels)
        batch = tiny_raster.score_batch([p for p, _ in segments], [i for _, i in segments])
        for one, packed in zip(alone, batch, strict=True):
            np.testing.assert_allclose(packed.point_scores, one.point_scores, atol=1e-6)
            np.testing.assert_array_equal(packed.point_depths, one.point_depths)
            assert packed.score == pytest.approx(one.score, abs=1e-6)
    assert tiny_raster.score_batch([]) == []
    with pytest.raises(ValueError, match="one array or None per cloud, got 1 for 2"):
        tiny_raster.score_batch([segments[0][0], segments[1][0]], [segments[0][1]])


def test_canvases_reach_the_network_in_few_shapes(tiny_raster, monkeypatch):
    """Every canvas is rounded up to CANVAS_QUANTUM pixels, the rounding empty: the scores
    are those of the exact canvas (to float32 rounding)."""
    points, index = plane_scan()
    row, col = index // 128, index % 128
    segments = []
    for r0, r1, c0, c1 in ((10, 37, 10, 61), (50, 93, 20, 29)):
        keep = (row >= r0) & (row < r1) & (col >= c0) & (col < c1)
        segments.append((points[keep], index[keep]))
    net = tiny_raster._scoring_net
    shapes: list[tuple[int, int]] = []
    inner_logits = net.inner_logits
    monkeypatch.setattr(
        net, "inner_logits", lambda x: shapes.append(tuple(x.shape[2:])) or inner_logits(x)
    )
    rounded = tiny_raster.score_batch([p for p, _ in segments], [i for _, i in segments])
    quantum = raster_module.CANVAS_QUANTUM
    monkeypatch.setattr("detector.raster.CANVAS_QUANTUM", 1)
    exact = tiny_raster.score_batch([p for p, _ in segments], [i for _, i in segments])
    assert quantum == 16 and shapes[0] != shapes[1]
    assert tuple(shapes[0]) == tuple(-(-n // quantum) * quantum for n in shapes[1])
    for a, b in zip(rounded, exact, strict=True):
        np.testing.assert_allclose(a.point_scores, b.point_scores, atol=1e-6)
        assert a.score == pytest.approx(b.score, abs=1e-6)


def test_segment_score_is_the_mean_of_the_largest_logits():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=500)
    top = np.sort(logits)[-TOP_K:]
    assert segment_score(logits) == 1 / (1 + np.exp(-top.mean()))
    assert segment_score(logits[:5]) == pytest.approx(1 / (1 + np.exp(-logits[:5].mean())))


def test_bad_input_is_named(tiny_raster):
    points, index = plane_scan()
    with pytest.raises(ValueError, match="at least 16 points"):
        tiny_raster.score(points[:5])
    bad = points[:100].copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        tiny_raster.score(bad)
    with pytest.raises(ValueError, match=r"pixels must be \(100,\)"):
        tiny_raster.score(points[:100], index[:99])
    with pytest.raises(ValueError, match=r"pixels must lie in 0..16383"):
        tiny_raster.score(points[:100], index[:100] + 16384)


def test_checkpoint_round_trip_and_errors(tmp_path, tiny_raster):
    path = save_raster_detector(tmp_path / "raster.pt", tiny_raster)
    assert detector.checkpoint_kind(path) == "raster"
    loaded = detector.load_raster(path)
    points, index = plane_scan()
    assert np.array_equal(
        loaded.score(points[:500], index[:500]).point_scores,
        tiny_raster.score(points[:500], index[:500]).point_scores,
    )
    with pytest.raises(CheckpointError, match="raster scorer; load it with detector.load_raster"):
        detector.load(path)
    pointnet = save_detector(tmp_path / "det.pt", Detector(DetectorNet(TINY), 0.5), {})
    with pytest.raises(CheckpointError, match="holds a 'detector', not a raster scorer"):
        load_raster_detector(pointnet)
    truncated = tmp_path / "cut.pt"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_raster_detector(truncated)


def test_training_writes_a_calibrated_scorer_and_resumes_identically(
    small_capture, tmp_path, monkeypatch
):
    whole = train_raster([small_capture], tmp_path / "whole", TINY_TRAINING)
    model = detector.load_raster(whole)
    calibration = model.metadata["threshold_calibration"]
    assert calibration["target_fpr"] == 0.05 and calibration["n_normal"] > 0
    assert 0 < model.threshold < 1
    with (tmp_path / "whole" / "log.csv").open() as handle:
        assert [int(r["step"]) for r in csv.DictReader(handle)] == [2, 4]

    import detector.train_raster as module

    calls = {"n": 0}
    real = module.validate

    def fail_second(net, val):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(net, val)

    monkeypatch.setattr(module, "validate", fail_second)
    with pytest.raises(KeyboardInterrupt):
        train_raster([small_capture], tmp_path / "part", TINY_TRAINING)
    monkeypatch.setattr(module, "validate", real)
    last = tmp_path / "part" / "last.pt"  # as a run started before the separable_first field
    payload = torch.load(last, weights_only=True)
    del payload["training"]["config"]["separable_first"]
    torch.save(payload, last)
    resumed = detector.load_raster(train_raster([small_capture], tmp_path / "part", TINY_TRAINING))
    for name, tensor in model.net.state_dict().items():
        assert torch.equal(tensor, resumed.net.state_dict()[name]), name
    assert resumed.threshold == model.threshold
    with pytest.raises(ValueError, match="trained with other settings"):
        other = RasterTrainConfig(steps=4, batch=4, crop=16, width=4, eval_every=2, seed=1)
        train_raster([small_capture], tmp_path / "part", other)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_the_device_choice_is_checked_and_auto_is_the_cpu_here(small_capture, tmp_path, capsys):
    with pytest.raises(ValueError, match="RasterTrainConfig.device is 'cuda' but torch sees no"):
        RasterTrainConfig(device="cuda")
    with pytest.raises(ValueError, match="RasterTrainConfig.device is 'gpu'; allowed: auto"):
        RasterTrainConfig(device="gpu")
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="device is 'cuda' but torch sees no CUDA GPU"):
        RasterDetector(RasterNet(4), threshold=0.5).to("cuda")
    path = train_raster([small_capture], tmp_path / "auto", TINY_TRAINING)
    on_cpu = train_raster([small_capture], tmp_path / "cpu", replace(TINY_TRAINING, device="cpu"))
    a, b = detector.load_raster(path, "auto"), detector.load_raster(on_cpu, "cpu")
    assert a.device.type == b.device.type == "cpu"
    for name, tensor in a.net.state_dict().items():
        assert torch.equal(tensor, b.net.state_dict()[name]), name
    points, index = plane_scan()
    assert np.array_equal(a.score(points[:900], index[:900]).point_scores,
                          b.score(points[:900], index[:900]).point_scores)  # fmt: skip
    args = ["--model", str(path), "--device", "cuda"]
    assert main(["eval", "--data", str(small_capture), "--out", str(tmp_path / "e"), *args]) == 2
    assert "torch sees no CUDA GPU" in capsys.readouterr().err
    assert main(["train-raster", "--data", str(small_capture), "--out", str(tmp_path / "t"),
                 "--device", "cuda"]) == 2  # fmt: skip
    assert "RasterTrainConfig.device is 'cuda'" in capsys.readouterr().err


def test_training_config_names_the_field():
    with pytest.raises(ValueError, match="RasterTrainConfig.steps"):
        RasterTrainConfig(steps=0)
    with pytest.raises(ValueError, match=r"RasterTrainConfig.val_fraction must be in \(0, 1\)"):
        RasterTrainConfig(val_fraction=1.0)
    with pytest.raises(ValueError, match="RasterTrainConfig.separable"):
        RasterTrainConfig(separable="yes")
    with pytest.raises(ValueError, match="RasterTrainConfig.separable_first"):
        RasterTrainConfig(separable_first=1)


@pytest.mark.parametrize("separable_first", [False, True])
def test_a_separable_network_scores_saves_and_loads_as_one(tmp_path, separable_first):
    torch.manual_seed(0)
    net = RasterNet(4, separable=True, separable_first=separable_first)
    assert net.radius == 7 and sum(p.numel() for p in net.parameters()) < sum(
        p.numel() for p in RasterNet(4).parameters()
    )
    x = torch.randn(1, N_FEATURES, 20, 24)
    with torch.no_grad():
        torch.testing.assert_close(net.inner_logits(x), net(x)[:, 7:-7, 7:-7], atol=1e-5, rtol=1e-5)
    scorer = RasterDetector(net, threshold=0.5)
    loaded = detector.load_raster(save_raster_detector(tmp_path / "sep.pt", scorer))
    assert loaded.net.separable and detector.load_raster().net.separable  # the shipped one
    assert loaded.net.separable_first == separable_first
    assert not detector.load_raster().net.separable_first
    points, index = plane_scan()
    assert np.array_equal(loaded.score(points[:700], index[:700]).point_scores,
                          scorer.score(points[:700], index[:700]).point_scores)  # fmt: skip


def test_a_crop_needs_one_range_per_pixel_inside_the_raster():
    raster = Raster()
    with pytest.raises(ValueError, match=r"one range per pixel, at least one: got ranges \(0,\)"):
        segment_image(np.zeros(0), np.zeros(0, np.int64), raster)
    with pytest.raises(ValueError, match=r"got ranges \(3,\) and pixels \(2,\)"):
        segment_image(np.ones(3), np.array([5, 6]), raster)
    with pytest.raises(ValueError, match=r"pixels must lie in 0..16383"):
        segment_image(np.ones(2), np.array([5, 128 * 128]), raster)
    image, mask, (r0, c0) = segment_image(np.array([2.0, 3.0]), np.array([130, 131]), raster)
    assert (r0, c0) == (1 - PAD, 2 - PAD) and mask.sum() == 2
    assert image[PAD, PAD] == 2.0 and image[PAD, PAD + 1] == 3.0


def test_ranges_are_numpys_norms_to_the_bit_and_points_must_be_n_by_3():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(5000, 3)) * rng.uniform(0.1, 30.0, size=(5000, 1))
    for cloud in (points, points.astype(np.float32)):
        norms = np.linalg.norm(cloud.astype(np.float64), axis=1)
        assert np.array_equal(_ranges(cloud), norms)
    with pytest.raises(ValueError, match=r"points must be \(N, 3\), got \(4, 2\)"):
        segment_features(np.ones((4, 2)), np.arange(4), Raster())


def test_pixel_places_are_floor_division_and_remainder_without_dividing():
    pixels = np.arange(1 << 21, dtype=np.int64)
    for cols in (1, 3, 97, 128, 1000, 4099):
        rows, columns = np.empty_like(pixels), np.empty_like(pixels)
        box = _pixel_places(pixels[::-1], cols, rows, columns)
        assert np.array_equal(rows, pixels[::-1] // cols)
        assert np.array_equal(columns, pixels[::-1] % cols)
        last = len(pixels) - 1
        assert box == (0, last, 0, last // cols, 0, min(cols - 1, last))


def test_a_scans_float32_points_and_int32_pixels_score_as_float64_and_int64(tiny_raster):
    """The scorer reads a scan's arrays as they come (no copies): the same bits as from
    float64 points and int64 pixels; other pixel dtypes are converted, bad clouds named."""
    points, index = plane_scan()
    points = points.astype(np.float32)  # as a scan holds them
    wide = tiny_raster.score(points.astype(np.float64), index.astype(np.int64))
    for cloud, pixels in ((points, index.astype(np.int32)), (points, index.astype(np.uint16))):
        narrow = tiny_raster.score(cloud, pixels)
        assert narrow.score == wide.score
        np.testing.assert_array_equal(narrow.point_scores, wide.point_scores)
        np.testing.assert_array_equal(narrow.point_depths, wide.point_depths)
    assert index_array(index.astype(np.int32)).dtype == np.int32
    assert index_array(np.array([1.0, 2.0])).dtype == np.int64
    assert validate_cloud(points) is points and check_cloud(points).dtype == np.float64
    bad = points.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="1 of .* points have NaN or infinite coordinates"):
        tiny_raster.score(bad, index)


def test_a_checkpoint_without_the_separable_field_loads_full_convolutions(tmp_path):
    torch.manual_seed(0)
    scorer = RasterDetector(RasterNet(4), threshold=0.5)
    path = save_raster_detector(tmp_path / "old.pt", scorer)
    payload = torch.load(path, weights_only=False)
    del payload["config"]["separable"]  # as the files written before the field
    torch.save(payload, path)
    loaded = detector.load_raster(path)
    assert not loaded.net.separable
    points, index = plane_scan()
    assert np.array_equal(loaded.score(points[:700], index[:700]).point_scores,
                          scorer.score(points[:700], index[:700]).point_scores)  # fmt: skip


def test_eval_reports_detection_without_classes(small_capture, tmp_path, tiny_raster):
    from detector.dataset import Dataset

    result = evaluate(tiny_raster, Dataset(small_capture))
    assert "classification" not in result
    assert result["scoring"].startswith("whole segments in the scan's raster")
    assert set(result["per_tier"]) and "per_point_auroc" in result
    report = write_report(result, tmp_path / "eval")
    assert "Classification" not in report.read_text()
    assert (tmp_path / "eval" / "roc.png").exists()
    assert not (tmp_path / "eval" / "confusion.png").exists()


def test_the_env_scores_with_the_raster_scorer(tmp_path, tiny_raster):
    path = save_raster_detector(tmp_path / "raster.pt", tiny_raster)
    env = gym.make("InspectStation-v1", detector=str(path), scan_budget=2)
    try:
        env.reset(seed=0)
        u = env.unwrapped
        assert isinstance(u._detector, RasterSegmentDetector)
        _, _, _, _, info = env.step(env.action_space.sample())
        assert info["segments"] and len(u.last_point_log_odds) == len(u.last_scan.points_sensor)
        # the map fuses the calibrated logits, not the logit of the float32 probabilities
        segment = next(s for s in split_segments(u.last_scan) if len(s) >= 16)
        scan = u.last_scan
        result = u._detector.model.score(
            scan.points_sensor[segment.index], scan.ray_index[segment.index]
        )
        (verdict,) = u._detector.score_segments(u.station, scan, [segment])
        offset = u._detector.log_odds_offset
        np.testing.assert_array_equal(
            verdict.point_log_odds, np.clip(np.clip(result.point_logits, -10, 10) - offset, -10, 10)
        )
        probabilities = 1 / (1 + np.exp(-result.point_logits))
        np.testing.assert_allclose(result.point_scores, probabilities, rtol=1e-6)
    finally:
        env.close()
    small = gym.make(
        "InspectStation-v1", detector=str(path), lidar={"rows": 64, "cols": 64}, scan_budget=1
    )
    try:
        small.reset(seed=0)
        with pytest.raises(ValueError, match="reads a 128 x 128 raster .* rows=64, cols=64"):
            small.step(small.action_space.sample())
    finally:
        small.close()


def test_bench_times_segments_and_the_whole_raster(tiny_raster):
    from detector.bench import run_raster

    lines = run_raster(tiny_raster, n_points=256, batch=4, repeats=1)
    assert "segments of 256 returns" in lines[0]
    rows = [[cell.strip() for cell in line.split("|")[1:4]] for line in lines[3:]]
    assert [row[:2] for row in rows] == [
        ["1", "256 returns"],
        ["1", "whole raster"],
        ["2", "256 returns"],
        ["2", "whole raster"],
    ]
    assert all(float(row[2].replace(",", "")) > 0 for row in rows)


def test_platt_scaling_recovers_a_known_line_and_names_bad_input():
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 2.0, 100_000)
    labels = rng.random(len(logits)) < 1.0 / (1.0 + np.exp(-(0.5 * logits - 1.0)))
    fitted = fit_logit_scaling(logits, labels)
    assert fitted.scale == pytest.approx(0.5, abs=0.02)
    assert fitted.bias == pytest.approx(-1.0, abs=0.03)
    with pytest.raises(ValueError, match="need both classes"):
        fit_logit_scaling(logits, np.zeros(len(logits), bool))
    with pytest.raises(ValueError, match="same shape"):
        fit_logit_scaling(logits, labels[:-1])
    with pytest.raises(ValueError, match=r"LogitScaling.scale must be finite and > 0"):
        LogitScaling(scale=-1.0)
    # logits that rank backwards (an untrained network's): the base rate, with a warning
    with pytest.warns(UserWarning, match="do not rank damaged returns above normal ones"):
        backwards = fit_logit_scaling(-logits, labels)
    assert 0 < backwards.scale <= 1e-6
    assert backwards.bias == pytest.approx(np.log(labels.mean() / (1 - labels.mean())))


def test_scaling_calibrates_the_point_probabilities_only(tmp_path, tiny_raster):
    points, index = plane_scan()
    scaling = LogitScaling(0.5, -1.0)
    scaled = tiny_raster.with_changes(scaling=scaling)
    raw, out = tiny_raster.score(points[:800], index[:800]), scaled.score(points[:800], index[:800])
    assert out.score == raw.score  # the segment score ranks with the raw logits
    logit = np.log(raw.point_scores.astype(np.float64) / (1 - raw.point_scores))
    expected = 1.0 / (1.0 + np.exp(-(0.5 * logit - 1.0)))
    np.testing.assert_allclose(out.point_scores, expected, rtol=1e-4, atol=1e-6)
    loaded = detector.load_raster(save_raster_detector(tmp_path / "scaled.pt", scaled))
    assert loaded.scaling == scaling


def test_calibrate_command_fits_the_scaling_and_threshold(small_capture, tmp_path, tiny_raster):
    model = save_raster_detector(tmp_path / "raw.pt", tiny_raster)
    out = tmp_path / "calibrated.pt"
    assert main(["calibrate", "--model", str(model), "--data", str(small_capture),
                 "--out", str(out)]) == 0  # fmt: skip
    calibrated = detector.load_raster(out)
    record = calibrated.metadata["threshold_calibration"]
    assert record["data"] == str(small_capture) and record["n_returns"] > 0
    assert calibrated.scaling == LogitScaling(**record["logit_scaling"]) != LogitScaling()
    assert calibrated.threshold != tiny_raster.threshold
    assert main(["calibrate", "--model", str(model), "--data", str(small_capture), "--out",
                 str(out), "--head-from", str(model)]) == 2  # fmt: skip
