"""Scoring a user's scan: file reading and checks, chunked scoring, the PLY and JSON outputs."""

import json

import numpy as np
import pytest
import torch
import trimesh

from detector.__main__ import main
from detector.checkpoint import save_detector
from detector.scan_io import PROBABILITY_PROPERTY, probability_colours, read_cloud
from detector.scan_scoring import (
    SEGMENT_CHUNK_EXTENT,
    SEGMENT_CHUNK_POINTS,
    ScanScoringConfig,
    score_in_chunks,
    score_scan,
    split_chunks,
)
from detector.score_files import score_files
from detector.scoring import Detector, DetectorNet
from tests.test_detector import TINY, skin

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def tiny_detector():
    torch.manual_seed(0)
    return Detector(DetectorNet(TINY), threshold=0.5)


@pytest.fixture
def cloud():
    points, _ = skin(np.random.default_rng(3), n=500, dent=0.03)
    return points.astype(np.float64)


def test_score_command_writes_a_coloured_ply_and_a_summary(tmp_path, tiny_detector, cloud):
    checkpoint = save_detector(tmp_path / "det.pt", tiny_detector, {})
    np.save(tmp_path / "scan.npy", cloud)
    out = tmp_path / "out"
    assert (
        main(
            [
                "score",
                str(tmp_path / "scan.npy"),
                "--out",
                str(out),
                "--model",
                str(checkpoint),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    expected = tiny_detector.score(cloud.astype(np.float32))  # one chunk: the plain score
    ply = trimesh.load(out / "scan-scored.ply", process=False)
    assert len(ply.vertices) == len(cloud)
    np.testing.assert_allclose(ply.vertices, cloud, atol=1e-6)
    probability = ply.metadata["_ply_raw"]["vertex"]["data"][PROBABILITY_PROPERTY]
    np.testing.assert_allclose(probability, expected.point_scores, rtol=1e-6)
    np.testing.assert_array_equal(ply.colors[:, :3], probability_colours(probability))
    summary = json.loads((out / "scan.json").read_text())
    assert summary["n_points"] == len(cloud) and summary["n_chunks"] == 1
    assert summary["score"] == pytest.approx(expected.score)
    assert summary["threshold"] == 0.5 and summary["flagged"] == (expected.score > 0.5)
    assert summary["fraction_above_0.5"] == pytest.approx((expected.point_scores > 0.5).mean())
    assert len(summary["checkpoint_sha256"]) == 64


def test_score_command_resamples_when_asked_and_says_so(tmp_path, tiny_detector, cloud):
    checkpoint = save_detector(tmp_path / "det.pt", tiny_detector, {})
    np.save(tmp_path / "scan.npy", cloud)
    args = ["score", str(tmp_path / "scan.npy"), "--checkpoint", str(checkpoint)]  # old name
    assert main([*args, "--out", str(tmp_path / "a"), "--resamples", "3"]) == 0
    summary = json.loads((tmp_path / "a" / "scan.json").read_text())
    expected = tiny_detector.with_scoring(resamples=3).score(cloud.astype(np.float32))
    assert summary["resamples"] == 3 and summary["score"] == pytest.approx(expected.score)
    assert main([*args, "--out", str(tmp_path / "b"), "--resamples", "0"]) == 2


def test_a_ply_scan_reads_back_its_points(tmp_path, cloud):
    trimesh.PointCloud(cloud).export(tmp_path / "scan.ply")
    np.testing.assert_allclose(read_cloud(tmp_path / "scan.ply"), cloud, atol=1e-6)


def test_chunks_partition_the_cloud_within_their_limits(cloud):
    chunks = split_chunks(cloud, max_points=100, max_extent=0.5)
    index = np.concatenate(chunks)
    assert sorted(index.tolist()) == list(range(len(cloud)))
    for chunk in chunks:
        assert len(chunk) <= 100 and np.ptp(cloud[chunk], axis=0).max() <= 0.5


def test_a_large_cloud_is_scored_in_chunks_and_every_point_gets_a_probability(tiny_detector, cloud):
    result = score_scan(tiny_detector, cloud, ScanScoringConfig(chunk_points=128))
    assert len(result.chunk_scores) >= 4
    assert result.point_scores.shape == (len(cloud),)
    assert np.all((result.point_scores > 0) & (result.point_scores < 1))
    assert result.score == result.chunk_scores.max()
    # a point's probability is the one its chunk (with its context) gave it
    first = result.chunk == 0
    assert 0 < first.sum() < len(cloud)


def test_each_chunk_is_scored_with_the_points_around_it(tiny_detector, cloud):
    config = ScanScoringConfig(chunk_points=128, margin=0.2)
    result = score_scan(tiny_detector, cloud, config)
    local = cloud.astype(np.float32)
    chunks = split_chunks(local, config.chunk_points, config.chunk_extent)
    for i in (0, len(chunks) - 1):
        own = chunks[i]
        lo, hi = local[own].min(axis=0), local[own].max(axis=0)
        pad = config.margin * (hi - lo).max()
        near = np.all((local >= lo - pad) & (local <= hi + pad), axis=1)
        near[own] = False
        context = np.concatenate([own, np.flatnonzero(near)])
        assert len(context) > len(own)
        expected = tiny_detector.score_batch([local[context]], classify=False)[0]
        np.testing.assert_allclose(result.point_scores[own], expected.point_scores[: len(own)])
        assert result.chunk_scores[i] == pytest.approx(expected.score)
        # scored once: the context shapes the patches, the chunk's score is its own returns'
        (once,) = score_in_chunks(
            tiny_detector, [local], 128, config.chunk_extent, 0.2, context_scores=False
        )
        own_only = tiny_detector.score_batch(
            [local[context]], classify=False, scored_points=[len(own)]
        )[0]
        np.testing.assert_allclose(once.point_scores[own], own_only.point_scores)
        np.testing.assert_allclose(own_only.point_scores, expected.point_scores[: len(own)])
        assert once.chunk_scores[i] == pytest.approx(own_only.score)


def test_clouds_chunked_together_score_as_each_alone(tiny_detector, cloud):
    local = cloud.astype(np.float32)
    other = (local[::2] * 1.5).astype(np.float32)
    together = score_in_chunks(tiny_detector, [local, other], chunk_points=128)
    for points, scored in zip([local, other], together, strict=True):
        (alone,) = score_in_chunks(tiny_detector, [points], chunk_points=128, batch=3)
        np.testing.assert_allclose(scored.point_scores, alone.point_scores, atol=1e-5)
        np.testing.assert_allclose(scored.point_depths, alone.point_depths, atol=1e-6)
        np.testing.assert_array_equal(scored.chunk, alone.chunk)
        assert scored.score == pytest.approx(alone.score, abs=1e-6)
    assert len(together[0].chunk_scores) >= 4


def test_the_env_scores_the_shipped_kind_of_detector_in_chunks(tiny_detector, cloud):
    from inspect_env.env.detectors import BatchDetector, Segment

    adapter = BatchDetector(tiny_detector)
    assert (adapter.chunk_points, adapter.chunk_extent) == (
        SEGMENT_CHUNK_POINTS,
        SEGMENT_CHUNK_EXTENT,
    )
    adapter.chunk_points = 128
    scan = type("Scan", (), {"points_sensor": cloud.astype(np.float32)})()
    (segment,) = adapter.score_segments(None, scan, [Segment(0, np.arange(len(cloud)))])
    (expected,) = score_in_chunks(
        tiny_detector, [scan.points_sensor], 128, adapter.chunk_extent, context_scores=False
    )
    np.testing.assert_allclose(segment.point_scores, expected.point_scores)
    np.testing.assert_allclose(segment.point_depths, expected.point_depths)
    assert segment.score == pytest.approx(expected.score)
    assert segment.is_damaged == (expected.score > tiny_detector.threshold)
    whole = BatchDetector(tiny_detector, chunk_points=0)  # detector_chunk_points=0
    assert whole.chunk_points is None
    (segment,) = whole.score_segments(None, scan, [Segment(0, np.arange(len(cloud)))])
    plain = tiny_detector.score_batch([scan.points_sensor], classify=False)[0]
    np.testing.assert_allclose(segment.point_scores, plain.point_scores)


def test_the_env_scores_with_the_checkpoints_resamples_and_peak_unless_told(tiny_detector, cloud):
    from inspect_env.env.detectors import LEARNED_PEAK_EVIDENCE, BatchDetector, Segment

    plain = BatchDetector(tiny_detector.with_scoring(resamples=2))  # no map settings stored
    assert plain.model.config.resamples == 2  # the detector's own
    assert plain.peak_evidence == LEARNED_PEAK_EVIDENCE
    tuned = tiny_detector.with_scoring()  # a copy
    tuned.metadata = {"map_resamples": 3, "map_peak_evidence": 2.5}
    adapter = BatchDetector(tuned)
    assert adapter.model.config.resamples == 3 and adapter.peak_evidence == 2.5
    assert tuned.config.resamples == 1  # the caller's detector is left as it was
    scan = type("Scan", (), {"points_sensor": cloud.astype(np.float32)})()
    (segment,) = adapter.score_segments(None, scan, [Segment(0, np.arange(len(cloud)))])
    (expected,) = score_in_chunks(
        tuned.with_scoring(resamples=3), [scan.points_sensor], adapter.chunk_points
    )
    np.testing.assert_allclose(segment.point_scores, expected.point_scores)
    told = BatchDetector(tuned, resamples=1)  # InspectStationConfig.detector_resamples=1
    assert told.model.config.resamples == 1


def test_the_env_gates_the_resamples_as_the_checkpoint_says_unless_told(tiny_detector):
    from inspect_env.env.detectors import BatchDetector

    tuned = tiny_detector.with_scoring()  # a copy
    tuned.metadata = {"map_resamples": 4, "map_resample_gate": -2.0}
    assert BatchDetector(tuned).model.config.resample_gate == -2.0
    assert tuned.config.resample_gate is None  # the caller's detector is left as it was
    told = BatchDetector(tuned, resample_gate=-1.0)  # InspectStationConfig.detector_resample_gate
    assert told.model.config.resample_gate == -1.0
    every = BatchDetector(tuned, resample_gate=-1e9)  # every chunk, every resample
    assert every.model.config.resample_gate == -1e9
    assert BatchDetector(tiny_detector).model.config.resample_gate is None  # none stored


def test_the_env_flags_segments_above_the_checkpoints_segment_threshold(tiny_detector, cloud):
    from inspect_env.env.detectors import BatchDetector, Segment

    scan = type("Scan", (), {"points_sensor": cloud.astype(np.float32)})()
    segment = [Segment(0, np.arange(len(cloud)))]
    (own,) = BatchDetector(tiny_detector).score_segments(None, scan, segment)
    assert own.is_damaged == (own.score > tiny_detector.threshold)  # the detector's own
    for stored in (own.score - 1e-3, own.score + 1e-3):
        tuned = tiny_detector.with_scoring()  # a copy
        tuned.metadata = {"map_segment_threshold": stored}
        for chunk_points in (None, 0):  # chunked (the checkpoint's) and whole segments
            adapter = BatchDetector(tuned, chunk_points=chunk_points)
            assert adapter.threshold == adapter.point_scale == stored
            (scored,) = adapter.score_segments(None, scan, segment)
            assert scored.is_damaged == (stored < own.score)
    tuned.metadata = {"map_resamples": 2, "map_segment_threshold": own.score + 1e-3}
    assert BatchDetector(tuned).threshold == own.score + 1e-3  # scored with its 2 resamples
    told = BatchDetector(tuned, resamples=1)  # calibrated for 2: the detector's own instead
    assert told.threshold == told.point_scale == tiny_detector.threshold


def test_the_sensor_position_moves_the_cloud_into_the_sensor_frame(tiny_detector, cloud):
    sensor = (5.0, -2.0, 1.0)
    moved = score_scan(tiny_detector, cloud + sensor, ScanScoringConfig(sensor=sensor))
    plain = score_scan(tiny_detector, cloud)
    np.testing.assert_allclose(moved.point_scores, plain.point_scores, atol=1e-5)


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((10, 3)), "at least 16 points"),
        (np.zeros((100, 4)), r"\(N, 3\) array of x, y, z, got shape \(100, 4\)"),
        (np.zeros((100, 3), np.int64), "floating point .* got dtype int64"),
        (np.where(np.arange(300).reshape(100, 3) == 7, np.nan, 1.0), "1 of 100 points .* point 2"),
        (np.full((100, 3), np.inf), "100 of 100 points have NaN or infinite"),
    ],
)
def test_bad_clouds_are_refused_naming_the_problem(tmp_path, array, message):
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(ValueError, match=message):
        read_cloud(tmp_path / "bad.npy")


