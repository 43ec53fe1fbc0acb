"""Episode recordings: write any episode to one file, replay it, re-render it off-screen.

An episode file (``.npz``, format ``inspect-episode`` v1) holds the config, the episode seed,
the layout and the station seed (so the damaged station can be rebuilt without the env), and
per step the action, the arm's joint-space waypoints, the scan (world points and per-point
detector evidence), the reward and the damage found. :func:`resimulate` reruns the actions in
a fresh environment (which reproduces the episode exactly: every draw comes from the episode
seed); :func:`render_episode` draws it to MP4 or GIF with the arm moving smoothly between scans.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np

from inspect_env.damage import DamageConfig
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.environment import InspectStationEnv
from inspect_env.env.frames import EnvFrames, caption, detection_marks
from inspect_env.env.motion import interpolate, path_time
from inspect_env.layout import layout_from_dict
from inspect_env.progress import progress
from inspect_env.station import DamageSite, build_station

FORMAT = "inspect-episode"
VERSION = 1


@dataclass
class Episode:
    """One recorded episode (see the module docstring)."""

    config: dict[str, Any]
    episode_seed: int
    layout: dict[str, Any]
    station_seed: int
    actions: list[Any] = field(default_factory=list)
    waypoints: list[np.ndarray] = field(default_factory=list)
    """Per step, (W, 7) joint-space waypoints of the move (W = 1 for a refused move)."""
    points_world: list[np.ndarray] = field(default_factory=list)
    evidence: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    found: list[list[int]] = field(default_factory=list)
    """Per step, the site ids found so far."""
    stats: list[dict[str, Any]] = field(default_factory=list)
    """Per step: ``coverage``, ``total_sites`` and ``detections`` ([x, y, z, extent] each),
    for captions and markers (empty in files written before they were recorded)."""
    final_info: dict[str, Any] = field(default_factory=dict)
    final_qpos: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)

    def save(self, path: str | Path) -> Path:
        """Write the episode (atomically) to ``path`` (``.npz``)."""
        path = Path(path)
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "config": self.config,
            "episode_seed": self.episode_seed,
            "layout": self.layout,
            "station_seed": self.station_seed,
            "actions": [np.asarray(a).tolist() for a in self.actions],
            "rewards": self.rewards,
            "found": self.found,
            "stats": self.stats,
            "final_info": self.final_info,
        }
        arrays: dict[str, Any] = {  # Any: np.savez's **kwds would also match allow_pickle
            "meta": np.array(json.dumps(meta)),
            "final_qpos": np.asarray(self.final_qpos, dtype=np.float64),
            "waypoint_counts": np.array([len(w) for w in self.waypoints], dtype=np.int64),
            "waypoints": _stack(self.waypoints, (0, 7), np.float64),
            "point_counts": np.array([len(p) for p in self.points_world], dtype=np.int64),
            "points_world": _stack(self.points_world, (0, 3), np.float32),
            "evidence": _stack(self.evidence, (0,), np.float32),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
        return path


def _stack(parts: list[np.ndarray], empty: tuple[int, ...], dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(empty, dtype=dtype)


_ARRAYS = (
    "meta",
    "final_qpos",
    "waypoint_counts",
    "waypoints",
    "point_counts",
    "points_world",
    "evidence",
)


def _read_npz(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The metadata and arrays of an episode file, or a ValueError naming the file."""
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in _ARRAYS if k not in data.files]
            if missing:
                raise ValueError(f"it has no {', '.join(missing)} entries")
            arrays = {k: data[k] for k in _ARRAYS}  # decompresses: damaged bytes fail here
        meta = json.loads(str(arrays["meta"]))
        if not isinstance(meta, dict):
            raise ValueError("its meta entry is not a JSON object")
    except (OSError, EOFError, ValueError, TypeError, zipfile.BadZipFile, zlib.error) as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else "no data"
        if "pickled" in text or isinstance(e, TypeError | zipfile.BadZipFile):
            text = "not a .npz archive"
        raise ValueError(
            f"episode file {str(path)!r} is truncated, corrupt or not an {FORMAT} file ({text})"
        ) from None
    return meta, arrays


