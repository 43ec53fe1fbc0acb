"""Information gain: the viewpoint expected to add most to detection, read from the evidence map.

A site is found when the evidence map's fused evidence on it passes the detector's reporting
threshold (:mod:`inspect_env.env.evidence`). Two kinds of view add to that:

* **Exploration.** Surface not yet seen at the resolution a site needs, counted in surface
  samples and scaled by the prior chance that a sample lies on a site, ``site_density``.
  With ``resolution="density"`` (the default) a view gives each sample it sees
  ``min(1, (resolve_standoff / r) ** power * cos(incidence))``, the returns per square metre
  it puts there against a head-on view from ``resolve_standoff``, and the views of a sample
  add up (to 1 at most), since the map fuses the returns of every scan: a grazing view
  counts for little, two of them for more. ``"standoff"`` is the greedy planner's model
  (:class:`~agents.policies.scripted.GreedyPolicy`): the view's stand-off stands for
  everything it sees, at any incidence, and only the best view of a sample counts.
* **Looking again.** A *candidate* is a cluster of map cells with positive evidence that is
  not yet reported. Evidence adds up over scans, so a second look at it from close and head
  on can push it over the threshold (a site found) or wash it out. Its value is its progress
  towards the threshold, ``min(1, evidence / detection_evidence)`` (a candidate near the
  threshold is both likelier damage and nearer to being reported), times how well a
  viewpoint sees the surface around it: the share of the candidate's nearby surface samples
  it sees, times the resolution quality of the view and the cosine of its incidence angle.

The utility of viewpoint ``k`` is

    ``(site_density * explore_k + relook_weight * relook_k) * exp(-t_k / travel_scale)``

with ``t_k`` the joint-space travel time. With ``lookahead=2`` (the default) the planner adds
the best second step's exploration utility (computed after the first, from the first's pose,
discounted by ``discount``) for the ``beam`` best first steps. It reads the observation, the
layout's geometry and the evidence map the env exposes (``env.unwrapped.evidence_map``), never
ground truth.

The defaults were chosen on the validation stations with the shipped detector
(``experiments/planner_tuning.py``; never the held-out stations; ``docs/results.md`` has
the grids): the density model at ``resolve_standoff=4.5`` with ``relook_weight=4`` and the
two-step lookahead on the four ``validation`` layouts, and ``travel_scale=1000`` on the
twenty of ``validation-wide``: an episode is bounded by its scans, not by the arm's time, and
a short travel scale (15 s) kept the planner near the arm, leaving surface that a single far
view would have shown unseen (0.43 of the sites at 10 scans against 0.32, 0.55 at 20 against
0.53, with 2.7x the arm travel; travel now mostly breaks ties between similar views). With
the nominal CAD detector second looks find little and these defaults do worse, so with it
``infogain`` plans with ``infogain-standoff``'s settings (:data:`STANDOFF_SETTINGS`: greedy's
resolution model at 3.5 m, a relook weight of 1, a travel scale of 15 s; chosen on
``validation-wide``, ``docs/results.md``). With
the raster scorer (``detector="raster"``, or any raster checkpoint) the relook weight is 0 by
default (:data:`RASTER_RELOOK_WEIGHT`): its map holds more unreported candidates, and
looking again at them took scans from exploration (chosen on ``validation-wide``,
``assets/detector/raster.md``). With the oracle, which reports a site from its first returns,
the resolution stand-off is 8 m by default (:data:`ORACLE_RESOLVE_STANDOFF`): far views
resolve enough for it, and covering more surface finds more (chosen on ``validation-wide``,
``docs/results.md``). Those four settings (:data:`TUNED`), where left None, take the
values tuned for the env's detector at :meth:`InfoGainPolicy.reset` (:func:`tuned_settings`).
"""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium as gym
import numpy as np
from scipy.spatial import cKDTree

from agents.policies.base import Geometry, Observation
from agents.policies.scripted import GreedyPolicy
from agents.policies.sparse_gain import SparseRows, explore_gains
from detector.validation import check_choice, check_int, check_real
from inspect_env.env.detectors import NominalDetector, OracleDetector, RasterSegmentDetector

RESOLUTIONS = ("standoff", "density")
"""Resolution models of :class:`InfoGainPolicy` (its ``resolution``)."""