def test_bad_files_are_refused_naming_the_problem(tmp_path):
    (tmp_path / "scan.las").write_bytes(b"LASF")
    with pytest.raises(ValueError, match="unsupported file type '.las'; supported: .ply, .pcd"):
        read_cloud(tmp_path / "scan.las")
    np.savez(tmp_path / "scan.npz", xyz=np.zeros((20, 3)))
    with pytest.raises(ValueError, match="no member 'points' .*xyz"):
        read_cloud(tmp_path / "scan.npz")
    (tmp_path / "broken.npy").write_bytes(b"not numpy")
    with pytest.raises(ValueError, match="broken.npy: cannot read it as NPY"):
        read_cloud(tmp_path / "broken.npy")
    with pytest.raises(FileNotFoundError):
        read_cloud(tmp_path / "missing.ply")


ASCII_HEADER = (
    b"ply\nformat ascii 1.0\nelement vertex 20\n"
    b"property float x\nproperty float y\nproperty float z\nend_header\n"
)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"not a ply file\n", "not a PLY file"),
        (b"", "not a PLY file"),
        (ASCII_HEADER + b"1 2 3\n" * 17, "declares 20 vertices but it holds 17"),
        (ASCII_HEADER + b"1 2 x\n" * 20, "in trimesh's PLY parser"),
        (ASCII_HEADER.replace(b"vertex 20", b"vertex many"), "declares no 'element vertex"),
    ],
)
def test_broken_ply_files_are_refused_never_read_in_part(tmp_path, content, message):
    (tmp_path / "scan.ply").write_bytes(content)
    with pytest.raises(ValueError, match=f"scan.ply: cannot read it as PLY: .*{message}"):
        read_cloud(tmp_path / "scan.ply")


