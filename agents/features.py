"""Per-viewpoint features for learned planners (an observation wrapper).

The raw observation says what has been seen per component but not what each viewpoint would
add; on a new random station the action indices mean new poses. :class:`ViewpointFeatures`
turns the observation, the station's geometry and the evidence map (never ground truth) into
a table with one row per library viewpoint, so a network can score viewpoints with shared
weights and transfer across stations. Two columns are the scripted planners' own rankings
(``greedy``'s resolution gain and ``infogain``'s one-step utility on the map), so a learned
policy can start from them and learn when to leave them. With ``prior=True`` a last column,
:data:`PRIOR_FEATURE`, holds the ``infogain`` planner's own utility with the settings
``prior_planner`` (a policy file records those it was trained with; :data:`PRIOR_PLANNER`
for files that do not): a residual policy (:class:`agents.networks.ViewpointPolicy` with
``prior_scale``) adds it to its logits, so it starts as the planner and learns corrections.
"""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agents.policies.infogain import STANDOFF_SETTINGS, InfoGainPolicy
from agents.policies.planner import detector_threshold
from agents.policies.scripted import GreedyPolicy

FEATURE_PLANNER: dict[str, Any] = {"lookahead": 1, **STANDOFF_SETTINGS}
"""The ``InfoGainPolicy`` settings whose one-step utility is the ``ig_utility`` feature."""

VIEWPOINT_FEATURES: tuple[str, ...] = (
    "gain_rel",  # expected new samples / the largest over viewpoints
    "gain_abs",  # expected new samples / samples of the station, x 10
    "travel",  # joint travel time from the arm's pose / 60 s
    "standoff",  # stand-off / 5 m
    "comp_coverage",  # coverage of the viewpoint's component (observation)
    "comp_score",  # max detector score of the component so far / threshold
    "comp_flagged",  # the detector has flagged the component
    "comp_seen_here",  # fraction of what the viewpoint sees that is already seen
    "nbv_utility",  # the greedy planner's utility (resolution gain x travel) / the largest
    "ig_utility",  # the infogain planner's one-step utility (evidence map) / the largest
    "relook",  # unreported map candidates a scan from here would push towards a detection
    "available",  # a real, unvisited viewpoint (1) or not (0): the action mask
)
AVAILABLE = VIEWPOINT_FEATURES.index("available")

PRIOR_PLANNER: dict[str, Any] = {
    "travel_scale": 15.0,
    "resolve_standoff": 4.5,
    "power": 2.0,
    "site_density": 0.02,
    "relook_weight": 4.0,
    "candidate_radius": 0.15,
    "candidates": 16,
    "lookahead": 2,
    "beam": 8,
    "discount": 0.9,
    "resolution": "density",
}
"""The ``InfoGainPolicy`` settings of the prior column of a policy file that does not record
its own (``agents.networks.ViewpointPolicy``'s ``prior_planner``): ``infogain``'s defaults
when the first residual policies were trained, pinned so that retuning the planner leaves
their input."""

PRIOR_FEATURE = "prior"
"""The last column with ``prior=True``: the shipped ``infogain``'s utility / its largest
(0 where visited or beyond its lookahead's beam), whose argmax is the planner's choice."""

GLOBAL_FEATURES: tuple[str, ...] = (
    "scans_left",
    "coverage",
    "flagged_fraction",
    "detections",  # the evidence map's reported detections / 4
    "candidates",  # its unreported candidates with positive evidence / 16
)

FEATURE_CLIP = 5.0


