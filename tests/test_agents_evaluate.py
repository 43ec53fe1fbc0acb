"""The comparison: same seeds for every policy, a reproducible table, files written."""

import json

import numpy as np
import pytest

from agents.episode import EpisodeRecord, StepRecord
from agents.evaluate import HELD_OUT_STATIONS, episode_plan, evaluate, table, write_results
from agents.metrics import detection_curves, episode_metrics
from agents.pool import HELD_OUT_SEED

ENV = {"detector": "nominal", "scan_budget": 3}


def test_table_is_reproducible_under_a_seed(tmp_path):
    a = evaluate(
        ["random", "greedy"],
        episodes=3,
        stations="gateway-mock",
        seed=1,
        env_kwargs=ENV,
        show_progress=False,
    )
    b = evaluate(
        ["random"], episodes=3, stations="gateway-mock", seed=1, env_kwargs=ENV, show_progress=False
    )
    assert table(a[:1]) == table(b)
    assert a[0].seeds == a[1].seeds == [3, 4, 5]
    files = write_results(a, tmp_path, {"description": "test"})
    assert all(f.stat().st_size > 0 for f in files)
    data = json.loads((tmp_path / "comparison.json").read_text())
    assert set(data["policies"]) == {"random", "greedy"}
    md = (tmp_path / "comparison.md").read_text()
    assert "| greedy |" in md
    means = md.split("Means over episodes")[1]
    row = next(line for line in means.splitlines() if line.startswith("| greedy |"))
    auc_coverage = np.mean([m.auc_coverage for m in a[1].metrics])
    assert row.split(" | ")[6] == f"{auc_coverage:.2f}"  # the AUC coverage column


def test_validation_plan_is_its_own_pool():
    held, val = episode_plan("held-out", 8), episode_plan("validation", 8)
    assert {layout for _, layout in val} == {0, 1, 2, 3}
    assert not {s for s, _ in held} & {s for s, _ in val}


def test_wide_validation_pool_extends_validation_and_avoids_held_out():
    held = episode_plan("held-out", 40)
    val, wide = episode_plan("validation", 4), episode_plan("validation-wide", 40)
    assert {layout for _, layout in wide} == set(range(20))
    assert wide[:4] == val  # the same first episodes on the same four layouts
    assert not {s for s, _ in held} & {s for s, _ in wide}


def test_no_policies_is_refused_with_the_known_names():
    with pytest.raises(ValueError, match="policies is empty.*infogain"):
        evaluate([], episodes=1, stations="gateway-mock", env_kwargs=ENV, show_progress=False)


def test_held_out_plan_never_touches_training_seeds():
    plan = episode_plan("held-out", 25, seed=2)
    assert all(s >= HELD_OUT_SEED for s, _ in plan)
    assert {layout for _, layout in plan} == set(range(HELD_OUT_STATIONS))
    with pytest.raises(ValueError, match="episodes"):
        episode_plan("held-out", 0)


def _step(scan, found, coverage, detections=(), segment_found=0):
    return StepRecord(
        scan=scan,
        action=0,
        viewpoint=0,
        qpos=[0.0] * 7,
        sensor_pose={},
        reward=0.0,
        reward_components={},
        coverage=coverage,
        found_sites=found,
        false_alarms=0,
        segments=[],
        new_found=[],
        new_false_alarms=[],
        detections=list(detections),
        by_rule={"segment": {"found_sites": segment_found, "false_alarms": 1}},
        joint_travel=1.0,
        motion_time=2.0,
        collided=False,
        status="running",
    )


def test_metrics_of_a_known_episode():
    steps = [_step(1, 0, 0.1), _step(2, 1, 0.2), _step(3, 2, 0.3, segment_found=1)]
    record = EpisodeRecord("x", 0, "s", ("a",), total_sites=2, budget=4, steps=steps)
    m = episode_metrics(record, damaged_components=set())
    assert m.recall == 1.0 and m.scans_to_all == 3.0
    assert m.recall_segment == 0.5 and m.false_alarms_segment == 1
    assert m.auc_found == pytest.approx(np.mean([0, 0.5, 1, 1]))  # held after the episode ends
    assert m.auc_coverage == pytest.approx(np.mean([0.1, 0.2, 0.3, 0.3]))
    assert m.arm_travel == 3.0 and m.motion_time == 6.0


