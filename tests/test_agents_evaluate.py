"""The comparison: same seeds for every policy, a reproducible table, files written."""

import json

import numpy as np
import pytest

from agents.episode import EpisodeRecord, StepRecord
from agents.evaluate import HELD_OUT_STATIONS, episode_plan, evaluate, table, write_results
from agents.metrics import episode_metrics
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
    assert "| greedy |" in (tmp_path / "comparison.md").read_text()


def test_held_out_plan_never_touches_training_seeds():
    plan = episode_plan("held-out", 25, seed=2)
    assert all(s >= HELD_OUT_SEED for s, _ in plan)
    assert {layout for _, layout in plan} == set(range(HELD_OUT_STATIONS))
    with pytest.raises(ValueError, match="episodes"):
        episode_plan("held-out", 0)


def _step(scan, found, coverage):
    return StepRecord(
        scan,
        0,
        0,
        [0.0] * 7,
        {},
        0.0,
        {},
        coverage,
        found,
        0,
        [],
        [],
        [],
        1.0,
        2.0,
        False,
        "running",
    )


def test_metrics_of_a_known_episode():
    steps = [_step(1, 0, 0.1), _step(2, 1, 0.2), _step(3, 2, 0.3)]
    record = EpisodeRecord("x", 0, "s", ("a",), total_sites=2, budget=4, steps=steps)
    m = episode_metrics(record, damaged_components=set())
    assert m.recall == 1.0 and m.scans_to_all == 3.0
    assert m.auc_found == pytest.approx(np.mean([0, 0.5, 1, 1]))  # held after the episode ends
    assert m.auc_coverage == pytest.approx(np.mean([0.1, 0.2, 0.3, 0.3]))
    assert m.arm_travel == 3.0 and m.motion_time == 6.0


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