def test_a_truncated_binary_ply_is_refused(tmp_path):
    import trimesh

    data = trimesh.PointCloud(np.random.default_rng(0).normal(size=(100, 3))).export(
        file_type="ply"
    )
    (tmp_path / "whole.ply").write_bytes(data)
    assert read_cloud(tmp_path / "whole.ply").shape == (100, 3)
    (tmp_path / "cut.ply").write_bytes(data[: len(data) - 12])  # the last point
    with pytest.raises(ValueError, match="cut.ply: cannot read it as PLY"):
        read_cloud(tmp_path / "cut.ply")


def test_the_command_reports_a_bad_scan_without_a_traceback(tmp_path, capsys):
    np.save(tmp_path / "bad.npy", np.zeros((5, 3)))
    assert main(["score", str(tmp_path / "bad.npy"), "--out", str(tmp_path / "o")]) == 2
    assert "at least 16 points" in capsys.readouterr().err


def test_several_files_are_scored_in_one_call_and_a_bad_one_skipped(
    tmp_path, tiny_detector, cloud, capsys
):
    checkpoint = save_detector(tmp_path / "det.pt", tiny_detector, {})
    np.save(tmp_path / "a.npy", cloud)
    np.save(tmp_path / "b.npy", cloud[::-1] + 0.5)
    np.save(tmp_path / "bad.npy", np.zeros((5, 3)))
    files = [str(tmp_path / f) for f in ("a.npy", "bad.npy", "b.npy")]
    args = ["score", *files, "--out", str(tmp_path / "o"), "--checkpoint", str(checkpoint)]
    assert main([*args, "--device", "cpu"]) == 2  # one file refused: the status says so
    assert "bad.npy: needs at least 16 points" in capsys.readouterr().err
    for name, points in (("a", cloud), ("b", cloud[::-1] + 0.5)):
        summary = json.loads((tmp_path / "o" / f"{name}.json").read_text())
        assert summary["score"] == pytest.approx(score_scan(tiny_detector, points).score)
    assert not (tmp_path / "o" / "bad.json").exists()


