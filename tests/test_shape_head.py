"""The metric classification head: training, choice on validation, checkpoints, scoring."""

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

import detector
from detector.checkpoint import load_detector, save_detector
from detector.dataset import CloudRecord, Dataset, write_dataset
from detector.descriptors import N_DESCRIPTORS
from detector.evaluate import evaluate, write_report
from detector.model import PointNetConfig
from detector.patch_model import PatchAEConfig
from detector.patches import PatchConfig
from detector.scoring import Detector, DetectorNet, ModelConfig, ScoringConfig
from detector.shape_head import ShapeHead, ShapeHeadConfig
from detector.train_classifier import (
    ClassifierTrainConfig,
    Features,
    choose_head,
    tail_split,
    train_classifier,
    train_shape_head,
    with_head,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread")

TINY = ModelConfig(
    classifier=PointNetConfig(n_points=128, base_width=8),
    patch_ae=PatchAEConfig(widths=(16, 16), latent=4, decoder_widths=(16,), grid=4),
    scoring=ScoringConfig(n_points=128, patches=PatchConfig(n_patches=8, patch_points=16)),
)

SHIPPED_DAMAGE_WEIGHTS = "917dbb3ecf11e7322026068b2a7c57a8c097c773696be0d3102709b9926e6dc4"
"""SHA-256 over the stored per-tensor hashes of the shipped detector's damage networks
(everything but ``shape_head.*``): those of ``fused.pt``, taken before the shape head was
moved onto them (``python -m detector calibrate --head-from``)."""


def _tiny_detector(seed=0) -> Detector:
    torch.manual_seed(seed)
    return Detector(DetectorNet(TINY), threshold=0.5)


def _features(rng, n) -> Features:
    labels = np.arange(n) % 4
    centres = rng.normal(0, 1, (4, N_DESCRIPTORS))  # every descriptor tells the classes apart
    desc = (centres[labels] + rng.normal(0, 0.3, (n, N_DESCRIPTORS))).astype(np.float32)
    return Features(desc, rng.normal(0, 1, (n, 32)).astype(np.float32), labels.astype(np.int64))


def _shape(rng, label, n=300):
    """Clouds that differ in metric size only: a flat square of side 0.4 + 0.4 * label m."""
    side = 0.4 + 0.4 * label
    xy = rng.uniform(-side / 2, side / 2, (n, 2))
    return np.c_[xy, 3.0 + rng.normal(0, 0.0015, n)].astype(np.float32)


def test_training_is_deterministic_and_learns_a_separable_descriptor():
    f = _features(np.random.default_rng(0), 400)
    config = ClassifierTrainConfig(epochs=20, batch_size=64)
    idx = np.arange(400)
    a, b = train_shape_head(f, idx, config), train_shape_head(f, idx, config)
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y), name
    head, summary = choose_head(f, [200, 200], config)
    assert summary["chosen"] in summary["candidates"]
    assert summary["candidates"]["descriptors"]["validation"]["accuracy"] > 0.9
    assert summary["n_validation"] == 80  # the last 20 % of each dataset
    assert head.config.use_global_feature == (summary["chosen"] == "descriptors+global")
    assert len(head.members) == summary["ensemble"]["members"] == 5  # the default ensemble
    assert summary["ensemble"]["validation"]["accuracy"] > 0.9


def test_tail_split_holds_out_the_end_of_every_dataset():
    train, val = tail_split([10, 5], 0.2)
    np.testing.assert_array_equal(val, [8, 9, 14])
    np.testing.assert_array_equal(np.sort(np.r_[train, val]), np.arange(15))


