"""The search for a layout's viewpoints: which sensor poses the library keeps, in what order.

The ``K`` viewpoints are shared out among the components in proportion to the square root of
their visible surface (every component gets at least one when ``K`` allows). A component's
targets are its ground-truth surface samples in farthest-point order, so they spread over it.
For the ``j``-th target the stand-offs are tried starting at ``standoffs[j % len(standoffs)]``;
at each stand-off the sensor is placed along the surface normal, then tilted 25 and 50 degrees
around it (:func:`inspect_env.viewpoints.view_axes`). A candidate is kept when the sensor
position is at least :data:`SENSOR_CLEARANCE` from every component, inverse kinematics reaches
it without collision (:meth:`~inspect_env.kinematics.ArmKinematics.solve_ik`'s starts and
rules), the target is in the line of sight (the boresight ray hits the target's component
within 5 cm of it), and the straight joint-space move from the home pose to it is
collision-free. A target's view is its first candidate that passes. Components whose targets
run out leave their share to the others; if the whole station yields fewer than ``K`` views,
the list is repeated cyclically (``Viewpoint.duplicate_of`` says which).

**How it is fast.** The result is that of trying the candidates one by one, but the IK runs
as one pool of descents (:class:`inspect_env.ik_batch.Descents`) over many targets of all
components at once: every target walks its own (candidate, start) pairs in order while the
pool computes the next ones ahead, and a target stops at its first candidate that passes.
The bookkeeping around the pool is kept off the per-step path: the open targets, each
component's views and counts are updated as targets close, the pairs handed to the pool come
from one table of every target's candidates, and the clearance test computes distances only
where a component's bounding sphere leaves the answer open.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from detector.compiled import jit
from inspect_env.env.motion import segment_is_free
from inspect_env.ik_batch import Descents
from inspect_env.station import STATION_GROUP, Station
from inspect_env.viewpoints import TILTS, view_axes

SENSOR_CLEARANCE = 0.4
"""Smallest distance from a viewpoint's sensor position to any component, metres."""

LINE_OF_SIGHT_TOLERANCE = 0.05
"""The boresight ray must hit the target's component this close to the target, metres."""

_TARGETS_PER_VIEW = 12  # targets a component may try per viewpoint it still owes
_POOL = 768  # IK descents run at once
_AHEAD = 72  # (candidate, start) pairs a target may have in the pool at once
_OPEN_PER_VIEW = 1  # targets a component keeps open per view it still needs
# (_POOL, _AHEAD, _OPEN_PER_VIEW) = (768, 72, 1) minimise 0.4 ms a pool step + 1.4 us a descent-
# iteration over random layouts 0-2: 2,060 steps and 775,000 descent-iterations in all, against
# 4,262 and 1,063,000 at (768, 18, 2); opening more targets than needed only adds work. With the
# wrist-reach test (fewer hopeless candidates: 1,644 steps, 486,000 descent-iterations) and the
# cheaper step (about 0.25 ms + 0.7 us) the optimum is as flat: (768, 90) models 3 % less.
_CLEARANCE_BLOCK = 16  # targets whose candidates' clearance is computed together
_PAIRS = 1 << 20  # a descent's tag: target index * _PAIRS + pair index


@dataclass(frozen=True, eq=False)
class Viewpoint:
    """One library entry: a sensor pose the arm can reach (world frame, metres, radians)."""

    index: int
    qpos: np.ndarray = field(repr=False)
    """(7,) joint vector putting the LiDAR at ``position`` looking at ``look_at``."""
    position: np.ndarray = field(repr=False)
    look_at: np.ndarray = field(repr=False)
    component: str
    component_id: int
    standoff: float
    """Distance from ``position`` to ``look_at``, metres."""
    tilt: float
    """Angle between the view axis and the target's surface normal, radians."""
    duplicate_of: int = -1
    """Index of the entry this one repeats (only when the station has fewer views than K)."""


