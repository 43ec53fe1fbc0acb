"""The damage scorer: patches, point scores, checkpoints, training, calibration, evaluation."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import detector
from detector.checkpoint import CheckpointError, load_checkpoint, save_detector
from detector.dataset import CloudRecord, Dataset, write_dataset
from detector.evaluate import evaluate, segment_size_report, write_report
from detector.metrics import auroc, matched_auroc, threshold_at_fpr, tpr_at_fpr
from detector.model import PointNetConfig
from detector.patch_model import PatchAEConfig, surface_height
from detector.patches import (
    PatchConfig,
    extract_patches,
    farthest_point_sample,
    nearest_members,
)
from detector.scoring import (
    Detector,
    DetectorNet,
    ModelConfig,
    ScoringConfig,
    canonical_resample,
    grid_height_at,
    patch_surfaces,
    point_outputs,
)
from detector.train import TrainConfig, train

TINY = ModelConfig(
    classifier=PointNetConfig(n_points=256, base_width=8),
    patch_ae=PatchAEConfig(widths=(32, 32), latent=8, decoder_widths=(64,), grid=6),
    scoring=ScoringConfig(n_points=256, patches=PatchConfig(n_patches=12, patch_points=32)),
)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def skin(rng, n=400, dent=0.0, curvature=0.0):
    """A patch of surface 3 m in front of the sensor; ``dent`` metres deep at its middle."""
    xy = rng.uniform(-0.6, 0.6, size=(n, 2))
    z = 3.0 + curvature * (xy**2).sum(1)
    r = np.linalg.norm(xy - 0.1, axis=1)
    depth = dent * np.clip(1 - (r / 0.1) ** 2, 0, None)  # a 10 cm pit, smaller than a patch
    z = z + depth + rng.normal(0, 0.001, n)  # pushed away from the sensor
    mask = depth > 0.002
    return np.column_stack([xy, z]).astype(np.float32), mask


def records(rng, n, damaged_fraction):
    out = []
    for i in range(n):
        bad = i < damaged_fraction * n
        points, mask = skin(rng, n=600, dent=0.03 if bad else 0.0, curvature=rng.uniform(-0.2, 0.2))
        out.append(
            CloudRecord(
                points=points,
                damage_mask=mask & bad,
                label=int(i % 4),
                damaged=bool(bad),
                sensor_pose=np.eye(4),
                tier=2 if bad else 0,
            )
        )
    rng.shuffle(out)
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("det")
    rng = np.random.default_rng(0)
    write_dataset(
        root / "train",
        records(rng, 120, 0.2),
        generator={"name": "skins"},
        seed=0,
        sources=["synthetic"],
    )
    write_dataset(
        root / "test",
        records(rng, 60, 0.3),
        generator={"name": "skins"},
        seed=1,
        sources=["synthetic"],
    )
    config = TrainConfig(epochs=15, batch_size=16, learning_rate=3e-3, patience=20)
    best = train(root / "train", root / "run", TINY, config, show_progress=False)
    return root, best


def test_grid_gather_matches_grid_sample():
    torch.manual_seed(0)
    heights = torch.randn(2, 5, 8, 8)
    patch = torch.randint(0, 5, (2, 50))
    xy = torch.rand(2, 50, 2) * 2.4 - 1.2  # some outside the square: border extended
    rows = torch.arange(2)[:, None]
    reference = surface_height(heights[rows, patch].reshape(100, 8, 8), xy.reshape(100, 1, 2))
    torch.testing.assert_close(grid_height_at(heights, patch, xy), reference.reshape(2, 50))


def test_patches_of_a_plane_are_flat_and_face_the_sensor():
    points, _ = skin(np.random.default_rng(1), n=600)
    patches = extract_patches(torch.from_numpy(points)[None], PatchConfig(16, 32))
    assert patches.local.shape == (1, 16, 32, 3)
    assert patches.local[..., 2].abs().max() < 0.006  # noise only
    normal = patches.frame[0, :, 2]
    assert torch.all((normal * -patches.center[0]).sum(-1) > 0)
    assert patches.local[..., :2].norm(dim=-1).max() <= 2**-0.5 + 1e-5


def test_scores_are_permutation_invariant_and_shaped():
    net = DetectorNet(TINY)
    det = Detector(net, threshold=0.01)
    points, _ = skin(np.random.default_rng(2), n=500, dent=0.03)
    perm = np.random.default_rng(3).permutation(len(points))
    a, b = det.score(points), det.score(points[perm])
    assert a.point_scores.shape == (500,) and a.class_probs.shape == (4,)
    assert a.score == pytest.approx(b.score, abs=1e-6)
    np.testing.assert_allclose(a.point_scores[perm], b.point_scores, atol=1e-6)
    np.testing.assert_allclose(a.class_probs, b.class_probs, atol=1e-6)
    with pytest.raises(ValueError, match="cloud 1"):
        det.score_batch([points, points[:5]])
    with pytest.raises(ValueError, match=r"cloud 1: a coordinate is [0-9.]+e\+30 m; .*metres"):
        det.score_batch([points, points * 1e30 / 3])  # float32 covariances would overflow


def test_tiny_trained_detector_separates_dents_from_clean_skin(trained):
    root, best = trained
    det = detector.load(best)
    test = Dataset(root / "test")
    scores = np.array([s.score for s in det.score_batch([r.points for r in test])])
    assert auroc(scores, test.damaged) > 0.9
    result = evaluate(det, test)
    assert result["per_point_auroc"] > 0.8
    report = write_report(result, root / "report")
    for name in ("metrics.json", "report.md", "confusion.png", "roc.png", "scores.png"):
        assert (report.parent / name).stat().st_size > 0
    assert "medium" in report.read_text()
    size = result["segment_size"]
    sizes = np.array([len(r.points) for r in test])
    assert size["median_points_damaged"] == np.median(sizes[test.damaged])
    assert size["points_auroc"] == pytest.approx(auroc(sizes, test.damaged))
    assert 0.0 <= size["size_matched_auroc"] <= 1.0 or np.isnan(size["size_matched_auroc"])
    assert "the point count alone ranks them with AUROC" in report.read_text()


def test_segment_size_report_discounts_a_score_that_reads_the_size():
    rng = np.random.default_rng(8)
    damaged = rng.random(600) < 0.3
    n_points = np.round(np.exp(rng.normal(7, 1, 600) + 1.2 * damaged)).astype(int)
    score = np.log(n_points) + rng.normal(scale=0.05, size=600)  # grows with size only
    report = segment_size_report(n_points, damaged, score, zscore=-score)
    assert report["points_auroc"] > 0.75 and auroc(score, damaged) > 0.75
    assert report["size_matched_auroc"] == pytest.approx(0.5, abs=0.1)
    assert report["zscore_size_matched_auroc"] == pytest.approx(0.5, abs=0.1)
    assert "zscore_size_matched_auroc" not in segment_size_report(n_points, damaged, score, None)


def test_save_load_round_trip_and_clear_errors(trained, tmp_path):
    _, best = trained
    det = detector.load(best)
    points, _ = skin(np.random.default_rng(4))
    path = save_detector(tmp_path / "copy.pt", det, {"note": "round trip"})
    again = detector.load(path)
    np.testing.assert_array_equal(det.score(points).point_scores, again.score(points).point_scores)
    assert again.thresholds == det.thresholds
    with pytest.raises(CheckpointError, match="detector.load"):
        load_checkpoint(path)
    broken = tmp_path / "broken.pt"
    broken.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt"):
        detector.load(broken)


def test_nan_weights_in_the_patch_autoencoder_are_refused(tmp_path):
    net = DetectorNet(TINY)
    with torch.no_grad():
        net.patch_ae.to_latent.bias[0] = float("nan")
    path = save_detector(tmp_path / "nan.pt", Detector(net, threshold=0.01), {})
    with pytest.raises(CheckpointError, match=r"nan.pt is corrupt: tensor .*patch_ae.to_latent"):
        detector.load(path)


def test_shipped_detector_carries_weight_hashes():
    raw = torch.load(detector.SHIPPED_MODEL, weights_only=True)
    assert set(raw["weights_sha256"]) == set(raw["state_dict"])
    assert detector.SHIPPED_MODEL.stat().st_size <= 20e6
    detector.load()


def test_training_resumes_from_last_checkpoint(trained):
    root, _ = trained
    lines = (root / "run" / "log.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 15
    config = TrainConfig(epochs=16, batch_size=16, learning_rate=3e-3, patience=20)
    train(root / "train", root / "run", TINY, config, show_progress=False)
    lines = (root / "run" / "log.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 16 and lines[-1].startswith("16,")


def _train_config(epochs: int) -> TrainConfig:
    return TrainConfig(epochs=epochs, batch_size=8, learning_rate=3e-3, patience=20)


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("small") / "data"
    rng = np.random.default_rng(8)
    write_dataset(
        root, records(rng, 40, 0.25), generator={"name": "skins"}, seed=0, sources=["synthetic"]
    )
    return root


def _log_rows(run) -> list[dict]:
    import csv

    with (run / "log.csv").open(newline="") as handle:
        return [{k: v for k, v in r.items() if k != "minutes"} for r in csv.DictReader(handle)]


def test_resumed_training_is_bit_identical_to_an_uninterrupted_run(small_data, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train(small_data, straight, TINY, _train_config(3), show_progress=False)
    train(small_data, resumed, TINY, _train_config(2), show_progress=False)
    # A kill after epoch 2's checkpoint but before its log row, and one during a later save.
    log = resumed / "log.csv"
    log.write_text("".join(log.read_text().splitlines(keepends=True)[:-1]))
    (resumed / ".last.pt.x1y2z3.tmp").write_bytes(b"half a checkpoint")
    train(small_data, resumed, TINY, _train_config(3), show_progress=False)
    assert not list(resumed.glob(".*.tmp"))
    assert [r["epoch"] for r in _log_rows(resumed)] == ["1", "2", "3"]
    assert _log_rows(resumed) == _log_rows(straight)
    a, b = (torch.load(r / "last.pt", weights_only=True) for r in (straight, resumed))
    assert a["weights_sha256"] == b["weights_sha256"]
    assert a["thresholds"] == b["thresholds"]


def test_training_on_chunks_learns_the_chunks_and_calibrates_as_the_env_scores(
    small_data, tmp_path
):
    from detector.scan_scoring import chunks_with_context, score_in_chunks
    from detector.train import _chunk_samples, _load

    config = TrainConfig(epochs=1, batch_size=8, chunk_points=200, chunk_extent=4.0)
    dataset = Dataset(small_data)
    records = _load(dataset)
    clouds, masks, labels, damaged = _chunk_samples(*records[:3], np.arange(len(dataset)), config)
    expected = [
        (i, context)
        for i in range(len(dataset))
        for _, context in chunks_with_context(records[0][i], 200, 4.0)
    ]
    assert len(clouds) == len(expected) > 2 * len(dataset)  # 600-point skins, 3-4 chunks each
    for (i, context), cloud, mask, label in zip(expected, clouds, masks, labels, strict=True):
        np.testing.assert_array_equal(cloud, records[0][i][context])
        np.testing.assert_array_equal(mask, records[1][i][context])
        assert label == records[2][i]
    assert np.array_equal(damaged, [m.any() for m in masks])
    assert 0 < damaged.sum() < sum(records[3][i] for i, _ in expected)  # clean chunks of dents

    best = train(small_data, tmp_path / "run", TINY, config, show_progress=False)
    trained = detector.load(best, "cpu")
    assert trained.metadata["map_chunk_points"] == 200
    val = [c for c, bad in zip(records[0][-8:], records[3][-8:], strict=True) if not bad]
    scores = [s.score for s in score_in_chunks(trained, val, 200, 4.0, batch=64)]
    assert trained.threshold == pytest.approx(threshold_at_fpr(np.array(scores), 0.05), rel=1e-5)


def test_fine_tuning_starts_from_the_checkpoints_damage_networks(small_data, tmp_path):
    start = train(small_data, tmp_path / "start", TINY, _train_config(1), show_progress=False)
    config = replace(_train_config(1), learning_rate=1e-12, init=str(start))
    other_model = replace(TINY, scoring=replace(TINY.scoring, top_k=3))  # ignored: init's config
    tuned = train(small_data, tmp_path / "tuned", other_model, config, show_progress=False)
    a, b = detector.load(start, "cpu"), detector.load(tuned, "cpu")
    assert b.net.config == a.net.config
    assert b.metadata["train_config"]["init"] == str(start)
    # the weights (not the batch-norm statistics, which training updates) are not fresh ones
    for (name, x), (_, y) in zip(a.net.named_parameters(), b.net.named_parameters(), strict=True):
        torch.testing.assert_close(x, y, atol=1e-8, rtol=0, msg=name)


def test_diverged_training_says_so(small_data, tmp_path, monkeypatch):
    from detector import train as train_module

    monkeypatch.setattr(train_module, "patch_loss", lambda *a, **k: torch.tensor(float("nan")))
    with pytest.raises(RuntimeError, match=r"training diverged in epoch 1: training loss .* nan"):
        train(small_data, tmp_path / "run", TINY, _train_config(1), show_progress=False)


def test_calibration_gives_the_asked_false_positive_rate():
    rng = np.random.default_rng(5)
    normal, damaged = rng.normal(0, 1, 20000), rng.normal(3, 1, 2000)
    for fpr in (0.01, 0.05, 0.2):
        threshold = threshold_at_fpr(normal[:10000], fpr)
        assert abs((normal[10000:] > threshold).mean() - fpr) < 0.01
    labels = np.r_[np.zeros(20000, bool), np.ones(2000, bool)]
    scores = np.r_[normal, damaged]
    assert tpr_at_fpr(scores, labels, 0.05) == pytest.approx(0.91, abs=0.03)


def test_auroc_matches_pairwise_counting():
    rng = np.random.default_rng(6)
    scores = np.round(rng.normal(size=300), 1)  # ties included
    labels = rng.random(300) < 0.3
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean()
    assert auroc(scores, labels) == pytest.approx(pairs)


def test_matched_auroc_compares_only_alike_pairs():
    """A score that follows a covariate the positives have more of looks like a detector to
    the plain AUROC and like chance once only alike pairs are compared."""
    rng = np.random.default_rng(7)
    labels = rng.random(2000) < 0.3
    size = rng.normal(size=2000) + 1.5 * labels  # the positives are larger
    scores = size + rng.normal(scale=0.1, size=2000)  # the score reads only the size
    assert auroc(scores, labels) > 0.8
    assert matched_auroc(scores, labels, size, 0.05) == pytest.approx(0.5, abs=0.05)
    assert matched_auroc(scores, labels, size, 1e9) == pytest.approx(auroc(scores, labels))
    assert np.isnan(matched_auroc([0.0, 1.0], [False, True], [0.0, 5.0], 1.0))
    with pytest.raises(ValueError, match="covariate: shape"):
        matched_auroc(scores, labels, size[:10], 0.1)
    with pytest.raises(ValueError, match="tolerance"):
        matched_auroc(scores, labels, size, -1.0)


def test_missing_shipped_model_says_how_to_train(monkeypatch, tmp_path):
    monkeypatch.setattr(detector, "SHIPPED_MODEL", tmp_path / "none.pt")
    with pytest.raises(FileNotFoundError, match="python -m detector train"):
        detector.load()


def test_context_hides_the_patch_middle_from_the_encoder():
    config = PatchConfig(n_patches=4, patch_points=32, hole_points=10)
    points, _ = skin(np.random.default_rng(7), n=300)
    patches = extract_patches(torch.from_numpy(points)[None], config)
    context = config.context(patches.local)
    assert context.shape[-2] == 22
    # members are ordered by distance from the seed (their first), so the hole is the nearest ten
    cloud = torch.from_numpy(points)
    members = cloud[patches.members[0]]  # (P, K, 3)
    distance = (members - members[:, :1]).norm(dim=-1)
    assert torch.all(distance[:, 1:] >= distance[:, :-1] - 1e-6)
    np.testing.assert_allclose(context.numpy(), patches.local[..., 10:, :].numpy())
    with pytest.raises(ValueError, match="hole_points"):
        PatchConfig(patch_points=32, hole_points=30)


def test_fused_shared_max_matches_the_layer_stack():
    from detector.patch_model import PatchAE

    torch.manual_seed(0)
    ae = PatchAE(PatchAEConfig(widths=(16, 32), latent=4, decoder_widths=(8,), grid=3))
    x = torch.randn(20, 24, 3)
    for _ in range(3):
        ae(x)  # moves the batch-norm statistics away from their initial values
    ae.eval()
    with torch.no_grad():
        fused = ae(x)
    torch.testing.assert_close(fused, ae(x).detach(), atol=1e-5, rtol=1e-5)


def test_the_fused_layers_are_cached_until_the_weights_change():
    from detector.patch_model import PatchAE

    torch.manual_seed(2)
    config = PatchAEConfig(widths=(16, 32), latent=4, decoder_widths=(8,), grid=3)
    ae, other = PatchAE(config), PatchAE(config)
    x = torch.randn(20, 24, 3)

    def fused_and_reference():
        ae.eval()
        with torch.no_grad():
            out = (
                ae(x),
                ae.decoder(ae.to_latent(ae.encoder(x.reshape(-1, 3)).view(20, 24, -1).amax(1))),
            )
        return out[0], out[1].view(20, 3, 3)

    first, reference = fused_and_reference()
    torch.testing.assert_close(first, reference, atol=1e-5, rtol=1e-5)
    cache = ae.encoder.__dict__["_fused_cache"]
    fused_and_reference()
    assert ae.encoder.__dict__["_fused_cache"] is cache  # unchanged weights: reused
    ae.train()
    optimizer = torch.optim.SGD(ae.parameters(), lr=0.1)
    ae(x).square().mean().backward()  # also moves the batch-norm statistics
    optimizer.step()
    stepped, reference = fused_and_reference()
    torch.testing.assert_close(stepped, reference, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(stepped, first)
    ae.load_state_dict(other.state_dict())
    loaded, reference = fused_and_reference()
    torch.testing.assert_close(loaded, reference, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(loaded, stepped)


def test_fused_shared_max_over_many_small_sets_is_blocked_and_exact():
    from detector.model import _FUSED_ROWS, shared_max_fused
    from detector.patch_model import PatchAE, fused_layers

    torch.manual_seed(1)
    ae = PatchAE(PatchAEConfig(widths=(16, 32), latent=4, decoder_widths=(8,), grid=3)).eval()
    x = torch.randn(3 * _FUSED_ROWS // 24 + 5, 24, 3)  # four blocks of whole sets
    layers = fused_layers(ae.encoder)
    with torch.no_grad():
        blocked = shared_max_fused(x, layers, "relu")
        one_by_one = torch.cat([shared_max_fused(s[None], layers, "relu") for s in x[:40]])
        reference = ae.encoder(x.reshape(-1, 3)).reshape(len(x), 24, -1).amax(1)
    assert blocked.shape == (len(x), 32)
    torch.testing.assert_close(blocked[:40], one_by_one)
    torch.testing.assert_close(blocked, reference, atol=1e-5, rtol=1e-5)


def test_size_groups_pad_little_and_cover_every_cloud_once():
    from detector.scoring import size_groups

    lengths = [2048, 30, 2000, 1100, 16, 900, 5000, 2048, 40]
    groups = size_groups(lengths, 4096)
    assert sorted(i for g in groups for i in g) == list(range(len(lengths)))
    for g in groups:
        sizes = [lengths[i] for i in g]
        assert sizes == sorted(sizes, reverse=True)  # the first is the largest: the padding
        assert len(g) == 1 or len(g) * sizes[0] <= 4096
        assert 2 * sizes[-1] >= sizes[0]
    assert [6] in groups  # larger than the block: alone
    assert size_groups([], 4096) == []


@pytest.mark.parametrize("resamples", [1, 3])
def test_clouds_of_mixed_sizes_score_together_as_alone(resamples):
    det = Detector(DetectorNet(TINY), threshold=0.5).with_scoring(resamples=resamples)
    rng = np.random.default_rng(5)
    clouds = [skin(rng, n=n, dent=0.03 * (i % 2))[0] for i, n in enumerate([300, 40, 290, 600, 17])]
    together = det.score_batch(clouds, classify=False)
    for cloud, scored in zip(clouds, together, strict=True):
        alone = det.score_batch([cloud], classify=False)[0]
        assert scored.point_scores.shape == (len(cloud),)
        np.testing.assert_allclose(scored.point_scores, alone.point_scores, atol=1e-6)
        np.testing.assert_allclose(scored.point_depths, alone.point_depths, atol=1e-7)
        assert scored.score == pytest.approx(alone.score, abs=1e-6)


def test_resamples_average_the_point_logits_of_shifted_canonical_resamples():
    det = Detector(DetectorNet(TINY), threshold=0.5)
    points, _ = skin(np.random.default_rng(6), n=700, dent=0.03)
    single = det.score_batch([points], classify=False)[0]
    same = det.with_scoring(resamples=1).score_batch([points], classify=False)[0]
    np.testing.assert_array_equal(same.point_scores, single.point_scores)
    shifted = canonical_resample(points, 256, 0.5)  # half a stride later: other points
    assert not (shifted[:, None] == canonical_resample(points, 256)[None]).all(-1).any()
    logits = torch.stack([_point_logits(det, points, 0.0), _point_logits(det, points, 0.5)])
    double = det.with_scoring(resamples=2).score_batch([points], classify=False)[0]
    expected = torch.sigmoid(logits.mean(0)).numpy()
    np.testing.assert_allclose(double.point_scores, expected, rtol=1e-5, atol=1e-7)
    top = torch.sigmoid(logits.sort(dim=1).values[:, -det.config.top_k :].mean(1))
    assert double.score == pytest.approx(float(top.max()), rel=1e-5)  # the higher resample
    assert float(top.min()) < double.score
    assert not np.allclose(double.point_scores, single.point_scores, atol=1e-4)
    reversed_order = det.with_scoring(resamples=2).score_batch([points[::-1]], classify=False)
    np.testing.assert_array_equal(reversed_order[0].point_scores[::-1], double.point_scores)
    for bad, message in ((0, "resamples must be >= 1"), (1.5, "resamples must be an int")):
        with pytest.raises(ValueError, match=message):
            det.with_scoring(resamples=bad)
    with pytest.raises(ValueError, match="ScoringConfig: .*resample"):
        det.with_scoring(resample=2)


def test_the_resample_gate_rescores_only_the_clouds_whose_first_resample_reaches_it():
    det = Detector(DetectorNet(TINY), threshold=0.5)
    rng = np.random.default_rng(8)
    clouds = [skin(rng, n=n, dent=0.03 * (i % 2))[0] for i, n in enumerate([400, 260, 500, 90])]
    one = det.score_batch(clouds, classify=False)
    three = det.with_scoring(resamples=3).score_batch(clouds, classify=False)
    tops = [float(_logit(s.point_scores).max()) for s in one]
    gate = float(np.median(tops))  # half the clouds reach it
    gated = det.with_scoring(resamples=3, resample_gate=gate).score_batch(clouds, classify=False)
    for top, first, every, scored in zip(tops, one, three, gated, strict=True):
        expected = every if top >= gate else first
        np.testing.assert_allclose(scored.point_scores, expected.point_scores, atol=1e-6)
        np.testing.assert_allclose(scored.point_depths, expected.point_depths, atol=1e-7)
        assert scored.score == pytest.approx(expected.score, abs=1e-6)
    assert sum(top >= gate for top in tops) == 2
    no_gate = det.with_scoring(resamples=3, resample_gate=-1e9)
    for every, scored in zip(three, no_gate.score_batch(clouds, classify=False), strict=True):
        np.testing.assert_array_equal(scored.point_scores, every.point_scores)
    for bad in (math.nan, math.inf, True, "high"):
        with pytest.raises(ValueError, match="ScoringConfig.resample_gate must be a finite"):
            det.with_scoring(resample_gate=bad)


def test_only_the_scored_returns_get_scores_and_decide_the_cloud_score_and_the_gate():
    det = Detector(DetectorNet(TINY), threshold=0.5)
    rng = np.random.default_rng(9)
    clouds = [skin(rng, n=n, dent=0.03 * (i % 2))[0] for i, n in enumerate([400, 260, 500, 90])]
    counts = [300, 100, 260, 60]  # the rest of each cloud is context
    one = det.score_batch(clouds, classify=False)
    scored = det.score_batch(clouds, classify=False, scored_points=counts)
    for n, every, part in zip(counts, one, scored, strict=True):
        assert part.point_scores.shape == part.point_depths.shape == (n,)
        # the context still shapes the patches: the scored returns keep their scores
        np.testing.assert_allclose(part.point_scores, every.point_scores[:n], atol=1e-6)
        np.testing.assert_allclose(part.point_depths, every.point_depths[:n], atol=1e-7)
        top = np.sort(_logit(every.point_scores[:n]))[-det.config.top_k :].mean()
        assert part.score == pytest.approx(float(torch.sigmoid(torch.tensor(top))), abs=1e-4)
    assert any(
        p.score != pytest.approx(e.score, abs=1e-4) for p, e in zip(scored, one, strict=True)
    )
    three = det.with_scoring(resamples=3).score_batch(clouds, classify=False, scored_points=counts)
    tops = [float(_logit(s.point_scores).max()) for s in scored]
    gate = float(np.median(tops))
    gated = det.with_scoring(resamples=3, resample_gate=gate)
    results = gated.score_batch(clouds, classify=False, scored_points=counts)
    for top, first, every, result in zip(tops, scored, three, results, strict=True):
        expected = every if top >= gate else first  # the scored returns' top decides
        np.testing.assert_allclose(result.point_scores, expected.point_scores, atol=1e-6)
    for bad, message in (
        ([300, 100], "2 counts for 4 clouds"),
        ([300, 100, 260, 91], r"scored_points\[3\] must be an int in 1..90"),
        ([0, 100, 260, 60], r"scored_points\[0\] must be an int in 1..400"),
        ([300, 100.0, 260, 60], r"scored_points\[1\] must be an int"),
    ):
        with pytest.raises(ValueError, match=message):
            det.score_batch(clouds, classify=False, scored_points=bad)


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float64)
    return np.log(p) - np.log1p(-p)


@torch.no_grad()
def _point_logits(det: Detector, points: np.ndarray, offset: float) -> torch.Tensor:
    """Damage logits (N,) of every point against the patches of one shifted resample."""
    sampled = torch.from_numpy(canonical_resample(points, det.config.n_points, offset)[None])
    patches, heights = patch_surfaces(det.net, sampled, det.config.patches)
    return point_outputs(det.net, patches, heights, torch.from_numpy(points[None]))[1][0]


def test_classes_without_the_damage_networks_are_the_same_classes():
    det = Detector(DetectorNet(TINY), threshold=0.5).with_scoring(resamples=2)
    points, _ = skin(np.random.default_rng(4), n=300, dent=0.03)
    full, classes = det.score(points), det.score_batch([points], damage=False)[0]
    assert classes.label == full.label
    np.testing.assert_array_equal(classes.class_probs, full.class_probs)
    assert classes.reconstruction_score == full.reconstruction_score
    assert np.isnan(classes.score) and not classes.is_damaged
    assert classes.point_scores.shape == (300,) and np.isnan(classes.point_scores).all()
    with pytest.raises(ValueError, match="nothing to score"):
        det.score_batch([points], classify=False, damage=False)


def test_scoring_without_the_classifier_gives_the_same_damage_scores():
    det = Detector(DetectorNet(TINY), threshold=0.5)
    points, _ = skin(np.random.default_rng(4), n=300, dent=0.03)
    full, fast = det.score(points), det.score_batch([points], classify=False)[0]
    assert fast.score == full.score
    np.testing.assert_array_equal(fast.point_scores, full.point_scores)
    assert fast.label == -1 and fast.label_name == "unclassified"
    assert np.isnan(fast.class_probs).all() and np.isnan(fast.reconstruction_score)


def test_recall_by_damage_points_bins_every_damaged_cloud():
    from detector.evaluate import recall_by_damage_points

    rng = np.random.default_rng(0)
    damaged = np.array([False] * 40 + [True] * 6)
    s = {
        "score": np.concatenate([rng.uniform(0, 0.5, 40), [0.9, 0.1, 0.9, 0.9, 0.1, 0.95]]),
        "damaged": damaged,
        "tier": np.where(damaged, 2, 0),
        "damage_points": np.array([0] * 40 + [12, 15, 40, 50, 120, 400]),
    }
    rows = recall_by_damage_points(s)["medium"]
    assert {k: v["n"] for k, v in rows.items()} == {"10-29": 2, "30-99": 2, "100-299": 1, "300+": 1}
    assert rows["10-29"]["recall"] == 0.5 and rows["100-299"]["recall"] == 0.0


def test_canonical_order_is_lexicographic_with_ties_signs_and_zeros():
    from detector.ordering import canonical_order

    rng = np.random.default_rng(7)
    clouds = [
        rng.normal(0, 2, (500, 3)).astype(np.float32),
        np.array([[0.0, 1, 2], [-0.0, 1, 1], [0.0, -1, 5], [-1e-30, 3, 0]], np.float32),
        np.repeat(rng.normal(size=(50, 3)).astype(np.float32), 3, axis=0),  # x and y ties
        rng.normal(size=(40, 3)),  # float64: the plain lexsort
    ]
    clouds[2][:, 2] = rng.normal(size=150)
    for points in clouds:
        np.testing.assert_array_equal(
            points[canonical_order(points)], points[np.lexsort(points.T[::-1])]
        )


def test_patch_members_are_the_exact_nearest_neighbours_far_from_the_sensor():
    rng = np.random.default_rng(8)
    xy = rng.uniform(-0.15, 0.15, (1024, 2))  # 1 cm between returns, 15 m away
    points = np.column_stack([xy + 10.0, 8.0 + 0.05 * xy[:, 0] ** 2]).astype(np.float32)
    cloud = torch.from_numpy(points)[None]
    patches = extract_patches(cloud, PatchConfig(n_patches=16, patch_points=32))
    seeds = patches.members[0, :, 0]  # the nearest member of a patch is its seed
    p64 = points.astype(np.float64)
    d2 = ((p64[seeds][:, None] - p64[None]) ** 2).sum(-1)
    expected = np.sort(np.argsort(d2, axis=1, kind="stable")[:, :32], axis=1)
    np.testing.assert_array_equal(np.sort(patches.members[0].numpy(), axis=1), expected)


def test_farthest_point_sample_takes_the_farthest_point_each_time_and_skips_padding():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(2, 200, 3)).astype(np.float32)
    valid = np.ones((2, 200), dtype=bool)
    valid[1, :5] = valid[1, 150:] = False  # padding before and after the second cloud
    chosen = farthest_point_sample(torch.from_numpy(points), 12, torch.from_numpy(valid))
    for cloud, mask, picks in zip(points.astype(np.float64), valid, chosen.numpy(), strict=True):
        expected = [int(np.flatnonzero(mask)[0])]
        gap = np.where(mask, np.inf, -np.inf)
        for _ in range(11):
            gap = np.minimum(gap, ((cloud - cloud[expected[-1]]) ** 2).sum(axis=1))
            expected.append(int(gap.argmax()))
        assert picks.tolist() == expected
        assert mask[picks].all()


def test_nearest_members_are_the_k_smallest_nearest_first_ties_in_index_order():
    distance = torch.tensor([[[5.0, 1.0, 3.0, 1.0, 0.5, 9.0, 3.0]]])
    assert nearest_members(distance, 4).tolist() == [[[4, 1, 3, 2]]]
    rng = np.random.default_rng(4)
    values = torch.from_numpy(rng.random((3, 5, 300), dtype=np.float32))
    expected = values.topk(20, dim=-1, largest=False).indices  # no ties among random floats
    assert torch.equal(nearest_members(values, 20), expected)


def test_bench_prints_every_row_and_the_descriptor_cost():
    from detector.bench import run
    from detector.shape_head import ShapeHeadConfig

    det = Detector(DetectorNet(replace(TINY, shape_head=ShapeHeadConfig())), threshold=0.5)
    lines = run(det.with_scoring(resamples=2), n_points=300, batch=4, repeats=1)
    assert "2 resample(s)" in lines[0]
    rows = [line.split("|")[1:3] for line in lines[3:7]]
    assert [(t.strip(), o.strip()) for t, o in rows] == [
        ("1", "full"),
        ("1", "damage only"),
        ("2", "full"),
        ("2", "damage only"),
    ]
    assert lines[-1].startswith("shape-head descriptors") and lines[-1].endswith("a cloud")
