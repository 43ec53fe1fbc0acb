"""Tune a planner's settings on the validation stations (never the held-out ones).

Runs each setting of a scripted planner on the same validation episodes (procedural seeds
2,000,000-2,000,003, see ``agents evaluate --stations validation``; ``--stations
validation-wide``: seeds 2,000,000-2,000,019) and prints the mean of the comparison's
metrics, one row per setting::

    python experiments/planner_tuning.py --policy infogain --episodes 24 \\
        --grid '{"relook_weight": [0.5, 1, 2], "lookahead": [1, 2]}'

The settings are the planner's constructor arguments; every combination of the grid runs.
"""

from __future__ import annotations

import argparse
import itertools
import json
from typing import Any

from agents.evaluate import STATION_POOLS, episode_plan, make_eval_env, run_scored_episode
from agents.policies import SCRIPTED
from agents.stats import finite_mean

COLUMNS = (
    "recall",
    "findable_recall",
    "recall_at_10",
    "false_alarms",
    "precision",
    "coverage",
    "arm_travel",
)

VALIDATION_POOLS = tuple(name for name in STATION_POOLS if name != "held-out")
"""The station pools settings may be tuned on (every named pool but ``held-out``)."""


def run(
    policy: str,
    grid: dict,
    episodes: int,
    seed: int,
    env_kwargs: dict,
    stations: str = "validation",
) -> list[dict]:
    """Mean metrics of every setting in ``grid`` over the same validation episodes."""
    env = make_eval_env(stations, env_kwargs)
    plan = episode_plan(stations, episodes, seed)
    names = sorted(grid)
    rows = []
    for values in itertools.product(*(grid[n] for n in names)):
        setting = dict(zip(names, values, strict=True))
        planner = SCRIPTED[policy](**setting)
        metrics = [run_scored_episode(env, planner, *episode)[1] for episode in plan]
        row: dict[str, Any] = {"setting": setting}
        for column in COLUMNS:
            row[column] = finite_mean([getattr(m, column) for m in metrics])
        rows.append(row)
        print(json.dumps(row), flush=True)
    env.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="infogain", choices=sorted(SCRIPTED))
    parser.add_argument("--grid", default="{}", help="JSON: argument -> list of values")
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env", default="{}", help="more InspectStation-v1 options, JSON")
    parser.add_argument("--stations", default="validation", choices=VALIDATION_POOLS)
    args = parser.parse_args()
    grid, env = json.loads(args.grid), json.loads(args.env)
    run(args.policy, grid, args.episodes, args.seed, env, args.stations)


if __name__ == "__main__":
    main()
