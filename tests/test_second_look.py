"""The second look: a cluster is reported only once its fused cloud's score agrees."""

import dataclasses

import numpy as np
import pytest
import torch

import detector
from detector.checkpoint import save_detector
from detector.scoring import Detector, DetectorNet
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.environment import InspectStationEnv
from tests.test_detector import TINY

pytestmark = pytest.mark.usefixtures("torch_one_thread")

ENV = {
    "detector": "oracle",
    "n_viewpoints": 24,
    "lidar": {"rows": 48, "cols": 48},
    "damage_sites": 2,
    "damage_tier": "easy",
}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("second-look") / "tiny.pt"
    return save_detector(path, Detector(DetectorNet(TINY), threshold=0.5), {})


def _detections(**overrides):
    env = InspectStationEnv(**ENV, **overrides)
    env.reset(seed=0)
    reported = []
    for k in range(8):
        terminated = env.step(k)[2]
        reported.append([d["id"] for d in env.detections])
        if terminated:
            break
    return env, reported


def test_a_second_look_that_always_agrees_reports_what_the_map_does(checkpoint):
    _, plain = _detections()
    env, looked = _detections(second_look=str(checkpoint), second_look_threshold=1e-6)
    assert any(plain) and looked == plain
    assert env.evidence_map.verifier.looks == len({i for ids in plain for i in ids})


def test_a_second_look_that_never_agrees_holds_every_cluster_back(checkpoint):
    env, looked = _detections(second_look=str(checkpoint), second_look_threshold=1 - 1e-9)
    assert not any(looked)
    candidates = env.evidence_map.candidates(4)
    assert candidates and all(c.id == -1 for c in candidates)  # still candidates
    verifier, looks = env.evidence_map.verifier, env.evidence_map.verifier.looks
    held = dataclasses.replace(candidates[0], id=0)
    assert not verifier(held) and verifier.looks in (looks, looks + 1)
    looks = verifier.looks
    assert not verifier(held) and verifier.looks == looks  # the same cloud: not scored again


def test_the_second_look_scores_the_fused_cloud_as_rescore_does(checkpoint):
    env, _ = _detections(second_look=str(checkpoint), second_look_threshold=0.5)
    model = env.evidence_map.verifier.model
    (candidate, *_) = env.evidence_map.candidates(1)
    center, component = candidate.center_world, candidate.component_id
    score = env.rescore(center, component, 0.3, model).score
    expected = detector.load(checkpoint, "cpu")
    assert score == pytest.approx(env.rescore(center, component, 0.3, expected).score)


def test_the_shipped_fused_model_loads_and_scores():
    model = detector.load(detector.SHIPPED_FUSED_MODEL, "cpu")
    rng = np.random.default_rng(0)
    cloud = np.c_[rng.uniform(-0.3, 0.3, (400, 2)), np.full(400, 2.0)].astype(np.float32)
    (score,) = model.score_batch([cloud], classify=False)
    assert 0.0 <= score.score <= 1.0 and score.point_scores.shape == (400,)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("second_look", "nope.pt"),
        ("second_look", "oracle"),
        ("second_look_threshold", 1.0),
        ("second_look_threshold", float("nan")),
        ("second_look_radius", 0.0),
    ],
)
def test_bad_second_look_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        InspectStationConfig(**{field: value})
