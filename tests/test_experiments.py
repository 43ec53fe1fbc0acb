"""Smoke tests of the research probes (experiments.probes): each runs end to end at toy sizes."""

import json
from dataclasses import replace

import numpy as np
import pytest

from detector.dataset import CloudRecord, write_dataset
from detector.model import PointNetConfig
from detector.patch_model import PatchAEConfig
from detector.patches import PatchConfig
from detector.scoring import Detector, DetectorNet, ModelConfig, ScoringConfig
from experiments.probes import aggregation, chunking, detector_speed, patch_ae, validation

pytestmark = pytest.mark.usefixtures("torch_one_thread")

TINY = ModelConfig(
    classifier=PointNetConfig(n_points=64, base_width=8),
    patch_ae=PatchAEConfig(widths=(32, 32), latent=8, decoder_widths=(64,), grid=6),
    scoring=ScoringConfig(n_points=64, patches=PatchConfig(n_patches=8, patch_points=16)),
)


def _records(n: int, seed: int):
    """Curved patches of skin; every other one damaged (a dent), tiers cycling 1-3."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        xy = rng.uniform(-1, 1, (200, 2))
        z = 0.1 * (xy**2).sum(1)
        mask = np.zeros(200, bool)
        if i % 2:
            mask = np.linalg.norm(xy, axis=1) < 0.3
            z[mask] -= 0.05
        points = np.column_stack([xy, z])
        yield CloudRecord(points, mask, i % 4, bool(i % 2), np.eye(4), tier=1 + (i // 2) % 3)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("probes")
    for name, seed in (("train", 0), ("test", 1)):
        write_dataset(
            root / name,
            _records(12, seed),
            generator={"name": "toy"},
            seed=seed,
            sources=["toy"],
            chunk_size=5,
        )
    return root


def test_aggregation_reports_every_rule(data):
    from detector.dataset import Dataset

    lines = aggregation.report(Detector(DetectorNet(TINY), threshold=0.5), Dataset(data / "test"))
    assert lines[0].startswith("per-point AUROC")
    rules = [line.split()[0] for line in lines[1:]]
    assert rules == ["top1", "top3", "top5", "top10", "top20", "top40", "count>0"]
    assert all("easy" in line and "hard" in line for line in lines[1:])


def test_chunking_probe_reports_every_setting(data):
    from detector.dataset import Dataset

    det = Detector(DetectorNet(TINY), threshold=0.5)
    lines = chunking.report(det, Dataset(data / "test"), [(16384, 4.0), (64, 4.0)])
    assert [line.split(":")[0] for line in lines] == ["16384 returns, 4 m", "64 returns, 4 m"]
    assert all("per-return AUROC" in line and "recall at 5 % FPR" in line for line in lines)
    assert "12 chunks" in lines[0] and "12 chunks" not in lines[1]  # 200-point clouds get cut


def test_patch_ae_probe_trains_and_scores(data, capsys):
    patch_ae.main(
        [
            str(data / "train"),
            str(data / "test"),
            "--patches",
            "8",
            "--points",
            "16",
            "--cloud-points",
            "64",
            "--grid",
            "6",
            "--latent",
            "8",
            "--steps",
            "2",
        ]
    )
    result = json.loads(capsys.readouterr().out)
    assert result["steps"] == 2 and result["height_mae_mm"] > 0
    assert 0 <= result["per_point_auroc"] <= 1 and len(result["medium"]) == 2


def test_detector_speed_prints_both_outputs(capsys):
    detector_speed.main(["--points", "64", "--batch", "2", "--repeats", "1"])
    out = capsys.readouterr().out
    assert "Chamfer score on" in out and "Chamfer score off" in out
    assert out.count("| 2 | damage only |") == 2


def test_validation_probes_run_an_episode(tmp_path, capsys):
    common = [
        "--episodes",
        "1",
        "--detector",
        "oracle",
        "--budget",
        "2",
        "--layouts",
        str(tmp_path),
    ]
    validation.main(["segments", *common])
    validation.main(["confirm", *common, "--fractions", "0.5"])
    out = capsys.readouterr().out
    assert "1 episodes of greedy" in out
    assert "greedy: recall" in out and "confirm 0.5: recall" in out


def test_resampled_scoring_combines_shifted_resamples_every_way(data):
    from detector.dataset import Dataset
    from experiments import resampled_scoring

    test = Dataset(data / "test")
    runs = resampled_scoring.all_offsets(test)  # the shipped detector
    shifted = [not np.array_equal(a, b) for a, b in zip(runs[0][0], runs[2][0], strict=True)]
    assert any(shifted), "the offsets must resample the clouds differently"
    lines = resampled_scoring.compare(test, runs)
    headers = [line for line in lines if not line.startswith("  ")]
    assert [h.split(" resample")[0] for h in headers] == ["1", "2", "4"]
    assert all(0 <= float(h.rsplit(" ", 1)[1]) <= 1 for h in headers)
    rows = [line.split("|")[0].strip() for line in lines if line.startswith("  ")]
    assert rows == 3 * [
        "top-20 of averaged logits (chunks' own points)",
        "mean of chunk scores",
        "highest chunk score",
    ]
    one = [line.split("|", 1)[1] for line in lines[1:4]]
    assert one[1] == one[2]  # one resample: its mean is its highest
    a, b = resampled_scoring.platt(test, runs)
    assert np.isfinite([a, b]).all() and a > 0  # higher logits, more damage


def test_map_calibration_replays_a_sharp_spot_with_and_without_the_peak_rule():
    from experiments import map_calibration
    from inspect_env.env.evidence import EvidenceConfig

    spot = np.array([[1.011, 0.011, 0.0]], np.float32)  # one return on the site, one cell
    data = {
        "e0_site_center": np.array([[1.0, 0.0, 0.0]]),
        "e0_site_radius": np.array([0.05]),
        "e0_scans": np.array(1),
        "e0_s0_points": spot,
        "e0_s0_component": np.array([0]),
        "e0_s0_log_odds": np.array([1.5], np.float32),  # raw: offset -2 gives 3.5 nats
    }
    config = EvidenceConfig(cell_threshold=1.0)
    replay = map_calibration.replay
    assert replay(data, 0, config, 16.0, 1.0, -2.0, False) == (1, set(), 0)
    peaked = replace(config, peak_evidence=3.4)
    assert replay(data, 0, peaked, 16.0, 1.0, -2.0, False) == (1, {0}, 0)
    assert map_calibration._peaks("off,3.4") == [None, 3.4]


def test_resample_gate_counts_what_the_gate_changed_in_the_maps_input():
    from experiments import resample_gate

    def record(log_odds):  # one episode, one scan of five returns
        return {
            "episodes": np.array(1),
            "e0_scans": np.array(1),
            "e0_s0_log_odds": np.array(log_odds, np.float32),
        }

    one = record([-3.0, -2.5, 0.5, -1.0, 0.0])  # the last return was too few to score
    many = record([1.5, -2.5, 2.0, 1.5, 0.0])  # every resample: three hot, all at the peak
    gated = record([-3.0, -2.5, 2.0, 1.5, 0.0])  # the first two returns' chunk was not rescored
    lines = resample_gate.report(one, many, {"g": gated}, -2.0, 1.0, 3.4)
    assert lines[0] == "4 scored returns, 3 hot and 3 at the peak with every resample"
    assert lines[2] == "g |  50.0% | 1 | 0 | 1 | 0"
    with pytest.raises(ValueError, match="other scans"):
        resample_gate.report(one, many, {"g": record([1.0])}, -2.0, 1.0, 3.4)


def test_segment_threshold_matches_the_one_resample_share_of_flagged_normals():
    from experiments import segment_threshold

    def scores(values, damaged, tiers):
        return {
            "score": np.array(values),
            "damaged": np.array(damaged),
            "tier": np.array(tiers),
        }

    normal = [False] * 4
    one = scores([0.1, 0.2, 0.3, 0.5, 0.6], [*normal, True], [0, 0, 0, 0, 2])
    env = scores([0.2, 0.4, 0.5, 0.7, 0.8], [*normal, True], [0, 0, 0, 0, 2])
    # one resample flags one normal of four at 0.35: the env scores' 75th percentile, "higher"
    assert segment_threshold.matched_threshold(one, env, 0.35) == 0.7
    assert segment_threshold.flag_rates(env, 0.35) == [
        "normal flagged  75.0% of 4",
        "medium recall 100.0% of 1",
    ]


def test_missed_sites_traces_every_site_and_says_what_stopped_the_missed_ones():
    from experiments import missed_sites

    traces = missed_sites.trace_sites(
        "greedy", "gateway-mock", 1, env_kwargs={"detector": "oracle", "scan_budget": 3}
    )
    assert traces and len({t.site for t in traces}) == len(traces)
    for t in traces:
        assert (t.returns > 0) == (t.first_seen > 0) == (t.scans > 0)
        assert t.best_scan <= t.returns
        if t.found:
            assert t.returns > 0 and t.stopped_by == ""
        elif t.returns == 0:
            assert t.stopped_by == "never seen"
    seen = replace(traces[0], found=False, first_seen=2, first_candidate=0)
    assert seen.stopped_by == "seen, no positive evidence"
    assert replace(seen, first_candidate=3).stopped_by == "candidate, not reported"
    lines = missed_sites.report(traces)
    assert lines[0] == f"{len(traces)} sites, {sum(t.found for t in traces)} found"
    assert lines[-4] == f"{sum(not t.found for t in traces)} missed:"


def test_shape_head_probe_scores_every_row_on_the_same_validation_segments():
    from detector.descriptors import N_DESCRIPTORS
    from detector.shape_head import ShapeHeadConfig
    from detector.train_classifier import ClassifierTrainConfig, Features
    from experiments.probes import shape_head

    rng = np.random.default_rng(5)

    def features(n):
        labels = np.arange(n) % 4
        centres = rng.normal(0, 1, (4, N_DESCRIPTORS))
        desc = (centres[labels] + rng.normal(0, 2.0, (n, N_DESCRIPTORS))).astype(np.float32)
        return Features(desc, np.zeros((n, 4), np.float32), labels.astype(np.int64))

    config = ClassifierTrainConfig(epochs=5, head=ShapeHeadConfig(widths=(8,)))
    lines = shape_head.report(
        [features(40), features(40)], [[features(80)]], [46, N_DESCRIPTORS], [0, 1], config
    )
    cells = [line.strip("| ").split(" | ") for line in lines]
    assert [(c[0], c[1], c[2]) for c in cells] == [
        ("46", "0", "64"),
        ("46", "1", "144"),
        (str(N_DESCRIPTORS), "0", "64"),
        (str(N_DESCRIPTORS), "1", "144"),
    ]
    for c in cells:
        accuracies = [float(a) for a in c[3].split(", ")]
        assert len(accuracies) == 2 and float(c[4]) == pytest.approx(np.mean(accuracies), abs=1e-4)


def test_the_pinned_planner_entry_points_pin_infogains_detector_tuned_settings():
    from agents.policies import InfoGainPolicy, make_policy

    policy = make_policy("experiments.raster_planners:infogain_relook0", travel_scale=15.0)
    assert isinstance(policy, InfoGainPolicy) and policy.name == "infogain-relook0"
    assert policy.relook_weight == 0.0 and policy.travel_scale == 15.0
    pinned = make_policy("experiments.raster_planners:infogain_relook4")
    assert pinned.name == "infogain-relook4" and pinned.settings_asked["relook_weight"] == 4.0
    near = make_policy("experiments.raster_planners:infogain_resolve45")
    assert near.name == "infogain-resolve4.5" and near.settings_asked["resolve_standoff"] == 4.5