def load_episode(path: str | Path) -> Episode:
    """Read an episode file written by :meth:`Episode.save` / :class:`RecordEpisode`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"episode file {str(path)!r} does not exist")
    meta, data = _read_npz(path)
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{str(path)!r} is not an {FORMAT} v{VERSION} file")
    try:
        n_steps = len(meta["actions"])
        split = np.cumsum(data["waypoint_counts"])[:-1]
        waypoints = np.split(data["waypoints"], split) if n_steps else []
        cuts = np.cumsum(data["point_counts"])[:-1]
        points = np.split(data["points_world"], cuts) if n_steps else []
        evidence = np.split(data["evidence"], cuts) if n_steps else []
        return Episode(
            config=meta["config"],
            episode_seed=meta["episode_seed"],
            layout=meta["layout"],
            station_seed=meta["station_seed"],
            actions=meta["actions"],
            waypoints=list(waypoints),
            points_world=list(points),
            evidence=list(evidence),
            rewards=meta["rewards"],
            found=meta["found"],
            stats=meta.get("stats", []),
            final_info=meta["final_info"],
            final_qpos=data["final_qpos"],
        )
    except KeyError as e:
        raise ValueError(f"episode file {str(path)!r} is corrupt: its meta lacks {e}") from None


class RecordEpisode(gym.Wrapper):
    """Records every episode of an ``InspectStation-v1`` env to ``folder/episode-NNNN.npz``.

    The file is written when the episode ends (terminated or truncated) or on ``close()``.
    """

    def __init__(self, env: gym.Env, folder: str | Path) -> None:
        super().__init__(env)
        self.folder = Path(folder)
        self.episode: Episode | None = None
        self.count = 0
        self.paths: list[Path] = []

    def reset(self, **kwargs):
        self._flush()
        obs, info = self.env.reset(**kwargs)
        u = cast(InspectStationEnv, self.env.unwrapped)
        assert u.layout is not None and u.station is not None and u.episode_seed is not None
        self.episode = Episode(
            config=u.config.to_dict(),
            episode_seed=u.episode_seed,
            layout=u.layout.to_dict(),
            station_seed=u.station.seed,
            final_qpos=u.station.arm_q,
            final_info=_summary(info),
        )
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        u = cast(InspectStationEnv, self.env.unwrapped)
        ep = self.episode
        assert ep is not None and u.station is not None, "call reset() before step()"
        assert u.last_scan is not None and u.last_point_evidence is not None  # set by step()
        ep.actions.append(np.asarray(action).tolist())
        ep.waypoints.append(np.stack(u.last_waypoints))
        ep.points_world.append(u.last_scan.points_world.copy())
        ep.evidence.append(u.last_point_evidence.copy())
        ep.rewards.append(float(reward))
        ep.found.append(u.found_site_ids())
        ep.stats.append(
            {
                "coverage": u.coverage,
                "total_sites": len(u.station.sites),
                "detections": detection_marks(u.detections).tolist(),
            }
        )
        ep.final_qpos = u.station.arm_q
        ep.final_info = _summary(info)
        if terminated or truncated:
            self._flush()
        return obs, reward, terminated, truncated, info

    def _flush(self) -> None:
        if self.episode is not None and len(self.episode):
            path = self.folder / f"episode-{self.count:04d}.npz"
            self.paths.append(self.episode.save(path))
            self.count += 1
        self.episode = None

    def close(self) -> None:
        self._flush()
        super().close()


def _summary(info: dict[str, Any]) -> dict[str, Any]:
    keys = ("status", "coverage", "found_sites", "total_sites", "false_alarms")
    return {k: info[k] for k in keys}


def config_of(episode: Episode, detector: Any = None) -> InspectStationConfig:
    """The episode's config (``detector`` replaces one that was an object)."""
    data = dict(episode.config)
    if detector is not None:
        data["detector"] = detector
    elif str(data["detector"]).startswith("<object"):
        raise ValueError(
            f"the episode used a detector object ({data['detector']}); pass detector= to replay"
        )
    return InspectStationConfig(**data)


