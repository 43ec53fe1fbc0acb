"""The environment's one config dataclass: every option of ``InspectStation-v1``, validated.

Every field is also a ``gym.make("InspectStation-v1", ...)`` keyword argument. A bad value
raises ``ValueError`` naming the field and the allowed values.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from detector.device import DEFAULT_DEVICE, resolve_device
from detector.validation import check_choice, check_int, check_real, is_real
from inspect_env.damage import TIERS, DamageConfig
from inspect_env.env.detectors import DETECTOR_NAMES
from inspect_env.env.evidence import EvidenceConfig
from inspect_env.env.task import FINDING_RULES, MIN_SITE_RETURNS
from inspect_env.layout import shipped_layouts
from inspect_env.lidar import LidarConfig

ACTION_MODES = ("viewpoint", "joint")
OBS_MODES = ("state", "pointcloud", "map")
VIEWPOINT_CACHES = ("disk", "memory")
RANDOM_STATION = "random"
_OWNER = "InspectStationConfig"


@dataclass(frozen=True)
class InspectStationConfig:
    """All options of ``InspectStation-v1`` (see ``docs/environment.md`` for each field)."""

    station: str = "gateway-mock"
    """A shipped layout name, a path to a layout JSON file, or ``"random"`` (a new procedural
    station at every reset)."""
    damage_sites: int | tuple[int, int] = (1, 4)
    """Damage sites per episode, or an inclusive (lo, hi) range drawn per reset; 0 allowed."""
    damage_tier: str = "medium"
    """Damage size tier: easy, medium or hard."""
    lidar: LidarConfig = field(default_factory=LidarConfig)
    """The LiDAR (a :class:`~inspect_env.lidar.LidarConfig` or a dict of its fields)."""
    detector: Any = "pointnet"
    """``"pointnet"`` (the shipped model), ``"raster"`` (the shipped raster scorer, which judges
    each return against its neighbours in the scan's range image), ``"oracle"``,
    ``"nominal"``, a checkpoint path (either kind), or an object with the detector protocol's
    ``score_batch``."""
    scan_budget: int = 20
    """Scans per episode (one per step); the episode is truncated when they are spent."""
    action_mode: str = "viewpoint"
    """``"viewpoint"``: Discrete(n_viewpoints) over the library; ``"joint"``: Box(7) deltas."""
    obs_mode: str = "state"
    """``"state"``; ``"pointcloud"`` adds the last scan as a fixed-size cloud; ``"map"`` adds
    the evidence map's strongest candidate clusters as a fixed-size, masked table."""
    finding: str = "map"
    """When a site counts as found: ``"map"`` (a detection of the fused evidence map lies on
    it) or ``"segment"`` (``v0``'s rule: one scan's flagged segment puts ``min_site_returns``
    returns on it); see :mod:`inspect_env.env.task`."""
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)
    """The evidence map (an :class:`~inspect_env.env.evidence.EvidenceConfig` or a dict of
    its fields): cell size, thresholds, match tolerance, registration."""
    max_components: int = 16
    """Length of the per-component observation entries (padded, with a mask)."""
    n_viewpoints: int = 96
    """K, the size of the viewpoint library (and of the Discrete action space)."""
    viewpoint_standoffs: tuple[float, ...] = (2.0, 3.5, 5.0)
    """Sensor-to-surface distances of the library's viewpoints, metres."""
    viewpoint_cache: str = "disk"
    """Where viewpoint libraries are kept: ``"disk"`` (under ``$INSPECT_ENV_CACHE``, shared
    by processes and runs) or ``"memory"`` (this process only). A library's ideal scans take
    about 60 MB on disk once a planner has read every viewpoint's view, so ``station="random"``
    runs that draw a new layout at every reset (training) should use ``"memory"``."""
    joint_step: float = 0.2
    """Joint mode: radians per unit of action (the largest move of a joint per step)."""
    obs_points: int = 1024
    """Pointcloud mode: N, the number of points of the observed cloud."""
    min_site_returns: int = MIN_SITE_RETURNS
    """``finding="segment"``: returns a damage site needs in one scan to be found (with a
    flagged segment)."""
    min_segment_points: int = 16
    """Segments with fewer returns are not scored (the learned detector needs 16)."""
    nominal_sigmas: float = 4.0
    """The nominal detector's threshold in units of the LiDAR range noise (plus 0.5 mm)."""
    detector_threads: int = 1
    """torch threads while a learned detector scores a step's segments. 1 is the robust choice
    where other processes share the cores (vector envs, training); 2 make ``detector.pt``
    faster on an idle 2-core machine and the raster scorer slower (its images are too small
    to split; ``python -m inspect_env bench-env`` measures both)."""
    detector_chunk_points: int | None = None
    """A learned detector of the shipped kind scores each segment in spatial chunks of at
    most this many returns (:func:`detector.scan_scoring.score_in_chunks`): None, its
    checkpoint's ``map_chunk_points`` or ``detector.scan_scoring.SEGMENT_CHUNK_POINTS``
    (2,048); 0, whole segments (2.2x faster, blunter point scores)."""
    detector_resamples: int | None = None
    """A learned detector of the shipped kind scores each chunk from this many canonical
    resamples (``detector.scoring.ScoringConfig.resamples``; the cost grows with it): None,
    its checkpoint's ``map_resamples``, else the detector's own setting."""
    detector_resample_gate: float | None = None
    """Only chunks whose first resample gives a return at least this raw point logit get the
    other resamples (``detector.scoring.ScoringConfig.resample_gate``): None, its
    checkpoint's ``map_resample_gate``, else the detector's own setting (a gate far below any
    logit, such as -1e9, gives every chunk every resample)."""
    detector_device: str = DEFAULT_DEVICE
    """Where a learned detector named by ``detector`` runs: ``auto`` (CUDA where torch sees a
    GPU, else CPU), ``cpu`` or ``cuda``."""
    second_look: str | None = None
    """A detector that judges each cluster again on its fused cloud before the map reports it
    (:mod:`inspect_env.env.second_look`): ``"fused"`` (the shipped model trained on fused
    clouds), a checkpoint path, or None (off: the map reports what its evidence says)."""
    second_look_threshold: float = 0.4
    """Fused-cloud score at which the second look lets a cluster be reported (chosen on the
    validation stations for the shipped ``"fused"`` model)."""
    second_look_radius: float = 0.3
    """Metres around a cluster's centre that its fused cloud spans."""
    reward_found: float = 1.0
    """Reward per damage site found."""
    reward_false_alarm: float = 0.25
    """Penalty per false alarm: a detection matching no site (``finding="segment"``: a
    flagged segment without damage)."""
    reward_motion: float = 0.001
    """Penalty per second of arm motion (a 20-scan survey moves for about 300 s: 0.3, against
    1 per site found; at 0.005 motion outweighed the finds and PPO learned to stay still,
    ``assets/agents/README.md``)."""
    reward_scan: float = 0.01
    """Penalty per scan."""
    reward_collision: float = 0.1
    """Penalty per refused (colliding) move."""
    render_width: int = 640
    """Width of ``render()``'s frames, pixels."""
    render_height: int = 480
    """Height of ``render()``'s frames, pixels."""

    def __post_init__(self) -> None:
        for name, kind in (("lidar", LidarConfig), ("evidence", EvidenceConfig)):
            value = getattr(self, name)
            if isinstance(value, dict):
                _check_names(f"{_OWNER}.{name}", value, [f.name for f in fields(kind) if f.init])
                try:
                    object.__setattr__(self, name, kind(**value))
                except (TypeError, ValueError) as error:
                    raise ValueError(f"{_OWNER}.{name}: {error}") from None
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{_OWNER}.{name} must be a {kind.__name__} or a dict of it")
        _check_station(self.station)
        try:
            n_sites = DamageConfig(n_sites=self.damage_sites).n_sites  # a list becomes a tuple
        except ValueError as error:
            raise ValueError(f"InspectStationConfig.damage_sites: {error}") from None
        object.__setattr__(self, "damage_sites", n_sites)
        check_choice(_OWNER, "damage_tier", self.damage_tier, tuple(sorted(TIERS)))
        _check_detector(self.detector)
        _check_second_look(self.second_look)
        check_real(_OWNER, "second_look_threshold", self.second_look_threshold)
        if not 0.0 < self.second_look_threshold < 1.0:
            raise ValueError(
                f"{_OWNER}.second_look_threshold must be in (0, 1), a cloud score, got "
                f"{self.second_look_threshold!r}"
            )
        check_real(_OWNER, "second_look_radius", self.second_look_radius, positive=True)
        resolve_device(self.detector_device, f"{_OWNER}.detector_device")
        check_choice(_OWNER, "action_mode", self.action_mode, ACTION_MODES)
        check_choice(_OWNER, "obs_mode", self.obs_mode, OBS_MODES)
        check_choice(_OWNER, "viewpoint_cache", self.viewpoint_cache, VIEWPOINT_CACHES)
        chunk = self.detector_chunk_points
        if chunk is not None and chunk != 0:
            try:
                check_int(_OWNER, "detector_chunk_points", chunk, 32)
            except ValueError:
                raise ValueError(
                    f"{_OWNER}.detector_chunk_points must be None (the detector's own), 0 "
                    f"(whole segments) or an integer >= 32, got {chunk!r}"
                ) from None
        if self.detector_resamples is not None:
            check_int(_OWNER, "detector_resamples", self.detector_resamples, 1)
        gate = self.detector_resample_gate
        if gate is not None and not is_real(gate):
            raise ValueError(
                f"{_OWNER}.detector_resample_gate must be None (the checkpoint's) or a finite "
                f"number, a raw point logit, got {gate!r}"
            )
        check_choice(_OWNER, "finding", self.finding, FINDING_RULES)
        for name, minimum in (
            ("scan_budget", 1),
            ("max_components", 1),
            ("n_viewpoints", 1),
            ("obs_points", 1),
            ("min_site_returns", 1),
            ("min_segment_points", 1),
            ("detector_threads", 1),
            ("render_width", 16),
            ("render_height", 16),
        ):
            check_int(_OWNER, name, getattr(self, name), minimum)
        standoffs = (
            tuple(self.viewpoint_standoffs)
            if isinstance(self.viewpoint_standoffs, list | tuple)
            else ()
        )
        if not standoffs or not all(is_real(s) and 0.5 <= s <= 8.0 for s in standoffs):
            raise ValueError(
                "InspectStationConfig.viewpoint_standoffs must be a non-empty sequence of "
                f"distances in [0.5, 8] metres, got {self.viewpoint_standoffs!r}"
            )
        object.__setattr__(self, "viewpoint_standoffs", tuple(float(s) for s in standoffs))
        for name in ("joint_step", "nominal_sigmas"):
            check_real(_OWNER, name, getattr(self, name), positive=True)
        for name in (
            "reward_found",
            "reward_false_alarm",
            "reward_motion",
            "reward_scan",
            "reward_collision",
        ):
            check_real(_OWNER, name, getattr(self, name), positive=False)

    @property
    def damage(self) -> DamageConfig:
        return DamageConfig(n_sites=self.damage_sites, tier=self.damage_tier)

    @classmethod
    def from_kwargs(cls, base: InspectStationConfig | None = None, **overrides: Any):
        """``base`` (default: the defaults) with ``overrides``; unknown names raise."""
        _check_names("InspectStation-v1", overrides, [f.name for f in fields(cls)])
        return replace(base or cls(), **overrides)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (a detector object is recorded by its class name)."""
        data = {f.name: getattr(self, f.name) for f in fields(self)}
        data["lidar"] = asdict(self.lidar)
        data["evidence"] = asdict(self.evidence)
        data["damage_sites"] = (
            list(self.damage_sites) if isinstance(self.damage_sites, tuple) else self.damage_sites
        )
        data["viewpoint_standoffs"] = list(self.viewpoint_standoffs)
        if not isinstance(self.detector, str | Path):
            data["detector"] = f"<object {type(self.detector).__name__}>"
        else:
            data["detector"] = str(self.detector)
        return data


def _check_names(owner: str, given: dict[str, Any], allowed: list[str]) -> None:
    """A ValueError naming ``owner``, the keys of ``given`` not in ``allowed`` and those."""
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ValueError(
            f"{owner} has no option {', '.join(map(repr, unknown))}; allowed: {', '.join(allowed)}"
        )


def _missing_file(value: object, suffix: str) -> str:
    """`` (no such file: PATH)`` where ``value`` looks like a path (a ``Path``, ``suffix`` at
    its end or a path separator in it) and no file is there, else ``""``."""
    if isinstance(value, str | Path) and not Path(value).exists():
        text = str(value)
        if isinstance(value, Path) or text.endswith(suffix) or "/" in text or os.sep in text:
            return f" (no such file: {text})"
    return ""


def _check_station(value: object) -> None:
    if isinstance(value, str | Path):
        if value == RANDOM_STATION or value in shipped_layouts() or Path(value).is_file():
            return
    raise ValueError(
        f"InspectStationConfig.station is {value!r}{_missing_file(value, '.json')}; allowed: "
        f"a shipped layout ({', '.join(shipped_layouts())}), a path to a layout JSON file, "
        "or 'random'"
    )


def _check_second_look(value: object) -> None:
    if value is None or value == "fused":
        return
    if isinstance(value, str | Path) and Path(value).is_file():
        return
    raise ValueError(
        f"{_OWNER}.second_look is {value!r}{_missing_file(value, '.pt')}; allowed: None "
        "(off), 'fused' (the shipped fused-cloud model) or the path of a detector checkpoint "
        "that exists"
    )


def _check_detector(value: object) -> None:
    if hasattr(value, "score_batch"):
        return
    if isinstance(value, str | Path) and (value in DETECTOR_NAMES or Path(value).is_file()):
        return
    raise ValueError(
        f"InspectStationConfig.detector is {value!r}{_missing_file(value, '.pt')}; allowed: "
        f"{', '.join(DETECTOR_NAMES)}, a detector checkpoint path, or an object with "
        "score_batch(clouds)"
    )