def test_files_that_would_write_the_same_outputs_are_refused_first(tmp_path, tiny_detector, cloud):
    for folder in ("x", "y"):
        (tmp_path / folder).mkdir()
        np.save(tmp_path / folder / "scan.npy", cloud)
    with pytest.raises(ValueError, match="x/scan.npy and .*y/scan.npy would both write scan-"):
        score_files(
            tiny_detector,
            [tmp_path / "x/scan.npy", tmp_path / "y/scan.npy"],
            tmp_path / "o",
        )
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("field", "value"), [("chunk_points", 10), ("margin", 2.0), ("chunk_extent", 0.0)]
)
def test_scan_scoring_config_names_a_bad_field(field, value):
    with pytest.raises(ValueError, match=f"ScanScoringConfig.{field}"):
        ScanScoringConfig(**{field: value})


def test_the_shipped_detector_brings_the_map_settings_chosen_for_it():
    from inspect_env import DEPRECATED_ENV_IDS
    from inspect_env.env.detectors import resolve_detector

    shipped = resolve_detector("pointnet", 10, 0.0015, 4.0, device="cpu")
    assert shipped.model.config.resamples == 4  # docs/detector-notes.md, the peak rule
    assert shipped.model.config.resample_gate == -1.0  # model card, "A resample gate of -1"
    assert shipped.threshold == pytest.approx(0.4457, abs=1e-4)  # for 4 gated resamples
    assert shipped.model.threshold == pytest.approx(0.3784, abs=1e-4)  # for one (data/val3)
    assert (shipped.cell_threshold, shipped.detection_evidence) == (1.0, 16.0)
    assert shipped.peak_evidence == 3.0 and shipped.log_odds_offset == -2.0
    one = resolve_detector("pointnet", 10, 0.0015, 4.0, device="cpu", resamples=1)
    assert one.model.config.resamples == 1 and one.threshold == one.model.threshold
    assert DEPRECATED_ENV_IDS["InspectStation-v0"]["detector_resamples"] == 1
