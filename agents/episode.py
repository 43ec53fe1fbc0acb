"""Run one policy for one episode and keep what happened, scan by scan."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from agents.policies.base import Policy
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.evidence import EvidenceConfig


@dataclass(frozen=True)
class StepRecord:
    """One scan: the action, where the sensor was, what the detector said, what was found."""

    scan: int
    action: Any
    viewpoint: int | None
    qpos: list[float]
    sensor_pose: dict
    reward: float
    reward_components: dict[str, float]
    coverage: float
    found_sites: int
    false_alarms: int
    segments: list[dict]
    new_found: list[dict]
    new_false_alarms: list
    """Segment rule: component names; map rule: the detections (dicts) judged false."""
    detections: list[dict]
    """The evidence map's detections after this scan (``info["detections"]``)."""
    by_rule: dict
    """Found sites and false alarms so far under each finding rule (``info["by_rule"]``)."""
    joint_travel: float
    motion_time: float
    collided: bool
    status: str


@dataclass(frozen=True)
class EpisodeRecord:
    """A whole episode: the policy, the station, every scan, and what the policy reported."""

    policy: str
    seed: int
    station: str
    components: tuple[str, ...]
    total_sites: int
    budget: int
    steps: list[StepRecord] = field(repr=False)
    reported: list[str] | None = None
    """Components the policy itself reports as damaged (None: every flagged component)."""
    findable_sites: tuple[int, ...] | None = None
    """Ids of the sites some library viewpoint can find (``env.findable_sites()``; ground
    truth, read after the episode), or None where the env does not say."""
    site_centers: tuple[tuple[float, float, float], ...] = ()
    """Ground truth, for the evaluator: every site's centre (world, metres) ..."""
    site_radii: tuple[float, ...] = ()
    """... and radius."""
    match_tolerance: float = EvidenceConfig.match_tolerance
    """The env's ``evidence.match_tolerance``: how far beyond its radius a site is matched."""
    finding: str = InspectStationConfig.finding
    """The env's finding rule."""

    @property
    def scans(self) -> int:
        return len(self.steps)

    def found_curve(self) -> np.ndarray:
        """(budget + 1,) sites found after 0, 1, ... budget scans (held after the episode ends)."""
        return _held([0] + [s.found_sites for s in self.steps], self.budget)

    def coverage_curve(self) -> np.ndarray:
        """(budget + 1,) station coverage after 0, 1, ... budget scans."""
        return _held([0.0] + [s.coverage for s in self.steps], self.budget)

    @property
    def arm_travel(self) -> float:
        """Total joint travel, radians."""
        return float(sum(s.joint_travel for s in self.steps))

    @property
    def motion_time(self) -> float:
        """Total arm motion time, seconds."""
        return float(sum(s.motion_time for s in self.steps))

    @property
    def false_alarms(self) -> int:
        return self.steps[-1].false_alarms if self.steps else 0

    def found_curve_by_rule(self, rule: str) -> np.ndarray:
        """(budget + 1,) sites found after each scan under a finding rule."""
        counts = [s.by_rule.get(rule, {}).get("found_sites", 0) for s in self.steps]
        return _held([0, *counts], self.budget)

    @property
    def detections(self) -> list[dict]:
        """The detections after the last scan."""
        return self.steps[-1].detections if self.steps else []

    @property
    def found_sites(self) -> int:
        return self.steps[-1].found_sites if self.steps else 0

    @property
    def found_site_ids(self) -> set[int]:
        """Ids of the sites found in the episode."""
        return {int(f["site_id"]) for s in self.steps for f in s.new_found}


def _held(values: list, budget: int) -> np.ndarray:
    out = np.asarray(values, dtype=float)[: budget + 1]
    if len(out) < budget + 1:
        out = np.concatenate([out, np.full(budget + 1 - len(out), out[-1])])
    return out


def _xyz(point) -> tuple[float, float, float]:
    """A point (3,) as a tuple of three floats."""
    x, y, z = (float(v) for v in point)
    return x, y, z


def run_episode(
    env: gym.Env,
    policy: Policy,
    seed: int,
    show_progress: bool = False,
    options: dict | None = None,
) -> EpisodeRecord:
    """Reset ``env`` with ``seed``, run ``policy`` until the episode ends, return the record.

    Parameters
    ----------
    env
        An ``InspectStation-v1`` env (possibly wrapped).
    policy
        Any :class:`agents.policies.Policy`; it is reset with the same seed.
    seed
        Episode seed (station, damage, noise, and the policy's own generator).
    show_progress
        Show a progress bar over the scan budget.
    options
        Passed to ``env.reset``.
    """
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(env, seed=seed)
    base: Any = env.unwrapped
    budget = int(base.config.scan_budget)
    steps: list[StepRecord] = []
    bar = tqdm(total=budget, desc=f"survey ({policy.name})", unit="scan", disable=not show_progress)
    done = False
    while not done:
        action = policy.act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        policy.observe(obs, info)
        record = _step_record(len(steps) + 1, action, obs, float(reward), info)
        steps.append(record)
        bar.update(1)
        bar.set_postfix(
            found=f"{info['found_sites']}/{info['total_sites']}", cov=f"{info['coverage']:.2f}"
        )
        done = bool(terminated or truncated)
    bar.close()
    reported = getattr(policy, "reported", None)
    findable = getattr(base, "findable_sites", None)
    sites = base.station.sites
    return EpisodeRecord(
        policy=policy.name,
        seed=seed,
        station=str(getattr(base.layout, "name", base.config.station)),
        components=tuple(base.component_names),
        total_sites=int(info["total_sites"]),
        budget=budget,
        steps=steps,
        reported=reported() if callable(reported) else None,
        findable_sites=tuple(int(i) for i in findable()) if callable(findable) else None,
        site_centers=tuple(_xyz(s.center_world) for s in sites),
        site_radii=tuple(float(s.radius) for s in sites),
        match_tolerance=float(base.config.evidence.match_tolerance),
        finding=str(base.config.finding),
    )


def _step_record(scan: int, action, obs, reward: float, info: dict) -> StepRecord:
    act = action.tolist() if isinstance(action, np.ndarray) else int(action)
    return StepRecord(
        scan=scan,
        action=act,
        viewpoint=None if info.get("viewpoint") is None else int(info["viewpoint"]),
        qpos=[float(v) for v in np.asarray(obs["qpos"]).ravel()],
        sensor_pose=_plain(info["sensor_pose"]),
        reward=reward,
        reward_components={k: float(v) for k, v in info["reward_components"].items()},
        coverage=float(info["coverage"]),
        found_sites=int(info["found_sites"]),
        false_alarms=int(info["false_alarms"]),
        segments=[_plain(s) for s in info["segments"]],
        new_found=[_plain(s) for s in info["new_found"]],
        new_false_alarms=[_plain(c) for c in info["new_false_alarms"]],
        detections=[_plain(d) for d in info.get("detections", [])],
        by_rule=_plain(info.get("by_rule", {})),
        joint_travel=float(info["joint_travel"]),
        motion_time=float(info["motion_time"]),
        collided=bool(info["collided"]),
        status=str(info["status"]),
    )


def _plain(value):
    """``value`` with numpy scalars and arrays turned into JSON-ready Python objects."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