def test_a_head_changes_the_class_only_and_survives_a_checkpoint(tmp_path):
    base = _tiny_detector()
    rng = np.random.default_rng(1)
    clouds = [_shape(rng, i % 4) for i in range(8)]
    head = ShapeHead(ShapeHeadConfig(widths=(8,), use_global_feature=True, global_dim=128))
    path = save_detector(tmp_path / "with-head.pt", with_head(base, head), {"note": "test"})
    loaded = detector.load(path, "cpu")
    assert torch.load(path, weights_only=True)["format_version"] == 3
    before, after = base.score_batch(clouds), loaded.score_batch(clouds)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a.point_scores, b.point_scores)
        assert a.score == b.score and a.reconstruction_score == b.reconstruction_score
        np.testing.assert_array_equal(a.pointnet_probs, b.pointnet_probs)
        np.testing.assert_array_equal(a.class_probs, a.pointnet_probs)  # no head: the PointNet
        assert b.label == int(b.class_probs.argmax()) and b.class_probs.sum() == pytest.approx(1)
        assert not np.array_equal(b.class_probs, b.pointnet_probs)


def test_a_checkpoint_without_a_head_still_loads(tmp_path):
    path = save_detector(tmp_path / "plain.pt", _tiny_detector(), {})
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = 2  # what this code wrote before the shape head
    torch.save(raw, path)
    assert load_detector(path).net.shape_head is None


def test_train_classifier_writes_a_detector_that_classifies_by_size(tmp_path):
    rng = np.random.default_rng(2)
    records = [
        CloudRecord(
            points=_shape(rng, i % 4),
            damage_mask=np.zeros(300, bool),
            label=i % 4,
            damaged=False,
            sensor_pose=np.eye(4),
        )
        for i in range(80)
    ]
    write_dataset(
        tmp_path / "data", records, generator={"name": "squares"}, seed=0, sources=["synthetic"]
    )
    config = ClassifierTrainConfig(epochs=60, batch_size=16, head=ShapeHeadConfig(widths=(16,)))
    path = train_classifier(_tiny_detector(), [tmp_path / "data"], tmp_path / "run", config)
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["candidates"][report["chosen"]]["validation"]["accuracy"] >= 0.9
    steps = ("features", "candidates", "ensemble", "refit", "total")
    assert list(report["seconds"]) == list(steps) and min(report["seconds"].values()) > 0
    assert report["seconds"]["total"] >= sum(report["seconds"][k] for k in steps[:-1]) * 0.99
    trained = detector.load(path, "cpu")
    assert trained.net.shape_head is not None
    assert trained.metadata["shape_head"]["chosen"] == report["chosen"]
    result = evaluate(trained, Dataset(tmp_path / "data"))
    assert result["classification"]["by"] == "shape head"
    assert result["classification"]["accuracy"] >= 0.9
    text = write_report(result, tmp_path / "eval").read_text()
    assert "| cube |" in text and "recall |" in text  # the per-class confusion matrix


def test_bad_head_inputs_and_settings_name_the_field():
    head = ShapeHead(ShapeHeadConfig(use_global_feature=True, global_dim=8))
    with pytest.raises(ValueError, match="descriptors must have shape"):
        head.inputs(torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"global_feature must have shape \(2, 8\)"):
        head.inputs(torch.zeros(2, N_DESCRIPTORS), None)
    with pytest.raises(ValueError, match="ShapeHeadConfig.widths"):
        ShapeHeadConfig(widths=())
    with pytest.raises(ValueError, match="ShapeHeadConfig.use_global_feature"):
        ShapeHeadConfig(use_global_feature=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="ClassifierTrainConfig.val_fraction"):
        ClassifierTrainConfig(val_fraction=1.0)
    with pytest.raises(ValueError, match="ClassifierTrainConfig.learning_rate"):
        ClassifierTrainConfig(learning_rate=0.0)
    with pytest.raises(ValueError, match="data: need at least one"):
        train_classifier(_tiny_detector(), [], "unused", ClassifierTrainConfig())


def _damage_digest(path) -> str:
    raw = torch.load(path, weights_only=True)
    digests = sorted(
        (k, v) for k, v in raw["weights_sha256"].items() if not k.startswith("shape_head.")
    )
    return hashlib.sha256("".join(f"{k}:{v};" for k, v in digests).encode()).hexdigest()