class InfoGainPolicy(GreedyPolicy):
    """Expected gain in detection per viewpoint: exploration plus looking again at candidates.

    Parameters
    ----------
    travel_scale, resolve_standoff
        As for :class:`~agents.policies.scripted.GreedyPolicy`. None: the value tuned for the
        env's detector, set at :meth:`reset` (:func:`tuned_settings`).
    power
        As for :class:`~agents.policies.scripted.GreedyPolicy`.
    site_density
        Prior chance that a surface sample lies on a site, weighting exploration against
        looking again (a station of ~4,000 samples with 1-4 sites of ~30 samples each: ~0.02).
    relook_weight
        Weight of looking again at candidates (1: a candidate's value is its chance of being
        found, in the same units as exploration's expected sites). None: the weight tuned for
        the env's detector, set at :meth:`reset` (:func:`tuned_settings`).
    candidate_radius
        Surface samples within this distance (m) of a candidate's centre, or its extent if
        larger, are the surface a second look must see.
    candidates
        How many of the evidence map's strongest clusters are considered.
    resolution
        How a view resolves the surface (module docstring): ``"density"``, per surface sample
        from its range and incidence, added up over views; ``"standoff"``, greedy's model (the
        view's stand-off for everything it sees, the best view counting). None: the model
        tuned for the env's detector, set at :meth:`reset`.
    detection_power
        ``"density"`` only: a sample at resolution ``x`` counts ``x ** detection_power``
        towards exploration (1: linear; above 1, a view that brings a sample near a head-on
        scan's returns counts for more than scattered grazing ones).
    lookahead
        1: one-step; 2: add the best second step for the ``beam`` best first steps.
    beam, discount
        Two-step lookahead: first steps expanded, and the weight of the second step.
    """

    name = "infogain"
    resolution: str
    relook_weight: float
    """Planned with, as the other :data:`TUNED` settings (:meth:`_plan_with`)."""

    def __init__(
        self,
        travel_scale: float | None = None,
        resolve_standoff: float | None = None,
        power: float = 2.0,
        site_density: float = 0.02,
        relook_weight: float | None = None,
        candidate_radius: float = 0.15,
        candidates: int = 16,
        lookahead: int = 2,
        beam: int = 8,
        discount: float = 0.9,
        resolution: str | None = None,
        detection_power: float = 1.0,
    ) -> None:
        self.settings_asked = {
            "travel_scale": travel_scale,
            "resolve_standoff": resolve_standoff,
            "relook_weight": relook_weight,
            "resolution": resolution,
        }
        """The :data:`TUNED` settings as asked for (None: the detector's, at :meth:`reset`)."""
        planned = self._plan_with(DEFAULTS)
        super().__init__(planned["travel_scale"], planned["resolve_standoff"], power)
        owner = "InfoGainPolicy"
        check_real(owner, "site_density", site_density, positive=True)
        if relook_weight is not None:
            check_real(owner, "relook_weight", relook_weight)
        check_real(owner, "candidate_radius", candidate_radius, positive=True)
        check_int(owner, "candidates", candidates, 1)
        if lookahead not in (1, 2) or isinstance(lookahead, bool):
            raise ValueError(f"{owner}.lookahead is {lookahead!r}; allowed: 1, 2")
        check_int(owner, "beam", beam, 1)
        check_real(owner, "discount", discount)
        check_choice(owner, "resolution", planned["resolution"], RESOLUTIONS)
        check_real(owner, "detection_power", detection_power, positive=True)
        self.detection_power = float(detection_power)
        self.site_density = site_density
        self.candidate_radius = candidate_radius
        self.n_candidates = candidates
        self.lookahead = lookahead
        self.beam = beam
        self.discount = discount
        self._env: Any = None
        self._trees: dict[int, tuple[cKDTree, np.ndarray]] = {}
        self._views = np.zeros((0, 0))
        self._sparse_views = SparseRows.of(self._views)

    def _plan_with(self, tuned: dict[str, Any]) -> dict[str, Any]:
        """Set the :data:`TUNED` settings to those asked for, else ``tuned``'s; returns them."""
        planned = {**tuned, **{k: v for k, v in self.settings_asked.items() if v is not None}}
        for name, value in planned.items():
            setattr(self, name, value)
        return planned

    def reset(
        self, env: gym.Env, seed: int | None = None, geometry: Geometry | None = None
    ) -> None:
        super().reset(env, seed, geometry)
        self._env = env.unwrapped
        self._plan_with(tuned_settings(env))
        g = self._geom
        self._trees = {}
        for c in range(len(g.component_names)):
            idx = np.flatnonzero(g.sample_component == c)
            if len(idx):
                self._trees[c] = (cKDTree(g.sample_positions[idx]), idx)
        self._prepare_views()

    def _prepare_views(self) -> None:
        """:meth:`view_resolution` of the layout's geometry, fixed for the episode."""
        self._views = self.view_resolution()
        self._sparse_views = SparseRows.of(self._views)

    # --- resolution -----------------------------------------------------------------------
    def view_resolution(self) -> np.ndarray:
        """(K, S) resolution each viewpoint gives each surface sample, in [0, 1] (0: unseen).

        ``"standoff"``: the view's quality (:meth:`quality`) wherever it sees; ``"density"``:
        ``min(1, (resolve_standoff / r) ** power * cos(incidence))``, the returns per square
        metre the sample gets relative to a head-on view at ``resolve_standoff``.
        """
        seen = self._geom.visibility.astype(float)
        if self.resolution == "standoff":
            return seen * self.quality()[:, None]
        distance, cosine = self._geom.view_rays  # computed once per geometry
        density = (self.resolve_standoff / distance) ** self.power * cosine
        return seen * np.minimum(1.0, density)

    def add_view(self, resolved: np.ndarray, k: int | np.ndarray) -> np.ndarray:
        """The (S,) resolution after adding the views ``k`` (one index, or a (K,) mask) to
        ``resolved``: the best one counts (``"standoff"``), or they add up to at most 1
        (``"density"``: the map fuses the returns of every scan)."""
        views = self._views[k]
        if views.ndim == 1:
            views = views[None]
        if self.resolution == "standoff":
            return np.maximum(resolved, views.max(axis=0, initial=0.0))
        return np.minimum(1.0, resolved + views.sum(axis=0))

    def resolved(self, visited: np.ndarray) -> np.ndarray:
        """(S,) resolution the visited viewpoints reached (:meth:`add_view`)."""
        g = self._geom
        return self.add_view(np.zeros(g.visibility.shape[1]), visited & g.valid)

    # --- the two terms ------------------------------------------------------------------
    def explore_gain(self, resolved: np.ndarray) -> np.ndarray:
        """(K,) surface samples each viewpoint would newly resolve (greedy's gain), given the
        (S,) resolution the visited viewpoints reached (:meth:`resolved`); with ``"density"``
        a sample at resolution ``x`` counts ``x ** detection_power``."""
        if self.resolution == "standoff" or self.detection_power == 1.0:
            # the dense sums' bits from the nonzero entries
            return explore_gains(self._sparse_views, resolved, self.resolution == "standoff")
        after = np.minimum(1.0, resolved[None, :] + self._views)
        gain = after**self.detection_power - resolved[None, :] ** self.detection_power
        return gain.sum(axis=1)

    def relook_gain(self) -> np.ndarray:
        """(K,) expected candidates pushed towards a detection by a scan from each viewpoint."""
        g = self._geom
        gain = np.zeros(g.n_viewpoints)
        evidence_map = self._env.evidence_map
        if evidence_map is None:
            return gain
        threshold = evidence_map.detection_evidence
        for cand in evidence_map.candidates(self.n_candidates):
            if cand.id >= 0 or cand.component_id not in self._trees:
                continue  # reported already: a second look finds nothing new
            value = min(1.0, max(0.0, cand.evidence) / threshold)
            tree, idx = self._trees[cand.component_id]
            radius = max(self.candidate_radius, cand.extent)
            near = idx[tree.query_ball_point(cand.center_world, radius)]
            if not len(near):
                continue
            gain += value * self._relook_resolution(near)
        return gain

    def _relook_resolution(self, near: np.ndarray) -> np.ndarray:
        """(K,) how well each viewpoint sees the surface samples ``near``: their mean
        resolution, with the incidence's cosine for ``"standoff"`` (``"density"`` has it)."""
        if self.resolution == "density":
            return self._views[:, near].mean(axis=1)
        seen = self._geom.visibility[:, near] * self._geom.view_rays[1][:, near]
        return self.quality() * seen.mean(axis=1)

    def utility(
        self, obs: Observation, visited: np.ndarray, relook_gain: np.ndarray | None = None
    ) -> np.ndarray:
        """(K,) utility of every viewpoint; visited ones get -inf. ``relook_gain``: this
        step's :meth:`relook_gain`, where the caller has it already."""
        g = self._geom
        q = np.asarray(obs["qpos"], dtype=float)
        if relook_gain is None:
            relook_gain = self.relook_gain()
        relook = self.relook_weight * relook_gain
        resolved = self.resolved(visited)
        first = self._step_utility(visited, resolved, g.travel_time(q), relook)
        if self.lookahead == 1:
            return first
        total = first.copy()
        order = np.argsort(-first, kind="stable")[: self.beam]
        for k in order:
            if not np.isfinite(first[k]):
                continue
            after = visited.copy()
            after[k] = True
            # the resolution after scanning from k; what a second scan would reveal of a
            # candidate is unknown: explore only
            resolved_after = self.add_view(resolved, k)
            second = self._step_utility(after, resolved_after, g.travel_time(g.qpos[k]), 0.0)
            best = second[np.isfinite(second)]
            total[k] = first[k] + self.discount * (best.max() if len(best) else 0.0)
        outside = np.ones(len(total), bool)
        outside[order] = False
        total[outside] = -np.inf  # only the expanded first steps compete
        return total

    def _step_utility(
        self,
        visited: np.ndarray,
        resolved: np.ndarray,
        travel: np.ndarray,
        relook: np.ndarray | float,
    ) -> np.ndarray:
        gain = self.site_density * self.explore_gain(resolved) + relook
        utility = gain * np.exp(-travel / self.travel_scale)
        utility[visited] = -np.inf
        return utility


