"""Every command line takes its defaults from the config dataclass it fills: run with no
options, each command hands its library function exactly the dataclass's defaults."""

from types import SimpleNamespace

import numpy as np
import pytest

import agents.__main__ as agents_cli
import detector.__main__ as detector_cli
import inspect_env.__main__ as env_cli
from agents.rl_config import TrainConfig as RLTrainConfig
from agents.survey import SurveyConfig
from detector.scoring import ModelConfig
from detector.train import TrainConfig
from inspect_env.captures import CaptureConfig
from inspect_env.env.config import InspectStationConfig
from inspect_env.lidar import LidarConfig


@pytest.fixture
def calls(monkeypatch):
    """Replace a library function by a recorder: ``calls.patch(module, name, returns)``."""
    seen: dict[str, tuple] = {}

    def patch(module, name, returns=None):
        def record(*args, **kwargs):
            seen[name] = (args, kwargs)
            return returns

        monkeypatch.setattr(module, name, record)

    return SimpleNamespace(patch=patch, seen=seen)


def test_survey_defaults_are_survey_config(calls):
    import agents.survey

    calls.patch(agents.survey, "survey", {"summary": {}})
    assert agents_cli.main(["survey"]) == 0
    (config,), _ = calls.seen["survey"]
    assert config == SurveyConfig()


def test_evaluate_defaults_are_the_env_config(calls):
    import agents.evaluate

    calls.patch(agents.evaluate, "evaluate_rules", {})
    calls.patch(agents.evaluate, "table", "")
    calls.patch(agents.evaluate, "write_results")
    assert agents_cli.main(["evaluate"]) == 0
    args, _ = calls.seen["evaluate_rules"]
    env = InspectStationConfig(detector="oracle")
    assert args[-1] == {
        "detector": InspectStationConfig.detector,
        "damage_tier": env.damage_tier,
        "damage_sites": env.damage_sites,
        "scan_budget": env.scan_budget,
    }


def test_site_returns_defaults_are_the_env_config(calls):
    import agents.site_returns

    calls.patch(agents.site_returns, "site_returns", np.zeros(0, int))
    calls.patch(agents.site_returns, "report", [])
    assert agents_cli.main(["site-returns"]) == 0
    (_, _, viewpoints, standoffs, raster), _ = calls.seen["site_returns"]
    env = InspectStationConfig(detector="oracle")
    assert (viewpoints, standoffs) == (env.n_viewpoints, env.viewpoint_standoffs)
    assert raster == LidarConfig().rows


def test_rl_train_defaults_are_its_train_config(calls):
    import agents.rl

    calls.patch(agents.rl, "train", "model.zip")
    assert agents_cli.main(["train"]) == 0
    (config,), _ = calls.seen["train"]
    assert config == RLTrainConfig()


class _EmptyDataset:
    damaged = np.zeros(0, bool)

    def __len__(self) -> int:
        return 0


def test_capture_and_record_defaults_are_their_configs(calls):
    import inspect_env.captures
    import inspect_env.env.replay

    calls.patch(inspect_env.captures, "capture", _EmptyDataset())
    calls.patch(inspect_env.env.replay, "record_random_episode", "episode.npz")
    assert env_cli.main(["record"]) == 0
    (_, _, _, station, action_mode, budget), _ = calls.seen["record_random_episode"]
    env = InspectStationConfig(detector="oracle")
    assert (station, action_mode, budget) == (env.station, env.action_mode, env.scan_budget)
    assert env_cli.main(["capture", "--out", "unused"]) == 0
    (_, config), _ = calls.seen["capture"]
    assert config == CaptureConfig()


def test_detector_train_defaults_are_the_shipped_model_and_train_config(calls):
    import detector.train

    calls.patch(detector.train, "train", "best.pt")
    assert detector_cli.main(["train", "--data", "d", "--out", "o"]) == 0
    (_, _, model, config), _ = calls.seen["train"]
    assert model == ModelConfig()
    assert config == TrainConfig()
