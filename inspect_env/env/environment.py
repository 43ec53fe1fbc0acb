"""``InspectStation-v1``: find damage on a mock space station with an arm-mounted LiDAR."""

from __future__ import annotations

import os
import sys
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import mujoco
import numpy as np

from inspect_env.env.actions import action_space, joint_action, viewpoint_action
from inspect_env.env.config import RANDOM_STATION, InspectStationConfig
from inspect_env.env.coverage import Coverage
from inspect_env.env.detectors import (
    MIN_DETECTOR_POINTS,
    Segment,
    SegmentDetector,
    SegmentScore,
    resolve_detector,
    split_segments,
)
from inspect_env.env.evidence import Detection, EvidenceMap
from inspect_env.env.fused_cloud import FusedCloud, ScanLog
from inspect_env.env.ground_truth import FindabilityCache, SiteFindability, scan_every_viewpoint
from inspect_env.env.heap import release_episode
from inspect_env.env.motion import (
    JOINT_SPEEDS,
    path_time,
    path_travel,
    segment_is_free,
    travel_times,
)
from inspect_env.env.observation import (
    MAX_DETECTIONS_BOUND,
    MAX_SCORE_BOUND,
    candidate_observation,
    observation_space,
    point_observation,
)
from inspect_env.env.registration import register_scan
from inspect_env.env.scanning import Scanner
from inspect_env.env.second_look import SecondLook
from inspect_env.env.task import FindingTally
from inspect_env.env.viewpoint_library import ViewpointLibrary, get_library
from inspect_env.kinematics import arm_joint_limits
from inspect_env.layout import Layout, load_layout
from inspect_env.lidar import Lidar, Scan
from inspect_env.procedural import random_layout
from inspect_env.station import SURFACE_DENSITY, Station, build_station, surface_samples

if TYPE_CHECKING:
    from detector.scan_scoring import ScanScore
    from inspect_env.env.frames import EnvFrames

VISITED_DISTANCE = 0.25
"""Joint mode: a scan visits a library viewpoint when the sensor is this close to it, metres,"""
VISITED_ANGLE = np.radians(10.0)
"""... and its boresight within this angle of the viewpoint's."""

REWARD_TERMS = ("found", "false_alarm", "motion", "scan", "collision")