RELOOK_WEIGHT = 4.0
"""``relook_weight`` with ``detector.pt``, the other learned detectors and the oracle."""

RASTER_RELOOK_WEIGHT = 0.0
"""``relook_weight`` with a raster scorer: of 0 and 4, the better on ``validation-wide``
(recall 0.66 against 0.54 at 20 scans, 0.47 against 0.36 at 10, seeds 0 and 1 pooled)."""


RESOLVE_STANDOFF = 4.5
"""``resolve_standoff`` (m) with the learned detectors."""

ORACLE_RESOLVE_STANDOFF = 8.0
"""``resolve_standoff`` (m) with the oracle, which reports a site from its first returns: of
4.5, 6, 8 and 12 m the best on ``validation-wide`` (0.970 of the findable sites at 20 scans
against 0.940 at 4.5 m, 0.865 of the sites at 10 scans against 0.778, seeds 0 and 1 pooled;
``docs/results.md``)."""

STANDOFF_SETTINGS: dict[str, Any] = {
    "travel_scale": 15.0,
    "resolution": "standoff",
    "resolve_standoff": 3.5,
    "relook_weight": 1.0,
}
"""``infogain``'s settings before the density model (greedy's resolution model); its settings
with the nominal CAD detector: on ``validation-wide`` they found 0.73 of the findable sites
at 20 scans against 0.63 for the density model's, 0.50 of the sites at 10 scans against
0.44 (seeds 0 and 1 pooled; ``docs/results.md``)."""