def resimulate(episode: Episode, detector: Any = None) -> tuple[dict, dict, InspectStationEnv]:
    """Rerun the episode's actions in a fresh env: (last observation, last info, env)."""
    env = InspectStationEnv(config_of(episode, detector))
    obs, info = env.reset(options={"episode_seed": episode.episode_seed})
    for action in episode.actions:
        obs, _, _, _, info = env.step(np.asarray(action))
    return obs, info, env


def render_episode(
    episode: Episode,
    out: str | Path,
    fps: int = 20,
    speedup: float = 20.0,
    hold: float = 0.5,
    width: int | None = None,
    height: int | None = None,
    show_progress: bool = True,
) -> Path:
    """Draw the episode to ``out`` (``.mp4`` or ``.gif``) off-screen.

    Each move plays at ``speedup`` x real time (at least 4 frames), then the new scan is held
    for ``hold`` seconds. No detector is needed: scans and scores come from the file.
    """
    import imageio.v2 as imageio

    out = Path(out)
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"out must end in .mp4 or .gif, got {str(out)!r}")
    config = episode.config
    damage = DamageConfig(n_sites=config["damage_sites"], tier=config["damage_tier"])
    station = build_station(
        layout_from_dict(episode.layout, check_visibility=False), damage, seed=episode.station_seed
    )
    lidar = InspectStationConfig(lidar=config["lidar"], detector="oracle").lidar
    frames = EnvFrames(width or config["render_width"], height or config["render_height"])
    out.parent.mkdir(parents=True, exist_ok=True)
    kwargs = {"fps": fps} if out.suffix.lower() == ".mp4" else {"duration": 1000 / fps, "loop": 0}
    writer = imageio.get_writer(out, **kwargs)
    points: np.ndarray | None = None
    evidence: np.ndarray | None = None
    found: list[DamageSite] = []
    marks: np.ndarray | None = None
    text = _caption(episode, -1, len(station.sites))
    try:
        for t in progress(range(len(episode)), "replay", show_progress):
            waypoints = list(episode.waypoints[t])
            n_move = max(4, int(np.ceil(path_time(waypoints) / speedup * fps)))
            for q in interpolate(waypoints, n_move):
                station.set_arm(q)
                writer.append_data(
                    frames.draw(station, lidar, points, evidence, found, marks, text)
                )
            points, evidence = episode.points_world[t], episode.evidence[t]
            found = [station.sites[i] for i in episode.found[t]]
            if t < len(episode.stats):
                marks = np.array(episode.stats[t]["detections"]).reshape(-1, 4)
            text = _caption(episode, t, len(station.sites))
            still = frames.draw(station, lidar, points, evidence, found, marks, text)
            for _ in range(max(1, int(round(hold * fps)))):
                writer.append_data(still)
    finally:
        writer.close()
        frames.close()
    return out


def _caption(episode: Episode, t: int, sites: int) -> str | None:
    """The caption after step ``t`` (-1: before the first scan); None without stats."""
    if episode.stats and t >= len(episode.stats):
        return None
    if t < 0:
        return caption(0, int(episode.config["scan_budget"]), 0, sites, 0, 0.0)
    if not episode.stats:
        return None
    stats = episode.stats[t]
    return caption(
        t + 1,
        int(episode.config["scan_budget"]),
        len(episode.found[t]),
        sites,
        len(stats["detections"]),
        float(stats["coverage"]),
    )


def record_random_episode(
    folder: str | Path,
    seed: int = 0,
    detector: Any = "oracle",
    station: str = "gateway-mock",
    action_mode: str = "viewpoint",
    scan_budget: int = 20,
) -> Path:
    """Run one episode of uniformly random actions (seeded) and record it; returns the file."""
    env = RecordEpisode(
        InspectStationEnv(
            detector=detector, station=station, action_mode=action_mode, scan_budget=scan_budget
        ),
        folder,
    )
    env.action_space.seed(seed)
    env.reset(seed=seed)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    return env.paths[-1]
