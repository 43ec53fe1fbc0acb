"""Arm motion between configurations: joint speeds, travel time and collision-checked paths.

Moves are straight lines in joint space with all joints starting and stopping together, so a
move takes ``max_j |dq_j| / speed_j`` seconds at the joint speeds :data:`JOINT_SPEEDS`. A path
is collision-free when every configuration sampled along it clears the station and the arm
(``Station.kinematics.in_collision``); samples are spaced so that no point of the arm moves
more than :data:`PATH_RESOLUTION` metres between two checks.
"""

from __future__ import annotations

import math

import numpy as np

from inspect_env.station import Station

JOINT_SPEEDS = np.array([0.1, 0.1, 0.1, 0.1, 0.2, 0.2, 0.2])
"""Joint speeds, rad/s, in :data:`~inspect_env.kinematics.ARM_JOINTS` order: the shoulder
(roll, yaw, pitch) and elbow drive the 3.6 m booms at 0.1 rad/s (5.7 deg/s), the wrist
(pitch, yaw, roll) turns at 0.2 rad/s."""

LEVER_ARMS = np.array([8.6, 8.3, 8.0, 4.4, 0.8, 0.55, 0.3])
"""Distance from each joint to the LiDAR along the chain (``assets/arm/README.md``), metres: a
bound on how far a joint's rotation moves any point of the arm beyond it, per radian."""

PATH_RESOLUTION = 0.2
"""Largest motion of any point of the arm between two collision checks on a path, metres.

An arm capsule (0.11 m radius) is flagged within the 0.05 m clearance, so it is caught over
0.32 m of travel across even a thin (0.08 m) solar panel: 0.2 m spacing cannot step over it."""


_CHUNK = 32  # path samples checked per batch
_STRIDE = 8  # samples are checked coarse to fine, this many apart first


def travel_time(q_from: np.ndarray, q_to: np.ndarray) -> float:
    """Seconds to move straight in joint space from ``q_from`` to ``q_to`` (7,)."""
    return float(np.max(np.abs(np.asarray(q_to) - np.asarray(q_from)) / JOINT_SPEEDS))


def travel_times(
    q_from: np.ndarray, q_to: np.ndarray, speeds: np.ndarray = JOINT_SPEEDS
) -> np.ndarray:
    """(K,) seconds to move straight in joint space from ``q_from`` (7,) to each row of
    ``q_to`` (K, 7) at joint ``speeds`` (7,) rad/s: as long as the slowest joint."""
    dq = np.abs(np.asarray(q_to, dtype=np.float64) - np.asarray(q_from, dtype=np.float64))
    return np.max(dq.reshape(-1, len(speeds)) / np.asarray(speeds, dtype=np.float64), axis=1)


def _legs(waypoints: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    return list(zip(waypoints[:-1], waypoints[1:], strict=True))


def path_time(waypoints: list[np.ndarray]) -> float:
    """Seconds to follow joint-space ``waypoints`` (a list of (7,) arrays) in turn."""
    return float(sum(travel_time(a, b) for a, b in _legs(waypoints)))


def path_travel(waypoints: list[np.ndarray]) -> float:
    """Total joint travel along ``waypoints``, radians (sum of ``|dq|`` over joints)."""
    return float(sum(np.abs(b - a).sum() for a, b in _legs(waypoints)))


def segment_is_free(station: Station, q_from: np.ndarray, q_to: np.ndarray) -> bool:
    """Whether the straight joint-space move ``q_from`` -> ``q_to`` never collides.

    The end point is checked too; the start is assumed free (the arm is there now).
    """
    q_from = np.asarray(q_from, float)
    dq = np.asarray(q_to, float) - q_from
    n = max(1, math.ceil(float(np.abs(dq) @ LEVER_ARMS) / PATH_RESOLUTION))
    # every _STRIDE-th sample first: a colliding move is usually caught in its first chunk
    order = np.concatenate([np.arange(s, n + 1, _STRIDE) for s in range(1, _STRIDE + 1)])
    samples = q_from + (order / n)[:, None] * dq
    for chunk in range(0, n, _CHUNK):
        if station.kinematics.in_collision_many(samples[chunk : chunk + _CHUNK]).any():
            return False
    return True


def interpolate(waypoints: list[np.ndarray], n_frames: int) -> np.ndarray:
    """(n_frames, 7) configurations evenly spaced in time along ``waypoints`` (for replays)."""
    times = np.cumsum([0.0] + [travel_time(a, b) for a, b in _legs(waypoints)])
    if times[-1] <= 0:
        return np.repeat(np.asarray(waypoints[-1])[None], n_frames, 0)
    out = np.empty((n_frames, 7))
    for i, t in enumerate(np.linspace(0.0, times[-1], n_frames)):
        k = min(int(np.searchsorted(times, t, side="right")) - 1, len(waypoints) - 2)
        span = times[k + 1] - times[k]
        s = 0.0 if span <= 0 else (t - times[k]) / span
        out[i] = waypoints[k] + s * (waypoints[k + 1] - waypoints[k])
    return out