DEFAULTS: dict[str, Any] = {
    "travel_scale": 1000.0,
    "resolve_standoff": RESOLVE_STANDOFF,
    "relook_weight": RELOOK_WEIGHT,
    "resolution": "density",
}
"""The tuned settings with ``detector.pt`` and any detector without an entry of its own in
:data:`DETECTOR_SETTINGS` (module docstring)."""

TUNED = tuple(DEFAULTS)
"""The settings that, left None, take the values tuned for the env's detector."""

DETECTOR_SETTINGS: dict[type, dict[str, Any]] = {
    RasterSegmentDetector: {"relook_weight": RASTER_RELOOK_WEIGHT},
    OracleDetector: {"resolve_standoff": ORACLE_RESOLVE_STANDOFF},
    NominalDetector: STANDOFF_SETTINGS,
}
"""Where a detector's tuned settings differ from :data:`DEFAULTS`, by its env adapter's type."""


def tuned_settings(env: gym.Env) -> dict[str, Any]:
    """The :data:`TUNED` settings for ``env``'s detector: :data:`DEFAULTS` with its entry of
    :data:`DETECTOR_SETTINGS`."""
    detector = getattr(env.unwrapped, "detector", None)
    own = next((v for kind, v in DETECTOR_SETTINGS.items() if isinstance(detector, kind)), {})
    return {**DEFAULTS, **own}


def default_relook_weight(env: gym.Env) -> float:
    """The relook weight tuned for ``env``'s detector (:func:`tuned_settings`)."""
    return float(tuned_settings(env)["relook_weight"])


def default_resolve_standoff(env: gym.Env) -> float:
    """The resolution stand-off tuned for ``env``'s detector (:func:`tuned_settings`)."""
    return float(tuned_settings(env)["resolve_standoff"])


def default_settings() -> dict[str, Any]:
    """Every :class:`InfoGainPolicy` setting at its default (what ``infogain`` plans with)."""
    parameters = inspect.signature(InfoGainPolicy.__init__).parameters.values()
    return {p.name: p.default for p in parameters if p.default is not inspect.Parameter.empty}


class InfoGainStandoffPolicy(InfoGainPolicy):
    """``infogain`` with greedy's resolution model and its earlier defaults
    (:data:`STANDOFF_SETTINGS`), whatever the detector: the reference for the density model
    (with the nominal CAD detector ``infogain`` plans with these settings too). Other settings
    as for :class:`InfoGainPolicy`."""

    name = "infogain-standoff"

    def __init__(self, **settings: Any) -> None:
        super().__init__(**{**STANDOFF_SETTINGS, **settings})