def test_the_shipped_damage_networks_are_unchanged():
    assert _damage_digest(detector.SHIPPED_MODEL) == SHIPPED_DAMAGE_WEIGHTS
    assert _damage_digest(detector.SHIPPED_FUSED_MODEL) == SHIPPED_DAMAGE_WEIGHTS  # one model
    shipped = detector.load(device="cpu")
    stripped_net = DetectorNet(replace(shipped.net.config, shape_head=None))
    state = {k: v for k, v in shipped.net.state_dict().items() if not k.startswith("shape_head.")}
    stripped_net.load_state_dict(state)
    stripped = Detector(stripped_net, shipped.threshold, shipped.thresholds, shipped.metadata)
    cloud = _shape(np.random.default_rng(3), 2, n=800)
    a, b = shipped.score(cloud), stripped.score(cloud)
    np.testing.assert_array_equal(a.point_scores, b.point_scores)
    assert a.score == b.score


def test_a_head_reads_the_descriptors_it_was_trained_on():
    from detector.shape_head import DESCRIPTORS_BEFORE_FOV_CUTS

    old = ShapeHeadConfig().to_dict()
    del old["n_descriptors"]  # a config written before the field-of-view cuts
    config = ShapeHeadConfig.from_dict(old)
    assert config.n_descriptors == DESCRIPTORS_BEFORE_FOV_CUTS and config.n_inputs == 46
    head = ShapeHead(config)
    rows = torch.arange(2 * N_DESCRIPTORS, dtype=torch.float32).reshape(2, N_DESCRIPTORS)
    torch.testing.assert_close(head.inputs(rows), rows[:, :46])
    assert ShapeHeadConfig.from_dict(ShapeHeadConfig().to_dict()).n_inputs == N_DESCRIPTORS
    with pytest.raises(ValueError, match="ShapeHeadConfig.n_descriptors must be at most"):
        ShapeHeadConfig(n_descriptors=N_DESCRIPTORS + 1)


def test_an_ensemble_averages_members_trained_from_consecutive_seeds():
    f = _features(np.random.default_rng(4), 200)
    idx = np.arange(200)
    single = ShapeHeadConfig(widths=(8,), members=1)
    config = ClassifierTrainConfig(epochs=5, batch_size=32, seed=7, head=single)
    members = [train_shape_head(f, idx, replace(config, seed=7 + j)) for j in range(3)]
    head = train_shape_head(f, idx, replace(config, head=replace(single, members=3)))
    assert head.config.members == 3 and len(head.members) == 3
    x = torch.from_numpy(f.descriptors[:16])
    with torch.inference_mode():
        expected = torch.stack([torch.softmax(m(x), dim=-1) for m in members]).mean(dim=0)
        torch.testing.assert_close(torch.softmax(head(x), dim=-1), expected)
        assert not torch.allclose(torch.softmax(members[0](x), -1), expected)  # members differ
    other = train_shape_head(_features(np.random.default_rng(5), 200), idx, config)
    with pytest.raises(ValueError, match="share their input standardisation"):
        ShapeHead.ensemble([members[0], other])
    with pytest.raises(ValueError, match="needs at least one head"):
        ShapeHead.ensemble([])


def test_a_single_mlp_head_written_before_ensembles_loads():
    head = ShapeHead(ShapeHeadConfig(widths=(8,), members=1))
    old_keys = {k.replace("members.0.", "net."): v for k, v in head.state_dict().items()}
    assert any(k.startswith("net.") for k in old_keys)
    old = ShapeHeadConfig(widths=(8,)).to_dict()
    del old["members"]  # a config written before ensembles
    loaded = ShapeHead(ShapeHeadConfig.from_dict(old))
    loaded.load_state_dict(old_keys)
    x = torch.randn(4, N_DESCRIPTORS)
    torch.testing.assert_close(loaded(x), head(x))
    with pytest.raises(ValueError, match="ShapeHeadConfig.members"):
        ShapeHeadConfig(members=0)


def test_training_flushes_subnormal_floats_and_restores_the_default():
    from detector.train_classifier import _subnormals_flushed

    tiny = torch.tensor([1e-40])  # subnormal in float32
    assert (tiny * 1.0).item() != 0.0
    with _subnormals_flushed():
        assert (tiny * 1.0).item() == 0.0
    assert (tiny * 1.0).item() != 0.0