class ViewpointFeatures(gym.ObservationWrapper):
    """Observation ``{"viewpoints": (K, F), "global": (G,)}`` for ``action_mode="viewpoint"``.

    Feature names are :data:`VIEWPOINT_FEATURES` and :data:`GLOBAL_FEATURES`; every entry is
    scaled to about [0, 1] and clipped to [0, 5].
    """

    def __init__(
        self, env: gym.Env, prior: bool = False, prior_planner: dict[str, Any] | None = None
    ) -> None:
        super().__init__(env)
        base: Any = env.unwrapped
        config = base.config
        if config.action_mode != "viewpoint":
            raise ValueError(
                f"action_mode must be 'viewpoint' for ViewpointFeatures, got {config.action_mode!r}"
            )
        self.n_actions = int(cast(spaces.Discrete, env.action_space).n)
        self.budget = float(config.scan_budget)
        self.prior = bool(prior)
        self.n_features = len(VIEWPOINT_FEATURES) + self.prior
        self.observation_space = spaces.Dict(
            {
                "viewpoints": spaces.Box(
                    0.0, FEATURE_CLIP, (self.n_actions, self.n_features), np.float32
                ),
                "global": spaces.Box(0.0, FEATURE_CLIP, (len(GLOBAL_FEATURES),), np.float32),
            }
        )
        # the settings the shipped policy was trained with (not infogain's later defaults)
        self._planner = InfoGainPolicy(**FEATURE_PLANNER)
        prior_settings = PRIOR_PLANNER if prior_planner is None else prior_planner
        self._prior_planner = InfoGainPolicy(**prior_settings) if self.prior else None
        self._threshold: float | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.refresh()
        return self.observation(obs), info

    def refresh(self) -> None:
        """Read the geometry of the station the env holds now (after every reset)."""
        self._planner.reset(self.env)
        if self._prior_planner is not None:
            self._prior_planner.reset(self.env, geometry=self._planner.geometry)
        self._threshold = detector_threshold(self.env)

    def observation(self, obs: dict) -> dict[str, np.ndarray]:
        g = self._planner.geometry
        assert g is not None, "call reset() before observation()"
        k = g.n_viewpoints
        visited = self._planner.visited(obs)
        seen = self._planner.expected_seen(visited)
        vis = g.visibility
        seen_by = vis[:, seen].sum(axis=1).astype(float)
        total_by = vis.sum(axis=1).astype(float)
        gain = total_by - seen_by
        n_samples = max(vis.shape[1], 1)
        mask = np.asarray(obs["component_mask"], dtype=bool)
        coverage = np.asarray(obs["coverage"], dtype=float)
        scores = np.asarray(obs["max_score"], dtype=float)
        if self._threshold:
            scores = scores / self._threshold
        flagged = np.asarray(obs["flagged"], dtype=float)
        table = np.zeros((self.n_actions, self.n_features), dtype=np.float32)
        c = g.component
        table[:k, 0] = gain / max(gain.max(), 1.0)
        table[:k, 1] = 10.0 * gain / n_samples
        table[:k, 2] = g.travel_time(np.asarray(obs["qpos"], float)) / 60.0
        table[:k, 3] = g.standoff / 5.0
        table[:k, 4] = coverage[c]
        table[:k, 5] = scores[c]
        table[:k, 6] = flagged[c]
        table[:k, 7] = seen_by / np.maximum(total_by, 1.0)
        table[:k, 8] = _normalised(GreedyPolicy.utility(self._planner, obs, visited))
        relook = self._planner.relook_gain()
        table[:k, 9] = _normalised(self._planner.utility(obs, visited, relook))
        table[:k, 10] = np.where(visited, 0.0, relook)
        table[:k, AVAILABLE] = ~visited
        if self._prior_planner is not None:
            table[:k, -1] = _normalised(self._prior_planner.utility(obs, visited))
        n_comp = max(int(mask.sum()), 1)
        evidence_map: Any = self.env.unwrapped.evidence_map  # type: ignore[attr-defined]
        detections = candidates = 0
        if evidence_map is not None:
            for cand in evidence_map.candidates(16):
                detections += cand.id >= 0
                candidates += cand.id < 0 and cand.evidence > 0
        glob = np.array(
            [
                float(np.asarray(obs["scans_left"]).ravel()[0]) / self.budget,
                float(coverage[mask].mean()) if mask.any() else 0.0,
                float(flagged[mask].sum()) / n_comp,
                detections / 4.0,
                candidates / 16.0,
            ],
            dtype=np.float32,
        )
        return {
            "viewpoints": np.clip(table, 0.0, FEATURE_CLIP),
            "global": np.clip(glob, 0.0, FEATURE_CLIP),
        }


def _normalised(utility: np.ndarray) -> np.ndarray:
    """A planner's (K,) utility over its largest, 0 where it is -inf (visited, or not
    expanded by the lookahead) or where every viewpoint has none."""
    finite = np.where(np.isfinite(utility), utility, 0.0)
    return finite / max(float(finite.max()), 1e-9)