class InspectStationEnv(gym.Env):
    """Find damage on a mock space station with a 7-DoF arm carrying a LiDAR.

    Description
    -----------
    A Canadarm-like arm stands on a station built from cubes, cylinders, cones and pyramids,
    some of whose surfaces carry crater damage. Each step moves the arm, takes one LiDAR scan,
    splits it into per-component segments and scores them with a damage detector; every
    return's damage evidence is fused into one world-frame evidence map of the station
    (:mod:`inspect_env.env.evidence`), whose clusters of strong evidence are the detections.
    A site is found when a detection lies on it (:mod:`inspect_env.env.task`). The episode
    rewards finding damage quickly and without false alarms.

    Action Space
    ------------
    ``action_mode="viewpoint"`` (default): ``Discrete(n_viewpoints)``, an index into the
    layout's viewpoint library (``env.unwrapped.viewpoints``); the arm moves straight in joint
    space, or through the home pose when the straight move would collide.
    ``action_mode="joint"``: ``Box(-1, 1, (7,), float32)``, joint deltas in units of
    ``joint_step`` radians (joint order: shoulder roll, yaw, pitch, elbow pitch, wrist pitch,
    yaw, roll), clipped to the joint limits; a move that would collide is refused.

    Observation Space
    -----------------
    ``Dict``: ``qpos`` (7,) joint angles (rad); ``coverage`` (max_components,) fraction of each
    component's surface seen; ``max_score`` (max_components,) highest segment score so far;
    ``flagged`` (max_components,) segment flagged at least once; ``map_seen``
    (max_components,) fraction of each component's area the map holds cells of (seen at the
    map's resolution); ``max_evidence`` (max_components,) the strongest fused cell evidence,
    log-odds / ``evidence.clamp`` in [0, 1]; ``open_detections`` (max_components,) detections
    reported; ``component_mask`` (max_components,) real components; ``visited``
    (n_viewpoints,) viewpoints scanned from; ``scans_left`` (1,).
    ``obs_mode="pointcloud"`` adds ``points`` (obs_points, 3), the last scan in the sensor frame,
    and ``points_mask`` (obs_points,). ``obs_mode="map"`` adds ``candidates``
    (evidence.candidates, 6), the strongest clusters of positive evidence (columns
    :data:`~inspect_env.env.observation.CANDIDATE_FIELDS`: centre in the arm-base frame,
    confidence, scans, reported), and ``candidates_mask``. Nothing comes from ground truth.

    Rewards
    -------
    ``reward = found + false_alarm + motion + scan + collision`` with
    ``found = reward_found * new sites found``,
    ``false_alarm = -reward_false_alarm * new false alarms`` (a detection matching no site,
    paid once when first reported; ``finding="segment"``: a flagged segment without damage),
    ``motion = -reward_motion * motion time (s)``, ``scan = -reward_scan`` and
    ``collision = -reward_collision * refused moves``; each term as it entered the reward is in
    ``info["reward_components"]``.

    Starting State
    --------------
    The arm at its home pose; a new damage draw (and in ``station="random"`` a new station)
    from the reset's seed.

    Episode End
    -----------
    Termination: every damage site found (``info["status"] == "all_found"``; never with 0
    sites). Truncation: ``scan_budget`` scans taken (``"budget"``).

    Arguments
    ---------
    The fields of :class:`~inspect_env.env.config.InspectStationConfig`, as keyword arguments
    or as ``config=``; plus ``render_mode`` (``"rgb_array"`` or ``"human"``).

    Version History
    ---------------
    v1: damage is found on the fused evidence map (``finding="map"``), ``info["detections"]``,
    map entries in the observation, ``obs_mode="map"``.
    v0 (deprecated): the per-scan segment rule (``finding="segment"``); still registered.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 4}

    def __init__(
        self,
        config: InspectStationConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        self.config = cfg = InspectStationConfig.from_kwargs(config, **overrides)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode is {render_mode!r}; allowed: None, "
                f"{', '.join(self.metadata['render_modes'])}"
            )
        self.render_mode = render_mode
        if not _has_display():  # what this machine can show: no viewer without a display
            self.metadata = {**self.metadata, "render_modes": ["rgb_array"]}
        self.joint_speeds = JOINT_SPEEDS.copy()
        """(7,) joint speeds, rad/s, in :data:`~inspect_env.kinematics.ARM_JOINTS` order."""
        self._lidar = Lidar(cfg.lidar)
        self._detector = resolve_detector(
            cfg.detector,
            cfg.min_site_returns,
            cfg.lidar.range_noise,
            cfg.nominal_sigmas,
            cfg.detector_threads,
            cfg.detector_device,
            cfg.detector_chunk_points,
            cfg.detector_resamples,
            cfg.detector_resample_gate,
        )
        self._second_look_model = _second_look_model(cfg.second_look, cfg.detector_device)
        self._min_points = max(cfg.min_segment_points, self._detector.min_points)
        self._independent = bool(self._detector.independent_returns)
        self._findability = FindabilityCache()
        self._resets = 0
        self._lower, self._upper = arm_joint_limits()
        self.action_space = action_space(cfg)
        self.observation_space = observation_space(cfg, self._lower, self._upper)

        self.layout: Layout | None = None
        self.library: ViewpointLibrary | None = None
        self.station: Station | None = None
        self.last_scan: Scan | None = None
        self._scan_log = ScanLog()
        self.last_point_evidence: np.ndarray | None = None
        """Per return of ``last_scan``: detector point score / the detector's point scale
        (1 = full evidence of damage), NaN where the segment was not scored."""
        self.last_point_depths: np.ndarray | None = None
        """Per return of ``last_scan``: the detector's depth residual, metres (NaN: none)."""
        self.last_point_log_odds: np.ndarray | None = None
        """Per return of ``last_scan``: the detector's log-odds of damage, what the map fused
        (0 where the segment was not scored)."""
        self.evidence_map: EvidenceMap | None = None
        """The episode's fused evidence map (:class:`~inspect_env.env.evidence.EvidenceMap`)."""
        self.last_waypoints: list[np.ndarray] = []
        self.seen: np.ndarray | None = None
        """(S,) bool: the surface samples (:attr:`sample_component` order) some scan of the
        episode has seen (ground truth, as ``info["coverage"]``)."""
        self.episode_seed: int | None = None
        self._renderer: EnvFrames | None = None
        self._viewer: Any = None  # mujoco.viewer.Handle (mujoco ships no types)
        if cfg.station != RANDOM_STATION:
            self._set_layout(load_layout(cfg.station))

    # ------------------------------------------------------------------ geometry attributes
    def _set_layout(self, layout: Layout) -> None:
        cfg = self.config
        if len(layout.components) > cfg.max_components:
            raise ValueError(
                f"station {layout.name!r} has {len(layout.components)} components, more than "
                f"InspectStationConfig.max_components={cfg.max_components}; raise max_components"
            )
        self.layout = layout
        self.library = get_library(
            layout,
            cfg.n_viewpoints,
            cfg.viewpoint_standoffs,
            cfg.lidar,
            disk=cfg.viewpoint_cache == "disk",
        )
        self._coverage = Coverage(surface_samples(layout))
        self._scanner = Scanner(self._lidar, self._coverage)
        self._sample_counts = np.bincount(
            self._coverage.sample_component, minlength=len(layout.components)
        )
        self._areas = np.maximum(self._sample_counts, 1) / SURFACE_DENSITY  # visible m^2

    @property
    def viewpoints(self):
        """The viewpoint library: entries with ``qpos``, ``position``, ``look_at``, ``component``,
        ``standoff`` (see :class:`~inspect_env.env.viewpoint_library.Viewpoint`)."""
        return None if self.library is None else self.library.viewpoints

    @property
    def visibility(self) -> np.ndarray | None:
        """(K, S) bool: surface samples each viewpoint sees on the undamaged layout."""
        return None if self.library is None else self.library.visibility

    @property
    def sample_component(self) -> np.ndarray | None:
        """(S,) component index of each ground-truth surface sample."""
        return None if self.layout is None else self._coverage.sample_component

    @property
    def component_names(self) -> tuple[str, ...]:
        """Names of the station's components, in index order."""
        return () if self.layout is None else tuple(self.layout.component_names)

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(7,) lower and (7,) upper joint limits, radians (the ``qpos`` observation's bounds)."""
        return self._lower.copy(), self._upper.copy()

    def travel_times(self, q_from: np.ndarray | None = None) -> np.ndarray:
        """(K,) seconds to move straight in joint space from ``q_from`` (default: the arm now)
        to every library viewpoint (:func:`~inspect_env.env.motion.travel_times`)."""
        if self.library is None or (q_from is None and self.station is None):
            raise RuntimeError("call reset() before travel_times()")
        if q_from is not None:
            q = np.asarray(q_from, dtype=np.float64)
        else:
            assert self.station is not None  # checked above
            q = self.station.arm_q
        return travel_times(q, self.library.qpos, self.joint_speeds)

    # ------------------------------------------------------------------ reset / step
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode. ``options={"episode_seed": s}`` replays the episode drawn with
        ``s`` (``info["episode_seed"]`` of any reset), whatever the generator's state."""
        super().reset(seed=seed)
        self._resets += 1
        release_episode(self._resets)  # the last episode's cycles and pages (inspect_env.env.heap)
        cfg = self.config
        episode_seed = (options or {}).get("episode_seed")
        if episode_seed is None:
            episode_seed = int(self.np_random.integers(2**62))
        if not isinstance(episode_seed, int | np.integer) or isinstance(episode_seed, bool):
            raise ValueError(
                f"options['episode_seed'] must be an integer (an info['episode_seed']), "
                f"got {episode_seed!r}"
            )
        if episode_seed < 0:
            raise ValueError(f"options['episode_seed'] must be >= 0, got {episode_seed}")
        self.episode_seed = int(episode_seed)
        rng = np.random.default_rng(self.episode_seed)
        if cfg.station == RANDOM_STATION:
            self._set_layout(random_layout(rng, name=f"random-{self.episode_seed}"))
        assert self.layout is not None  # set by __init__ or just above
        self.station = build_station(self.layout, cfg.damage, seed=int(rng.integers(2**31)))
        self._rng = rng
        n = len(self.layout.components)
        self.seen = np.zeros(self._coverage.n_samples, dtype=bool)
        self._max_score = np.zeros(cfg.max_components, dtype=np.float32)
        self._flagged = np.zeros(cfg.max_components, dtype=np.int8)
        self._mask = np.zeros(cfg.max_components, dtype=np.int8)
        self._mask[:n] = 1
        self._visited = np.zeros(cfg.n_viewpoints, dtype=np.int8)
        self._scans = 0
        self._tally = FindingTally(
            self.station.sites, cfg.evidence.match_tolerance, cfg.min_site_returns
        )
        self.evidence_map = EvidenceMap.for_detector(cfg.evidence, self._detector)
        if self._second_look_model is not None:
            self.evidence_map.verifier = SecondLook(
                self._second_look_model,
                cfg.second_look_threshold,
                self._scan_log,
                cfg.second_look_radius,
            )
        self._base_position, self._base_rotation = self._arm_base_pose()
        self._at = -1  # library viewpoint the arm is at (-1: home / elsewhere)
        self._done = False
        self.last_scan = None
        self._scan_log.clear()
        self.last_point_evidence = None
        self.last_point_log_odds = None
        self.last_point_depths = None
        self.last_waypoints = [self.station.arm_q]
        info = self._info(_empty_step(), "running")
        info["episode_seed"] = self.episode_seed
        if self.render_mode == "human":
            self.render()
        return self._observation(), info

    def step(self, action: Any):
        if self.station is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode is over (terminated or truncated); call reset()")
        cfg, station = self.config, self.station
        move = self._move(action)  # validates the action; changes nothing
        q_before, rng_state = station.arm_q, self._rng.bit_generator.state
        try:
            scan, seen, segments, scores = self._scan_and_score(move)
        except BaseException:
            # nothing of the episode has changed but the arm and the noise generator: put
            # them back so a failed step (a detector that raises) can be retried as it was
            station.set_arm(q_before)
            self._rng.bit_generator.state = rng_state
            raise
        self.last_waypoints = move["waypoints"]
        k = move["viewpoint"]
        if k is not None:
            self._at = k
        assert self.seen is not None  # set by reset()
        self.seen[seen] = True
        self.last_scan = scan
        self._scans += 1
        self._fuse(scan, segments, scores)
        result = self._judge_segments(scan, segments, scores)
        map_result = self._judge_map()
        if cfg.finding == "map":
            result.update(map_result)
        self._mark_visited(k)

        step = {**move, **result}
        terms = {
            "found": cfg.reward_found * len(result["new_found"]),
            "false_alarm": 0.0 - cfg.reward_false_alarm * len(result["new_false_alarms"]),
            "motion": 0.0 - cfg.reward_motion * move["motion_time"],
            "scan": 0.0 - cfg.reward_scan,
            "collision": 0.0 - cfg.reward_collision * float(move["collided"]),
        }
        step["reward_components"] = terms
        reward = float(sum(terms.values()))
        terminated = self._tally.all_found(cfg.finding)
        truncated = not terminated and self._scans >= cfg.scan_budget
        status = "all_found" if terminated else "budget" if truncated else "running"
        self._done = terminated or truncated
        info = self._info(step, status)
        if self.render_mode == "human":
            self.render()
        return self._observation(), reward, terminated, truncated, info

    def _scan_and_score(self, move: dict[str, Any]):
        """Apply ``move``, scan, register and score: (scan, samples seen, segments, scores)."""
        station, cfg, lib, evidence_map = self.station, self.config, self.library, self.evidence_map
        assert station is not None and lib is not None and evidence_map is not None  # reset()
        station.set_arm(move["waypoints"][-1])
        k = move["viewpoint"]
        if k is None:
            scan, seen = self._scanner.scan(station, self._rng)
        else:
            scan, seen = self._scanner.scan(
                station, self._rng, lib.nominal_hits(k), lib.nominal_samples(k)
            )
        if cfg.evidence.registration:
            scan = register_scan(scan, evidence_map)
        segments = [s for s in split_segments(scan) if len(s) >= self._min_points]
        return scan, seen, segments, self._detector.score_segments(station, scan, segments)

    def site_best_returns(self) -> np.ndarray:
        """(n_sites,) the most returns any library viewpoint's noise-free scan puts on each
        damage site of the episode.

        Ground truth, for evaluation, never for policies. A scan from every library viewpoint
        (about 0.3 s, :mod:`inspect_env.env.ground_truth`), kept per episode seed: a comparison
        replays the same episodes once per policy. The arm and the episode's state are left as
        they were.
        """
        return self._site_findability().best_returns.copy()

    def _site_findability(self) -> SiteFindability:
        station, library, seed = self.station, self.library, self.episode_seed
        if station is None:
            raise RuntimeError("call reset() before site_best_returns() or findable_sites()")
        assert library is not None and seed is not None  # set with the station by reset()
        cfg = self.config
        return self._findability.get(
            seed,
            lambda: scan_every_viewpoint(
                station, library, self._scanner, cfg.evidence, cfg.min_site_returns
            ),
        )

    def findable_sites(self, finding: str | None = None) -> np.ndarray:
        """Ids of the damage sites a perfect detector could find from the library, whatever
        the budget, under the finding rule (default: the env's).

        ``"map"``: the oracle's point labels from every library viewpoint's noise-free scan,
        fused in one evidence map, give a detection on the site. ``"segment"``: some library
        viewpoint's noise-free scan puts ``min_site_returns`` returns on it (see
        :meth:`site_best_returns`). Ground truth, for evaluation only.
        """
        rule = finding or self.config.finding
        return self._site_findability().findable(rule, self.config.min_site_returns)

    def _move(self, action: Any) -> dict[str, Any]:
        """Validate ``action`` and plan the arm's move (not yet applied)."""
        cfg, station = self.config, self.station
        assert station is not None and self.library is not None  # set by reset()
        q_now = station.arm_q
        if cfg.action_mode == "viewpoint":
            k = viewpoint_action(action, cfg.n_viewpoints)
            waypoints = self.library.path(station, self._at, k)
            waypoints = [q_now, *waypoints[1:]]
            collided = False
        else:
            delta = joint_action(action)
            target = np.clip(q_now + cfg.joint_step * delta, self._lower, self._upper)
            collided = not segment_is_free(station, q_now, target)
            waypoints = [q_now] if collided else [q_now, target]
            k = None
        return {
            "viewpoint": k,
            "waypoints": waypoints,
            "collided": collided,
            "motion_time": path_time(waypoints),
            "joint_travel": path_travel(waypoints),
        }

    @property
    def detector(self) -> SegmentDetector:
        """The detector scoring this env's segments (``name``, ``threshold``, ...)."""
        return self._detector

    def _fuse(self, scan: Scan, segments: list[Segment], scores: list[SegmentScore]) -> None:
        """Put the scan's returns and their evidence into the map (the reported pose, or the
        registered one)."""
        n = len(scan)
        log_odds = np.zeros(n, dtype=np.float64)
        depths = np.full(n, np.nan, dtype=np.float32)
        evidence = np.full(n, np.nan, dtype=np.float32)
        scale = self._detector.point_scale
        for segment, score in zip(segments, scores, strict=True):
            log_odds[segment.index] = score.point_log_odds
            evidence[segment.index] = score.point_scores / scale
            if score.point_depths is not None:
                depths[segment.index] = score.point_depths
        self.last_point_evidence = evidence
        self.last_point_log_odds = log_odds
        self.last_point_depths = depths
        assert self.evidence_map is not None  # set by reset()
        points = scan.points_reported()
        self._scan_log.add(scan, points)  # first: a second look fuses this scan too
        self.evidence_map.add_scan(points, scan.component_id, log_odds, self._independent, depths)

    def fused_cloud(self, center_world: Any, component_id: int, radius: float = 0.3) -> FusedCloud:
        """The returns of every scan so far on component ``component_id`` within ``radius``
        metres of ``center_world``, placed as the evidence map placed them (reported or
        registered pose); see :mod:`inspect_env.env.fused_cloud`."""
        return self._scan_log.local_cloud(center_world, component_id, radius)

    def rescore(
        self, center_world: Any, component_id: int, radius: float = 0.3, model: Any = None
    ) -> ScanScore:
        """The learned detector's verdict on :meth:`fused_cloud`: a candidate judged again with
        everything the episode has seen of it (per-point probabilities and a cloud score, as
        ``python -m detector score`` gives for a user's scan). Needs a learned detector: the
        env's, or ``model`` (a :class:`detector.Detector`, e.g. one trained on fused clouds)."""
        from detector.scoring import Detector

        if model is None:
            model = getattr(self._detector, "model", None)
        if not isinstance(model, Detector):
            raise ValueError(
                f"rescore needs a learned detector (detector='pointnet' or a checkpoint, or "
                f"model=detector.load(...)); this env's detector is {self._detector.name!r}"
            )
        cloud = self.fused_cloud(center_world, component_id, radius)
        if len(cloud) < MIN_DETECTOR_POINTS:
            raise ValueError(
                f"rescore: {len(cloud)} returns of component {component_id} lie within "
                f"radius={radius} m of {np.round(np.asarray(center_world, float), 3).tolist()}; "
                f"the detector needs {MIN_DETECTOR_POINTS}: scan there first or widen the radius"
            )
        return cloud.score(model)

    def _judge_map(self) -> dict[str, Any]:
        """The map rule: sites found by the detections, detections that match none."""
        assert self.evidence_map is not None  # set by reset()
        detections = self.evidence_map.detections
        centers = np.array([d.center_world for d in detections]).reshape(-1, 3)
        verdict = self._tally.judge_map([d.id for d in detections], centers)
        new_false = [self._detection_info(detections[i]) for i in verdict.false_alarms]
        new_found = [
            self._found_info(site_id, detections[i].confidence, detections[i].id)
            for site_id, i in verdict.found
        ]
        return {"new_found": new_found, "new_false_alarms": new_false}

    def _found_info(self, site_id: int, score: float, detection: int | None) -> dict[str, Any]:
        assert self.station is not None  # set by reset()
        site = self.station.sites[site_id]
        return {
            "site_id": site_id,
            "component": site.component,
            "center_world": [float(x) for x in site.center_world],
            "score": float(score),
            "detection": detection,
        }

    def _detection_info(self, det: Detection) -> dict[str, Any]:
        """A detection as ``info["detections"]`` reports it (no ground truth)."""
        assert self.layout is not None  # a detection comes from an episode
        return {**det.to_dict(), "component": self.layout.component_names[det.component_id]}

    def _judge_segments(
        self, scan: Scan, segments: list[Segment], scores: list[SegmentScore]
    ) -> dict[str, Any]:
        """The segment rule: found sites, false alarms and per-component scores of one scan."""
        assert self.layout is not None  # set by reset()
        names = self.layout.component_names
        new_found, new_false, seg_info, comp_scores = [], [], [], {}
        for segment, score in zip(segments, scores, strict=True):
            c = segment.component_id
            self._max_score[c] = min(max(self._max_score[c], score.score), MAX_SCORE_BOUND)
            seg_info.append(
                {
                    "component": names[c],
                    "n_points": len(segment),
                    "score": float(score.score),
                    "is_damaged": bool(score.is_damaged),
                }
            )
            comp_scores[names[c]] = float(score.score)
            if score.is_damaged:
                self._flagged[c] = 1
            verdict = self._tally.judge_segment(scan.site_id[segment.index], score.is_damaged)
            if verdict.false_alarm:
                new_false.append(names[c])
            new_found += [self._found_info(sid, score.score, None) for sid in verdict.found]
        return {
            "new_found": new_found,
            "new_false_alarms": new_false,
            "segments": seg_info,
            "component_scores": comp_scores,
        }

    def found_site_ids(self, finding: str | None = None) -> list[int]:
        """Ids of the sites found so far under a finding rule (default: the env's); ground
        truth, for evaluation and rendering."""
        return sorted(self._tally.found[finding or self.config.finding])

    def false_alarm_count(self, finding: str | None = None) -> int:
        """False alarms so far under a finding rule (default: the env's)."""
        return self._tally.false_alarms[finding or self.config.finding]

    @property
    def scans_taken(self) -> int:
        """Scans taken so far in the episode."""
        return self._scans

    @property
    def coverage(self) -> float:
        """Fraction of the station's surface samples seen so far."""
        return float(self.seen.mean()) if self.seen is not None else 0.0

    @property
    def detections(self) -> list[dict[str, Any]]:
        """The evidence map's detections now (what a policy would report), strongest first."""
        if self.evidence_map is None:
            return []
        return [self._detection_info(d) for d in self.evidence_map.detections]

    def _mark_visited(self, k: int | None) -> None:
        if k is not None:
            self._visited[k] = 1
            return
        assert self.station is not None and self.library is not None  # set by reset()
        position, rotation = self.station.sensor_pose()
        lib = self.library
        close = np.linalg.norm(lib.positions - position, axis=1) < VISITED_DISTANCE
        aligned = lib.boresights @ rotation[:, 2] > np.cos(VISITED_ANGLE)
        self._visited[close & aligned] = 1

    # ------------------------------------------------------------------ observation / info
    def _observation(self) -> dict[str, np.ndarray]:
        cfg, layout, station = self.config, self.layout, self.station
        assert layout is not None and station is not None and self.seen is not None  # reset()
        assert self.evidence_map is not None  # set by reset()
        n = len(layout.components)
        seen = np.bincount(self._coverage.sample_component[self.seen], minlength=n)
        coverage = np.zeros(cfg.max_components, dtype=np.float32)
        coverage[:n] = seen / np.maximum(self._sample_counts, 1)
        summary = self.evidence_map.component_summary(n)
        res = cfg.evidence.resolution
        map_seen = np.zeros(cfg.max_components, dtype=np.float32)
        map_seen[:n] = np.minimum(1.0, summary["cells"] * res * res / self._areas)
        max_evidence = np.zeros(cfg.max_components, dtype=np.float32)
        max_evidence[:n] = summary["max_log_odds"] / cfg.evidence.clamp
        open_detections = np.zeros(cfg.max_components, dtype=np.float32)
        open_detections[:n] = np.minimum(summary["detections"], MAX_DETECTIONS_BOUND)
        obs = {
            "qpos": station.arm_q.astype(np.float32),
            "coverage": coverage,
            "max_score": self._max_score.copy(),
            "flagged": self._flagged.copy(),
            "map_seen": map_seen,
            "max_evidence": max_evidence,
            "open_detections": open_detections,
            "component_mask": self._mask.copy(),
            "visited": self._visited.copy(),
            "scans_left": np.array([cfg.scan_budget - self._scans], dtype=np.float32),
        }
        if cfg.obs_mode == "pointcloud":
            obs["points"], obs["points_mask"] = point_observation(
                self.last_scan, cfg.obs_points, cfg.lidar.max_range
            )
        if cfg.obs_mode == "map":
            obs["candidates"], obs["candidates_mask"] = candidate_observation(
                self.evidence_map, cfg.evidence.candidates, self._base_position, self._base_rotation
            )
        return obs

    def _arm_base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation (base -> world) of the arm's base body."""
        assert self.station is not None  # set by reset()
        model, data = self.station.model, self.station.data
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "arm_base")
        return data.xpos[body].copy(), data.xmat[body].reshape(3, 3).copy()

    def _info(self, step: dict[str, Any], status: str) -> dict[str, Any]:
        assert self.station is not None  # set by reset()
        position, rotation = self.station.sensor_pose()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rotation.ravel())
        return {
            "reward_components": step["reward_components"],
            "status": status,
            "coverage": self.coverage,
            "found_sites": len(self._tally.found[self.config.finding]),
            "total_sites": len(self.station.sites),
            "false_alarms": self._tally.false_alarms[self.config.finding],
            "by_rule": {
                rule: {"found_sites": len(found), "false_alarms": self._tally.false_alarms[rule]}
                for rule, found in self._tally.found.items()
            },
            "detections": self.detections,
            "component_scores": step["component_scores"],
            "segments": step["segments"],
            "new_found": step["new_found"],
            "new_false_alarms": step["new_false_alarms"],
            "viewpoint": step["viewpoint"],
            "sensor_pose": {"position": position.tolist(), "quaternion": quat.tolist()},
            "joint_travel": float(step["joint_travel"]),
            "motion_time": float(step["motion_time"]),
            "collided": bool(step["collided"]),
        }

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray | None:
        """``rgb_array``: an off-screen frame (H, W, 3) uint8; ``human``: updates the viewer."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        if self.station is None:
            raise RuntimeError("call reset() before render()")
        if self.render_mode == "human":
            self._render_human()
            return None
        from inspect_env.env.frames import EnvFrames, caption, detection_marks

        if self._renderer is None:
            self._renderer = EnvFrames(self.config.render_width, self.config.render_height)
        station, scan, found = self.station, self.last_scan, self.found_site_ids()
        return self._renderer.draw(
            station,
            self.config.lidar,
            None if scan is None else scan.points_world,
            self.last_point_evidence,
            [station.sites[i] for i in found],
            detection_marks(self.detections),
            caption(
                self.scans_taken,
                self.config.scan_budget,
                len(found),
                len(station.sites),
                len(self.detections),
                self.coverage,
            ),
        )

    def _render_human(self) -> None:
        if not _has_display():
            raise RuntimeError(
                "render_mode='human' opens the MuJoCo viewer and needs a display, but none is "
                "available (DISPLAY is not set); use render_mode='rgb_array' for off-screen frames"
            )
        import mujoco.viewer

        assert self.station is not None  # render() checks it
        if self._viewer is None:
            self._viewer = mujoco.viewer.launch_passive(self.station.model, self.station.data)
        self._viewer.sync()

    def close(self) -> None:
        if self.library is not None:
            self.library.save_paths()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        state["_viewer"] = None
        return state


def _empty_step() -> dict[str, Any]:
    return {
        "reward_components": dict.fromkeys(REWARD_TERMS, 0.0),
        "component_scores": {},
        "segments": [],
        "new_found": [],
        "new_false_alarms": [],
        "viewpoint": None,
        "joint_travel": 0.0,
        "motion_time": 0.0,
        "collided": False,
    }


def _has_display() -> bool:
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _second_look_model(value: str | None, device: str) -> Any:
    """The detector ``InspectStationConfig.second_look`` names, loaded (None: off)."""
    if value is None:
        return None
    import detector

    return detector.load(detector.SHIPPED_FUSED_MODEL if value == "fused" else value, device)