def find_viewpoints(
    station: Station, n_viewpoints: int, standoffs: Sequence[float]
) -> list[Viewpoint]:
    """The ``n_viewpoints`` library entries of ``station`` (see the module docstring).

    Raises
    ------
    ValueError
        When the arm collides at its home pose, or no candidate of any component passes.
    """
    _check_home(station)
    standoffs = tuple(float(s) for s in standoffs)
    counts = np.bincount(station.surface.component_id, minlength=len(station.components))
    quota = _apportion(n_viewpoints, np.sqrt(counts))
    search = _Search(station, standoffs, [max(1, q) * _TARGETS_PER_VIEW for q in quota])
    live = [c for c in range(len(counts)) if counts[c] > 0]
    search.run({c: max(1, quota[c]) for c in live})  # at least one: the serial rule's
    taken = {c: min(max(1, quota[c]), len(search.views(c))) for c in live}
    total = sum(taken.values())
    while total < n_viewpoints and live:  # components with views left fill the shortfall
        ahead = -(-(n_viewpoints - total) // len(live))
        search.run({c: taken[c] + ahead for c in live})
        for c in list(live):
            if taken[c] >= len(search.views(c)):
                live.remove(c)
                continue
            taken[c] += 1
            total += 1
            if total >= n_viewpoints:
                break
    views = [v for c in sorted(taken) for v in search.views(c)[: taken[c]]]
    if not views:
        raise ValueError(
            f"station {station.layout.name!r}, arm base {station.base!r}: no reachable viewpoint "
            f"of any component at standoffs {standoffs} m: {search.tally.describe()}"
        )
    n = len(views)
    return [
        replace(views[k % n], index=k, duplicate_of=-1 if k < n else k % n)
        for k in range(n_viewpoints)
    ]


@dataclass
class _Tally:
    """Candidate sensor poses that passed each check (for the unreachable-station message)."""

    candidates: int = 0
    clear: int = 0
    reached: int = 0
    in_sight: int = 0

    def describe(self) -> str:
        return (
            f"of {self.candidates} candidate sensor poses tried, {self.clear} clear the "
            f"station by {SENSOR_CLEARANCE} m, {self.reached} are reached by inverse kinematics "
            f"without collision, {self.in_sight} see their target and none has a collision-free "
            "move from the home pose"
        )


@dataclass
class _Target:
    """One target of one component: its clear candidates, walked (candidate, start) in order."""

    component: int
    look_at: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    """(A, 3) view axes of :func:`view_axes`."""
    standoffs: tuple[float, ...]
    flat: np.ndarray
    """(C,) flat index (stand-off major) of the clear, reachable candidates, in order."""
    positions: np.ndarray
    """(C, 3) their sensor positions."""
    base: int = 0
    """Row of its first candidate in the search's candidate table."""
    walk: int = 0
    """Next pair to judge: candidate ``walk // starts``, start ``walk % starts``."""
    issued: int = 0
    """Pairs handed to the pool so far (or skipped)."""
    results: dict[int, np.ndarray | None] = field(default_factory=dict)
    done: bool = False
    view: Viewpoint | None = None


class _Search:
    """The targets of every component and the pool of IK descents that resolves them."""

    def __init__(
        self, station: Station, standoffs: tuple[float, ...], max_targets: Sequence[int]
    ) -> None:
        self.station = station
        self.kinematics = station.kinematics
        self.standoffs = standoffs
        self.tally = _Tally()
        self.starts = np.vstack([self.kinematics.home, self.kinematics._restarts])
        self.pool = Descents(self.kinematics)
        surface = station.surface
        self._samples: list[np.ndarray] = []
        for c, count in enumerate(max_targets):
            mine = np.flatnonzero(surface.component_id == c)
            if len(mine):
                mine = mine[_spread(surface.points_world[mine].astype(float), count)]
            self._samples.append(mine)
        self.targets: list[list[_Target]] = [[] for _ in max_targets]
        self._clearance: dict[tuple[int, int], np.ndarray] = {}
        self._made: dict[tuple[int, int], tuple] = {}  # candidates of targets not yet made
        self._all: list[_Target] = []  # every target made, in order (its index is its tag)
        self._open: list[int] = []  # indices of the open targets, in order
        self._cand_pos = np.empty((1024, 3))  # every target's candidates (rows from its base)
        self._cand_dir = np.empty((1024, 3))
        self._n_cand = 0
        self._found = [0] * len(max_targets)  # per component: targets done with a view
        self._pending = [0] * len(max_targets)  # per component: open targets
        self._judged = [0] * len(max_targets)  # per component: its leading done targets
        self._views: list[list[Viewpoint]] = [[] for _ in max_targets]  # their views

    def views(self, c: int) -> list[Viewpoint]:
        """Views of component ``c``'s targets judged so far, up to its first open one."""
        mine, judged = self.targets[c], self._judged[c]
        while judged < len(mine) and mine[judged].done:
            view = mine[judged].view
            if view is not None:
                self._views[c].append(view)
            judged += 1
        self._judged[c] = judged
        return list(self._views[c])

    def _satisfied(self, c: int, want: int) -> bool:
        n_views = len(self.views(c))  # also counts the leading done targets
        exhausted = len(self.targets[c]) == len(self._samples[c])
        if exhausted and self._judged[c] == len(self.targets[c]):
            return True
        return n_views >= want

    def _close(self, t: _Target, view: Viewpoint | None = None) -> None:
        """Mark target ``t`` done, with its view if it has one."""
        t.view, t.done = view, True
        self._pending[t.component] -= 1
        self._found[t.component] += view is not None

    def run(self, want: dict[int, int]) -> None:
        """Judge targets until each component ``c`` has ``want[c]`` views or has none left."""
        while True:
            open_components = [c for c, n in want.items() if not self._satisfied(c, n)]
            if not open_components:
                return
            opened = len(self._all)
            for c in open_components:
                self._add_targets(c, want[c])
            opened = len(self._all) - opened
            self._fill()
            if not len(self.pool):
                # nothing in flight: every open target waits on nothing, so judge it now;
                # targets just opened with no reachable candidate are done already, and the
                # next round opens the ones after them
                if not any(self._judge(t) for t in self._all if not t.done) and not opened:
                    raise RuntimeError("viewpoint search made no progress")  # a bug, not input
                continue
            tags, converged, qs = self.pool.step()
            n_starts = len(self.starts)
            self._open = [i for i in self._open if not self._all[i].done]
            touched = set()
            for tag, ok, q in zip(tags.tolist(), converged.tolist(), qs, strict=True):
                t, pair = self._all[tag // _PAIRS], tag % _PAIRS
                t.results[pair] = q if ok else None
                touched.add(tag // _PAIRS)
            for i in sorted(touched):
                self._judge(self._all[i])
            if len(self.pool):  # drop descents their target no longer needs
                owner = self.pool.tag // _PAIRS
                first = np.full(len(self._all), _PAIRS)
                for i in self._open:
                    t = self._all[i]
                    if not t.done:
                        first[i] = t.walk // n_starts * n_starts
                self.pool.keep(self.pool.tag % _PAIRS >= first[owner])

    def _add_targets(self, c: int, want: int) -> None:
        """Open more of ``c``'s targets while the open ones (over :data:`_OPEN_PER_VIEW`) and
        the views found fall short of ``want``."""
        mine = self.targets[c]
        found, pending = self._found[c], self._pending[c]
        while found + pending // _OPEN_PER_VIEW < want and len(mine) < len(self._samples[c]):
            mine.append(self._new_target(c, len(mine)))
            pending += 1

    def _candidates(self, c: int, j: int) -> tuple[tuple[float, ...], np.ndarray, np.ndarray]:
        """Target ``j`` of ``c``: its stand-off order, candidate positions (stand-off major)
        and view axes."""
        surface = self.station.surface
        sample = self._samples[c][j]
        look_at = surface.points_world[sample].astype(float)
        normal = surface.normals_world[sample].astype(float)
        shift = j % len(self.standoffs)
        standoffs = self.standoffs[shift:] + self.standoffs[:shift]
        axes = view_axes(normal, TILTS)
        positions = (look_at + np.multiply.outer(np.asarray(standoffs), axes)).reshape(-1, 3)
        return standoffs, positions, axes

    def _new_target(self, c: int, j: int) -> _Target:
        surface = self.station.surface
        sample = self._samples[c][j]
        look_at = surface.points_world[sample].astype(float)
        normal = surface.normals_world[sample].astype(float)
        clear = self._clear(c, j)
        standoffs, flat_positions, axes = self._made.pop((c, j))
        self.tally.candidates += len(flat_positions)
        self.tally.clear += int(clear.sum())
        kin = self.kinematics
        reach = np.linalg.norm(flat_positions - kin.shoulder_position, axis=1)
        ok = clear & (reach <= kin.max_reach + kin.config.position_tolerance)  # else IK fails
        look = look_at - flat_positions
        look /= np.linalg.norm(look, axis=1, keepdims=True)
        ok &= kin.wrist_reachable(flat_positions, look)  # else IK fails too
        flat = np.flatnonzero(ok)
        target = _Target(c, look_at, normal, axes, standoffs, flat, flat_positions[flat])
        target.base = self._store(target.positions, target.look_at)
        self._all.append(target)
        self._pending[c] += 1
        if len(flat):
            self._open.append(len(self._all) - 1)
        else:
            self._close(target)
        return target

    def _store(self, positions: np.ndarray, look_at: np.ndarray) -> int:
        """Append a target's candidates to the candidate table (sensor position and unit view
        direction per row); returns the row of the first."""
        base, n = self._n_cand, len(positions)
        if base + n > len(self._cand_pos):
            size = max(2 * len(self._cand_pos), base + n)
            for name in ("_cand_pos", "_cand_dir"):
                grown = np.empty((size, 3))
                grown[:base] = getattr(self, name)[:base]
                setattr(self, name, grown)
        direction = look_at - positions
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        self._cand_pos[base : base + n] = positions
        self._cand_dir[base : base + n] = direction
        self._n_cand = base + n
        return base

    def _clear(self, c: int, j: int) -> np.ndarray:
        """(C,) whether each candidate of target ``j`` of ``c`` clears the station; computed
        for :data:`_CLEARANCE_BLOCK` targets at once (one distance call per component), whose
        candidates (:meth:`_candidates`) are kept in ``_made`` until their targets are made."""
        block = self._clearance.pop((c, j), None)
        if block is None:
            ahead = list(range(j, min(j + _CLEARANCE_BLOCK, len(self._samples[c]))))
            for i in ahead:
                self._made[(c, i)] = self._candidates(c, i)
            points = [self._made[(c, i)][1] for i in ahead]
            clear = _is_clear(self.station, np.concatenate(points))
            for i, part in zip(ahead, np.split(clear, len(ahead)), strict=True):
                self._clearance[(c, i)] = part
            block = self._clearance.pop((c, j))
        return block

    def _fill(self) -> None:
        """Hand pairs to the pool, one more per open target in turn (earliest first), up to
        :data:`_AHEAD` in flight per target and the pool's size."""
        room = _POOL - len(self.pool)
        n_starts = len(self.starts)
        self._open = [i for i in self._open if not self._all[i].done]
        open_targets = [(i, self._all[i]) for i in self._open]
        for _, t in open_targets:
            t.issued = max(t.issued, t.walk)
        grant = _round_robin(
            [
                min(len(t.flat) * n_starts - t.issued, _AHEAD - (t.issued - t.walk))
                for _, t in open_targets
            ],
            room,
        )
        given = [(n, g) for n, g in enumerate(grant) if g]
        if not given:
            return
        # each granted target's next pairs, in target order: pair p is candidate p // n_starts
        # (its row in the candidate table: the target's base + that) from start p % n_starts
        count = np.array([g for _, g in given])
        index = [open_targets[n][0] for n, _ in given]
        first = np.array([open_targets[n][1].issued for n, _ in given])
        base = np.array([self._all[i].base for i in index])
        offset = np.cumsum(count) - count
        pairs = np.repeat(first - offset, count) + np.arange(int(count.sum()))
        rows = np.repeat(base, count) + pairs // n_starts
        tags = np.repeat(np.array(index) * _PAIRS, count) + pairs
        self.pool.add(
            self.starts[pairs % n_starts], self._cand_pos[rows], self._cand_dir[rows], tags
        )
        for n, g in given:
            open_targets[n][1].issued += g

    def _judge(self, t: _Target) -> bool:
        """Walk ``t``'s finished pairs in order; whether it moved."""
        n_starts = len(self.starts)
        total = len(t.flat) * n_starts
        moved = False
        while not t.done:
            if t.walk >= total:
                self._close(t)
                return True
            if t.walk not in t.results:
                return moved
            moved = True
            q = t.results.pop(t.walk)
            cand = t.walk // n_starts
            if q is None or self.kinematics.in_collision(q):
                t.walk += 1
                continue
            self.tally.reached += 1
            t.walk = (cand + 1) * n_starts  # this candidate's IK is settled either way
            view = self._accept(t, cand, q)
            if view is not None:
                self._close(t, view)
        return moved

    def _accept(self, t: _Target, cand: int, q: np.ndarray) -> Viewpoint | None:
        """The view of candidate ``cand`` (IK solution ``q``) if it sees its target and moves
        freely from home, else None."""
        position = t.positions[cand]
        if not _in_sight(self.station, position, t.look_at, t.component):
            return None
        self.tally.in_sight += 1
        if not segment_is_free(self.station, self.kinematics.home, q):
            return None
        flat = int(t.flat[cand])
        axis = t.axes[flat % len(t.axes)]
        tilt = float(math.acos(float(np.clip(axis @ t.normal, -1.0, 1.0))))
        name = self.station.components[t.component].name
        standoff = float(t.standoffs[flat // len(t.axes)])
        return Viewpoint(-1, np.array(q), position, t.look_at, name, t.component, standoff, tilt)


def _round_robin(capacity: Sequence[int], room: int) -> list[int]:
    """What handing out ``room`` units one at a time, in turn, to those of ``capacity`` (each
    taking at most its own; negative counts as zero) still able to take one gives each."""
    cap = np.maximum(np.asarray(capacity, dtype=np.int64), 0)
    if room <= 0 or not len(cap):
        return [0] * len(cap)
    if cap.sum() <= room:
        return cap.tolist()
    lo, hi = 0, int(cap.max())  # full rounds: the most L with sum(min(cap, L)) <= room
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if np.minimum(cap, mid).sum() <= room:
            lo = mid
        else:
            hi = mid - 1
    grant = np.minimum(cap, lo)
    rest = room - int(grant.sum())  # one more each for the first `rest` that can take it
    grant[np.flatnonzero(cap > lo)[:rest]] += 1
    return grant.tolist()


def _check_home(station: Station) -> None:
    """Every viewpoint is reached from the home pose, so that pose must be free."""
    pairs = station.kinematics.collision_pairs(station.kinematics.home)
    if not pairs:
        return
    geoms = {name for pair in pairs for name in pair[:2]}  # a component's geoms: its name_*
    hit = [
        c.name for c in station.components if any(g.split("_collider")[0] == c.name for g in geoms)
    ]
    what = f"component(s) {', '.join(map(repr, hit))}" if hit else "the arm itself"
    raise ValueError(
        f"station {station.layout.name!r}: the arm on base {station.base!r} collides with "
        f"{what} at its home pose, so no viewpoint can be reached; the base is inside or "
        "facing into a component: move it (field 'arm_bases')"
    )


def _is_clear(station: Station, positions: np.ndarray) -> np.ndarray:
    """(N,) whether each position (N, 3) is at least :data:`SENSOR_CLEARANCE` from every
    component. A component's distance is computed only where its bounding sphere does not
    settle it (a point that far from the sphere is that far from the component)."""
    clear = np.ones(len(positions), dtype=bool)
    for comp in station.components:
        offset = positions - comp.pos
        centre = np.sqrt(np.einsum("ni,ni->n", offset, offset))
        near = np.flatnonzero(clear & (centre - comp.bounding_radius() < SENSOR_CLEARANCE + 1e-9))
        if len(near):
            clear[near] = comp.signed_distance(positions[near]) >= SENSOR_CLEARANCE
    return clear


def _apportion(total: int, weights: np.ndarray) -> np.ndarray:
    """Integers summing to ``total`` in proportion to ``weights`` (largest remainder), each
    positive weight getting at least one while ``total`` allows."""
    weights = np.asarray(weights, dtype=float)
    positive = np.flatnonzero(weights > 0)
    out = np.zeros(len(weights), dtype=int)
    if total <= len(positive):
        out[positive[np.argsort(-weights[positive], kind="stable")[:total]]] = 1
        return out
    out[positive] = 1
    share = (total - len(positive)) * weights / weights.sum()
    out += np.floor(share).astype(int)
    rest = total - out.sum()
    out[np.argsort(-(share - np.floor(share)), kind="stable")[:rest]] += 1
    return out


def _spread(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of up to ``count`` points (N, 3) in farthest-point order (starting at the first)."""
    count = min(count, len(points))
    return _farthest_order(np.ascontiguousarray(points, dtype=np.float64), count)


@jit
def _farthest_order(points, count):  # pragma: no cover - compiled
    """:func:`_spread`: the Euclidean norm summed as ``np.linalg.norm`` sums it
    ((x^2 + y^2) + z^2, then the square root); ties go to the first point."""
    n = points.shape[0]
    chosen = np.empty(count, dtype=np.int64)
    dist = np.full(n, np.inf)
    current = 0
    for i in range(count):
        chosen[i] = current
        cx, cy, cz = points[current, 0], points[current, 1], points[current, 2]
        best, best_at = -np.inf, 0
        for p in range(n):
            dx, dy, dz = points[p, 0] - cx, points[p, 1] - cy, points[p, 2] - cz
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            if d < dist[p]:
                dist[p] = d
            if dist[p] > best:
                best, best_at = dist[p], p
        current = best_at
    return chosen


def _in_sight(station: Station, position: np.ndarray, target: np.ndarray, c: int) -> bool:
    direction = target - position
    distance = float(np.linalg.norm(direction))
    group = np.zeros(6, dtype=np.uint8)
    group[STATION_GROUP] = 1
    geom = np.array([-1], dtype=np.int32)
    hit = mujoco.mj_ray(
        station.model, station.data, position, direction / distance, group, 1, -1, geom
    )
    if geom[0] < 0 or station.geom_component[geom[0]] != c:
        return False
    return abs(hit - distance) < LINE_OF_SIGHT_TOLERANCE
