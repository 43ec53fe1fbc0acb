"""The golden episode: a recorded `greedy` survey of the shipped station with the shipped
detector, whose actions, rewards, finds, false alarms and detections are checked against a
stored copy (``tests/data/golden_episode.json``), so a change that alters behaviour is seen.

When a change alters the episode on purpose, rerun ``python tests/test_golden_episode.py``
to rewrite the stored copy, and say why in the same commit.
"""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np

GOLDEN = Path(__file__).parent / "data" / "golden_episode.json"
SETTINGS = {"station": "gateway-mock", "scan_budget": 12, "damage_sites": 3}
SEED = 0


def _steps(env, actions) -> list[dict]:
    rows = []
    for action in actions:
        _, reward, terminated, truncated, info = env.step(action)
        rows.append(
            {
                "action": int(action),
                "reward": round(float(reward), 6),
                "found": sorted(f["site_id"] for f in info["new_found"]),
                "false_alarms": info["false_alarms"],
                "detections": [
                    [round(float(x), 3) for x in d["center_world"]] for d in info["detections"]
                ],
                "coverage": round(info["coverage"], 6),
            }
        )
        if terminated or truncated:
            break
    return rows


def record() -> dict:
    """Run `greedy` on the shipped station and return the episode as the golden file has it."""
    import inspect_env  # noqa: F401
    from agents.policies import GreedyPolicy

    env = gym.make("InspectStation-v1", **SETTINGS)
    obs, _ = env.reset(seed=SEED)
    policy = GreedyPolicy()
    policy.reset(env, seed=SEED)
    actions = []
    for _ in range(SETTINGS["scan_budget"]):
        action = policy.act(obs)
        obs, _, terminated, truncated, info = env.step(action)
        policy.observe(obs, info)
        actions.append(int(action))
        if terminated or truncated:
            break
    replay = gym.make("InspectStation-v1", **SETTINGS)
    replay.reset(seed=SEED)
    return {"settings": SETTINGS, "seed": SEED, "steps": _steps(replay, actions)}


def test_the_golden_episode_is_unchanged():
    import inspect_env  # noqa: F401

    golden = json.loads(GOLDEN.read_text())
    env = gym.make("InspectStation-v1", **golden["settings"])
    env.reset(seed=golden["seed"])
    steps = _steps(env, [s["action"] for s in golden["steps"]])
    assert len(steps) == len(golden["steps"])
    for got, want in zip(steps, golden["steps"], strict=True):
        assert got["found"] == want["found"] and got["false_alarms"] == want["false_alarms"]
        assert got["reward"] == want["reward"] and got["coverage"] == want["coverage"]
        np.testing.assert_allclose(
            np.array(got["detections"]).reshape(-1, 3),
            np.array(want["detections"]).reshape(-1, 3),
            atol=2e-3,
        )


if __name__ == "__main__":
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(record(), indent=1) + "\n")
    print(f"written: {GOLDEN}")
