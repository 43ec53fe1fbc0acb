"""Scripted baselines: random, sweep, greedy next-best-view and confirm."""

from __future__ import annotations

import numpy as np

from agents.policies.base import Geometry, Observation, segment_flagged
from agents.policies.planner import ViewpointPlanner, detector_threshold


class RandomPolicy(ViewpointPlanner):
    """Uniformly random viewpoints, without repeating one until all have been used."""

    name = "random"

    def choose(self, obs: Observation, visited: np.ndarray) -> int:
        free = np.flatnonzero(~visited)
        pool = free if len(free) else np.arange(len(visited))
        return int(self.rng.choice(pool))


class SweepPolicy(ViewpointPlanner):
    """A fixed ordering of the library: component by component, nearest stand-off first.

    Within a component the viewpoints are taken in library order after sorting by stand-off,
    so each component is first seen from close up; no geometry beyond the library is used.
    """

    name = "sweep"

    def choose(self, obs: Observation, visited: np.ndarray) -> int:
        g = self._geom
        order = np.lexsort((np.arange(g.n_viewpoints), g.standoff, g.component))
        for k in order:
            if not visited[k]:
                return int(k)
        return int(order[0])


class GreedyPolicy(ViewpointPlanner):
    """Next-best-view: the largest expected gain in surface *resolution*, discounted by travel.

    A LiDAR's returns per square metre fall with the square of the range, and a damage site
    is only found with enough returns on it, so seeing a surface from far away is worth less
    than seeing it from close up. Viewpoint ``k`` resolves what it sees to the quality
    ``w_k = min(1, (resolve_standoff / standoff_k) ** power)``; each surface sample keeps the
    best quality of the viewpoints visited so far, ``q_s``. The utility of ``k`` is

        ``sum_s visibility[k, s] * max(0, w_k - q_s) * exp(-t_k / travel_scale)``

    with ``t_k`` the joint-space travel time from the arm's pose (seconds). Visibility comes
    from the layout alone (the undamaged station). The defaults were chosen on the validation
    stations (procedural seeds 2,000,000-2,000,003, oracle detector), never on the held-out
    ones: a short travel scale keeps consecutive views near each other, and counting views up
    to 3.5 m as fully resolving beat 2 m (too few close views fit in 20 scans) and 5 m.

    Parameters
    ----------
    travel_scale
        Seconds of travel that cost a factor ``e`` in utility (larger: travel matters less).
    resolve_standoff
        Stand-off (m) at and below which a view resolves a surface fully.
    power
        How fast resolution falls with stand-off (2: returns per square metre).
    """

    name = "greedy"

    def __init__(
        self, travel_scale: float = 15.0, resolve_standoff: float = 3.5, power: float = 2.0
    ) -> None:
        super().__init__()
        for field, value in (
            ("travel_scale", travel_scale),
            ("resolve_standoff", resolve_standoff),
            ("power", power),
        ):
            if not value > 0:
                raise ValueError(f"{field} must be > 0, got {value}")
        self.travel_scale = travel_scale
        self.resolve_standoff = resolve_standoff
        self.power = power

    def quality(self) -> np.ndarray:
        """(K,) resolution each viewpoint gives the surface it sees, in (0, 1]."""
        g = self._geom
        return np.minimum(1.0, (self.resolve_standoff / g.standoff) ** self.power)

    def resolved(self, visited: np.ndarray) -> np.ndarray:
        """(S,) best resolution of every surface sample over the visited viewpoints."""
        g = self._geom
        use = visited & g.valid
        if not use.any():
            return np.zeros(g.visibility.shape[1])
        return (g.visibility[use] * self.quality()[use, None]).max(axis=0)

    def utility(self, obs: Observation, visited: np.ndarray) -> np.ndarray:
        """(K,) utility of every viewpoint; visited ones get -inf."""
        g = self._geom
        w = self.quality()
        q = self.resolved(visited)
        gain = (g.visibility * np.maximum(0.0, w[:, None] - q[None, :])).sum(axis=1)
        travel = g.travel_time(np.asarray(obs["qpos"], dtype=float))
        utility = gain * np.exp(-travel / self.travel_scale)
        utility[visited] = -np.inf
        return utility

    def choose(self, obs: Observation, visited: np.ndarray) -> int:
        utility = self.utility(obs, visited)
        if not np.isfinite(utility).any():
            return int(np.argmin(self._geom.travel_time(np.asarray(obs["qpos"], float))))
        return int(np.argmax(utility))


