"""Planner tuning runs every setting of a grid on the same validation episodes."""

import pytest

from experiments.planner_tuning import COLUMNS, VALIDATION_POOLS, main, run

ENV = {"detector": "oracle", "scan_budget": 2}


def test_every_setting_runs_on_the_same_episodes(capsys):
    rows = run("greedy", {"travel_scale": [15.0, 15.0]}, 1, 0, ENV, stations="validation-wide")
    assert [r["setting"] for r in rows] == [{"travel_scale": 15.0}] * 2
    assert set(COLUMNS) <= set(rows[0])
    assert rows[0] == rows[1]  # same setting, same episodes: same metrics
    assert capsys.readouterr().out.count("travel_scale") == 2  # a line per setting


def test_held_out_stations_are_not_a_tuning_choice(monkeypatch):
    assert "held-out" not in VALIDATION_POOLS
    monkeypatch.setattr("sys.argv", ["planner_tuning", "--stations", "held-out"])
    with pytest.raises(SystemExit):
        main()
