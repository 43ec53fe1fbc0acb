"""The env's observation pieces (inspect_env.env.observation): fixed sizes, masks, clipping."""

import numpy as np

from inspect_env.env.config import InspectStationConfig
from inspect_env.env.observation import (
    CANDIDATE_FIELDS,
    observation_space,
    point_observation,
)


class _Scan:
    def __init__(self, points_sensor):
        self.points_sensor = np.asarray(points_sensor, dtype=np.float32)

    def __len__(self):
        return len(self.points_sensor)


def test_point_observation_thins_evenly_masks_and_clips():
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    obs, mask = point_observation(_Scan(points), size=4, max_range=20.0)
    assert obs.shape == (4, 3) and mask.tolist() == [1, 1, 1, 1]
    assert obs[0].tolist() == [0, 1, 2] and obs[-1].tolist() == [20, 20, 20]  # row 9, clipped
    short, short_mask = point_observation(_Scan(points[:2]), size=4, max_range=100.0)
    assert short_mask.tolist() == [1, 1, 0, 0] and not short[2:].any()
    empty, empty_mask = point_observation(None, size=4, max_range=1.0)
    assert not empty.any() and not empty_mask.any()


def test_the_space_has_the_mode_entries_only():
    lower, upper = -np.ones(7), np.ones(7)
    state = observation_space(InspectStationConfig(detector="oracle"), lower, upper)
    assert "points" not in state.spaces and "candidates" not in state.spaces
    cfg = InspectStationConfig(detector="oracle", obs_mode="map")
    table = observation_space(cfg, lower, upper)["candidates"]
    assert table.shape == (cfg.evidence.candidates, len(CANDIDATE_FIELDS))