class ConfirmPolicy(GreedyPolicy):
    """Greedy, plus closer re-scans of components whose detector score is suspicious.

    After every scan, a component is *suspicious* when the detector flagged its segment, or
    the segment's score reached ``suspect_fraction`` of the detector's threshold. Before
    moving on, the policy re-scans it from the unvisited viewpoint that sees most of the
    component's surface the suspicious view saw, at a stand-off no larger than that view's
    (closer first). The re-scan *confirms* the component (flagged again) or *dismisses* it.
    :meth:`reported` lists the components the policy reports as damaged. It reads only the
    detector's per-segment scores and flags of each scan (``info["segments"]``).

    Parameters
    ----------
    travel_scale, resolve_standoff, power
        As for :class:`GreedyPolicy`.
    suspect_fraction
        Fraction of the detector's threshold at which an unflagged score is suspicious.
    """

    name = "confirm"

    NONE, SUSPECT, CONFIRMED, DISMISSED = 0, 1, 2, 3

    def __init__(
        self,
        travel_scale: float = 15.0,
        resolve_standoff: float = 3.5,
        power: float = 2.0,
        suspect_fraction: float = 0.6,
    ) -> None:
        super().__init__(travel_scale, resolve_standoff, power)
        if not 0.0 < suspect_fraction <= 1.0:
            raise ValueError(f"suspect_fraction must be in (0, 1], got {suspect_fraction}")
        self.suspect_fraction = suspect_fraction

    def reset(self, env, seed: int | None = None, geometry: Geometry | None = None) -> None:
        super().reset(env, seed, geometry)
        n = len(self._geom.component_names)
        self.threshold = detector_threshold(env)
        self.status = np.zeros(n, dtype=np.int8)
        self.flagged_once = np.zeros(n, dtype=bool)
        self.source = np.full(n, -1, dtype=np.int64)
        self.rescan = np.full(n, -1, dtype=np.int64)

    def observe(self, obs: Observation, info: dict) -> None:
        """Update suspicions from the scan just taken (its segments' scores and flags)."""
        g = self._geom
        index = {name: i for i, name in enumerate(g.component_names)}
        here = self.viewpoint_at(obs)
        for seg in info.get("segments", []):
            c = index[seg["component"]]
            flagged = segment_flagged(seg)
            self.flagged_once[c] |= flagged
            if self.status[c] == self.SUSPECT and here == self.rescan[c]:
                self.status[c] = self.CONFIRMED if flagged else self.DISMISSED
            elif self.status[c] == self.NONE and here >= 0 and self._suspicious(seg):
                self.status[c] = self.SUSPECT
                self.source[c] = here

    def _suspicious(self, seg: dict) -> bool:
        if segment_flagged(seg):
            return True
        return self.threshold is not None and seg["score"] >= self.suspect_fraction * self.threshold

    def choose(self, obs: Observation, visited: np.ndarray) -> int:
        for c in np.flatnonzero(self.status == self.SUSPECT):
            if self.rescan[c] >= 0 and not visited[self.rescan[c]]:
                return int(self.rescan[c])
            k = self._rescan_view(int(c), visited)
            if k is None:  # nothing closer left: keep the detector's verdict
                self.status[c] = self.CONFIRMED if self.flagged_once[c] else self.DISMISSED
                continue
            self.rescan[c] = k
            return k
        return super().choose(obs, visited)

    def _rescan_view(self, c: int, visited: np.ndarray) -> int | None:
        """The unvisited viewpoint, no farther than the source, seeing most of what it saw."""
        g = self._geom
        src = int(self.source[c])
        target = g.visibility[src] & (g.sample_component == c)
        overlap = g.visibility[:, target].sum(axis=1).astype(float)
        ok = (~visited) & (g.standoff <= g.standoff[src] + 1e-9) & (overlap > 0)
        if not ok.any():
            return None
        # most overlap, then the closer stand-off
        key = np.where(ok, overlap - 1e-3 * g.standoff, -np.inf)
        return int(np.argmax(key))

    def reported(self) -> list[str]:
        """Components the policy reports as damaged: confirmed, or flagged and never re-scanned."""
        g = self._geom
        keep = (self.status == self.CONFIRMED) | ((self.status == self.SUSPECT) & self.flagged_once)
        return [g.component_names[c] for c in np.flatnonzero(keep)]