def test_detection_figures_of_a_known_episode():
    def det(x, evidence):
        return {"center_world": [x, 0.0, 0.0], "evidence": evidence}

    # sites at x = 0 and x = 10 (radius 0.1, tolerance 0.05); detections: a strong one 3 cm off
    # site 0, a duplicate of site 0, a false alarm, and a weak one 14 cm off site 1
    detections = [det(0.03, 9.0), det(-0.02, 2.0), det(5.0, 5.0), det(10.14, 1.0)]
    record = EpisodeRecord(
        "x", 0, "s", ("a",), total_sites=2, budget=1,
        steps=[_step(1, 2, 0.5, detections)],
        site_centers=((0.0, 0.0, 0.0), (10.0, 0.0, 0.0)), site_radii=(0.1, 0.1),
    )  # fmt: skip
    m = episode_metrics(record, damaged_components=set())
    assert m.precision == pytest.approx(3 / 4)
    # ranked 9 (TP), 5 (FP), 2 (duplicate: FP), 1 (TP): precision 1 at recall 0.5, 0.5 at 1
    assert m.average_precision == pytest.approx((1.0 + 0.5) / 2)
    assert m.localisation_error == pytest.approx(np.median([0.02, 0.14]))
    curves = detection_curves(record)  # by scan: before any scan, then after scan 1
    np.testing.assert_allclose(curves["average_precision"], [0.0, 0.75])
    assert np.isnan(curves["precision"][0]) and curves["precision"][1] == pytest.approx(0.75)


def test_cli_passes_env_options_and_records_them(tmp_path, capsys):
    from agents.__main__ import main

    out = tmp_path / "cmp"
    env = '{"lidar": {"rows": 16, "cols": 16}, "n_viewpoints": 12}'
    argv = ["evaluate", "--policies", "random", "--episodes", "1", "--stations", "gateway-mock"]
    argv += ["--detector", "oracle", "--budget", "2", "--out", str(out), "--env", env]
    assert main(argv) == 0
    meta = json.loads((out / "comparison.json").read_text())["meta"]
    assert meta["args"]["env"] == {"lidar": {"rows": 16, "cols": 16}, "n_viewpoints": 12}
    assert "--budget 2" in meta["description"] and "--env" in meta["description"]
    with pytest.raises(SystemExit):
        main(["evaluate", "--env", "[1]"])
    assert "--env must be a JSON object" in capsys.readouterr().err
    bad = ["evaluate", "--policies", "random", "--stations", "gateway-mock"]
    bad += ["--env", '{"lidar": 3}']
    assert main(bad) == 2
    assert "lidar" in capsys.readouterr().err


def test_cli_compares_finding_rules_on_the_same_episodes(tmp_path, capsys):
    from agents.__main__ import main

    out = tmp_path / "rules"
    argv = ["evaluate", "--policies", "greedy", "--episodes", "1", "--stations", "gateway-mock"]
    argv += ["--detector", "oracle", "--budget", "3", "--out", str(out), "--finding"]
    env = ["--env", '{"lidar": {"rows": 32, "cols": 32}, "n_viewpoints": 12}']
    assert main([*argv, "map,segment", *env]) == 0
    data = json.loads((out / "comparison.json").read_text())
    assert set(data["policies"]) == {"greedy (map)", "greedy (segment)"}
    assert (
        data["policies"]["greedy (map)"]["seeds"] == data["policies"]["greedy (segment)"]["seeds"]
    )
    assert "--finding map,segment" in data["meta"]["description"]
    assert main([*argv, "vote", *env]) == 2
    assert "allowed: map, segment" in capsys.readouterr().err
