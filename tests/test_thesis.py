"""The thesis reproduction (experiments.thesis): Simple Objects, the thesis's models, the tables."""

import json

import numpy as np
import pytest
import torch

import experiments.thesis.simple_objects as so
from detector.dataset import LABELS, Dataset
from detector.model import PointNet
from experiments.thesis import zscore_probes
from experiments.thesis.__main__ import main
from experiments.thesis.probes import PAIRED_DAMAGE, paired_slices
from experiments.thesis.reproduce import NOTES_HEADING, ThesisConfig, reproduce
from experiments.thesis.simple_objects import (
    STYLES,
    SimpleObjectsConfig,
    generate_simple_objects,
    hidden_point_removal,
    random_slice_mask,
    simple_object_cloud,
)
from experiments.thesis.training import original_config, predict_pointnet, tuned_config
from inspect_env.shapes import signed_distance

pytestmark = pytest.mark.usefixtures("torch_one_thread")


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


def test_simple_objects_command_writes_a_dataset(tmp_path, capsys):
    out = tmp_path / "full"
    assert (
        main(
            [
                "simple-objects",
                "--style",
                "full",
                "--per-object",
                "1",
                "--points",
                "32",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert len(Dataset(out)) == 4 and "4 clouds" in capsys.readouterr().out
    assert main(["simple-objects", "--style", "nope", "--out", str(out)]) == 2


def test_thesis_models_have_the_thesis_widths():
    orig = original_config()
    assert orig.conv_widths == (64, 64, 64, 128, 1024)
    assert orig.classifier_widths == (512, 256)
    assert orig.decoder_widths == (1024, 1024)
    # Thesis Appendix C: 7,372,491 trainable, 7,378,821 with batch-norm statistics.
    tuned = PointNet(tuned_config())
    assert tuned.count_parameters() == 7_372_491
    assert tuned.count_parameters(include_bn_statistics=True) == 7_378_821
    assert tuned.reconstruction is not None
    assert tuned.reconstruction.weight.numel() + tuned.reconstruction.bias.numel() == 6_303_744


def test_reproduction_writes_every_table(tmp_path):
    config = ThesisConfig(
        train_per_object=4,
        test_per_object=4,
        damaged_per_object=3,
        classifier_points=64,
        autoencoder_points=64,
        classifier_epochs=1,
        autoencoder_epochs=1,
    )
    results = reproduce(tmp_path, config)
    assert set(results["ch4"]) == {"full", "targeted", "random", "mixed"}
    assert all(0.0 <= v <= 1.0 for v in results["ch4"].values())
    for chapter in ("ch5.1", "ch5.2", "ch6"):
        r = results[chapter]
        assert 0.0 <= r["auroc"] <= 1.0
        assert r["n_damaged"] == 12 and r["n_normal"] == 16
        # accuracy over all 28 test clouds is the count-weighted mean of the two parts
        parts = 16 * r["classification_accuracy_normal"] + 12 * r["classification_accuracy_damaged"]
        assert r["classification_accuracy"] == pytest.approx(parts / 28)
    assert results["ch6"]["parameters"] < results["ch5.2"]["parameters"]  # tuned is smaller
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["ch4"] == results["ch4"]
    text = (tmp_path / "README.md").read_text()
    assert "| mixed |" in text and "97.8%" in text and "Ch. 6 tuned" in text
    assert "classification (normal / damaged)" in text
    assert (tmp_path / "results.png").stat().st_size > 0 and "results.png" in text
    notes = f"{NOTES_HEADING}\n\nhand-written, with its own commands\n"
    (tmp_path / "README.md").write_text(text + notes)
    again = reproduce(tmp_path, config, chapter4=False)  # Ch. 5-6 only, Ch. 4 kept
    assert again["ch4"] == results["ch4"] and again["ch4_config"] == results["config"]
    assert (tmp_path / "README.md").read_text().endswith(notes)  # the notes survive a rerun


def test_damaged_and_normal_test_clouds_are_drawn_alike():
    """The Ch. 5-6 test sets differ only by the damage: same point count, same slice style,
    same coordinates (a mismatch there would be scored instead of the damage)."""
    normal = [simple_object_cloud(s, "random", np.random.default_rng(5), 256) for s in LABELS]
    damaged = [simple_object_cloud(s, "damaged", np.random.default_rng(5), 256) for s in LABELS]
    for a, b in zip(normal, damaged, strict=True):
        assert a.points.shape == b.points.shape and a.points.dtype == b.points.dtype
        assert a.source == STYLES.index("random") and b.source == STYLES.index("damaged")
        # both are partial slices of the same 2 m object in its own frame
        for cloud in (a.points, b.points):
            assert np.abs(cloud.mean(0)).max() < 1.5 and np.ptp(cloud, axis=0).min() < 2.0
    assert not any(a.damaged for a in normal) and all(b.damaged for b in damaged)


def test_damage_is_the_node_groups_outward_offset():
    """Thesis 3.2: offset = ramp(F1) x normal, so damaged points lie on or outside the object
    (raised, with pits back down to the nominal surface), never inside it."""
    for shape in LABELS:
        normal = simple_object_cloud(shape, "random", np.random.default_rng(8), 512).points
        damaged = simple_object_cloud(shape, "damaged", np.random.default_rng(8), 512).points
        size = so.SIMPLE_SIZES[shape]
        assert np.abs(signed_distance(shape, size, normal)).max() < 2e-3  # faceted mesh
        outside = signed_distance(shape, size, damaged)
        assert outside.min() > -2e-3 and outside.max() > 0.01


def test_models_see_the_thesis_coordinates():
    """The thesis feeds clouds in the objects' frame: no per-cloud scaling unless asked."""
    torch.manual_seed(0)
    model = PointNet(tuned_config(n_points=32)).eval()
    cloud = simple_object_cloud("cube", "random", np.random.default_rng(6), 64).points
    _, raw = predict_pointnet(model, [cloud, cloud * 2])
    _, scaled = predict_pointnet(model, [cloud, cloud * 2], normalize=True)
    assert not np.isclose(raw[0], raw[1])
    assert np.isclose(scaled[0], scaled[1], rtol=1e-4)
    assert not ThesisConfig().normalize


def test_paired_slices_differ_only_by_the_displacement():
    """Every displacement places the same samples: the inward pits lie inside the object, the
    raised surface outside with pits back to nominal, the inflated surface outside everywhere;
    and the pair is the same whichever displacement is read."""
    shape, size = "cube", so.SIMPLE_SIZES["cube"]
    nominal, moved = paired_slices(shape, np.random.default_rng(3), 256)
    assert set(moved) == set(PAIRED_DAMAGE)
    assert np.abs(signed_distance(shape, size, nominal)).max() < 2e-3
    inward = signed_distance(shape, size, moved["inward"])
    raised = signed_distance(shape, size, moved["raised"])
    inflated = signed_distance(shape, size, moved["inflated"])
    assert inward.max() < 2e-3 and inward.min() < -0.01
    assert raised.min() > -2e-3 and raised.max() > 0.01
    assert inflated.min() > 0.01 and np.all(inflated >= raised - 2e-3)
    again, moved_again = paired_slices(shape, np.random.default_rng(3), 256)
    assert np.array_equal(again, nominal) and np.array_equal(moved_again["raised"], moved["raised"])


def test_zscore_probes_print_every_set(capsys):
    assert zscore_probes.main(["--per-object", "2", "--test-per-object", "1", "--epochs", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")][2:]
    names = [row.split(" | ")[0][2:] for row in rows]
    assert names == [
        "normal",
        "damaged",
        "paired-nominal",
        "paired-inward",
        "paired-raised",
        "paired-inflated",
        "paired-raised-rescaled",
        *(f"normal-x{s}" for s in zscore_probes.SCALES),
    ]
    for row in rows:
        auroc = row.split(" | ")[2]
        assert auroc == "-" or 0.0 <= float(auroc) <= 1.0


def test_rescaled_raised_clouds_keep_the_nominal_size():
    sets = zscore_probes.probe_sets(1, so.THESIS_DAMAGE_DEPTH_FRACTION)
    nominal, rescaled = sets["paired-nominal"][0], sets["paired-raised-rescaled"][0]
    for a, b in zip(nominal, rescaled, strict=True):
        assert zscore_probes.rms_radius(b) == pytest.approx(zscore_probes.rms_radius(a), rel=1e-5)
    assert sets["paired-raised-rescaled"][1] == "paired-nominal" and sets["damaged"][1] == "normal"
