"""Parts of the viewpoint search (inspect_env.env.viewpoint_search) against plain versions."""

import numpy as np

from inspect_env.env.viewpoint_search import _round_robin, _spread


def _round_robin_by_hand(capacity, room):
    grant = [0] * len(capacity)
    while room > 0:
        before = room
        for n, cap in enumerate(capacity):
            if room > 0 and grant[n] < cap:
                grant[n] += 1
                room -= 1
        if room == before:
            break
    return grant


def test_round_robin_hands_out_as_one_at_a_time_in_turn():
    rng = np.random.default_rng(0)
    for _ in range(3000):
        capacity = rng.integers(-5, 80, rng.integers(0, 12)).tolist()
        room = int(rng.integers(-3, 600))
        assert _round_robin(capacity, room) == _round_robin_by_hand(capacity, room)


def test_spread_is_farthest_point_order():
    points = np.random.default_rng(1).normal(size=(500, 3))
    chosen, dist, current = [], np.full(len(points), np.inf), 0
    for _ in range(40):
        chosen.append(current)
        dist = np.minimum(dist, np.linalg.norm(points - points[current], axis=1))
        current = int(np.argmax(dist))
    assert _spread(points, 40).tolist() == chosen
    assert len(_spread(points[:7], 40)) == 7
