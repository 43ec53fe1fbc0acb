"""The survey: one policy inspects one station; a report, plots and a replay video."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import gymnasium as gym

from agents.episode import run_episode
from agents.report import StationTruth, build_report, write_report
from detector.validation import check_int
from inspect_env.env.environment import InspectStationEnv
from inspect_env.env.replay import RecordEpisode, load_episode, render_episode


@dataclass(frozen=True)
class SurveyConfig:
    """Options of ``python -m agents survey``; the defaults survey the shipped station (the
    command's defaults are these)."""

    policy: str = "greedy"
    station: str = "gateway-mock"
    seed: int = 0
    out: str = "runs/demo"
    detector: str = "pointnet"
    damage_tier: str = "medium"
    damage_sites: int | tuple[int, int] = 3
    scan_budget: int = 60
    """Scans: 60 survey the whole station (the benchmark budget, ``InspectStationConfig``'s,
    is 20)."""
    video: bool = True
    video_fps: int = 10
    video_speedup: float = 40.0
    """Arm moves play at this many times real time in the replay."""

    def __post_init__(self) -> None:
        check_int("SurveyConfig", "scan_budget", self.scan_budget, 1)
        check_int("SurveyConfig", "video_fps", self.video_fps, 1)


def survey(config: SurveyConfig, show_progress: bool = True) -> dict:
    """Run the survey and write ``report.json``, ``report.md``, plots and ``replay.mp4``.

    The episode is recorded with the env's :class:`~inspect_env.env.replay.RecordEpisode`
    (``episode-0000.npz`` in ``config.out``, replayable with ``python -m inspect_env replay``)
    and the video drawn from that file. Returns the report (the content of ``report.json``).
    """
    import inspect_env  # noqa: F401  (registers the env)
    from agents.policies import make_policy

    policy = make_policy(config.policy)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make(
        "InspectStation-v1",
        station=config.station,
        detector=config.detector,
        damage_tier=config.damage_tier,
        damage_sites=config.damage_sites,
        scan_budget=config.scan_budget,
    )
    recorder = RecordEpisode(env, out)
    try:
        episode = run_episode(recorder, policy, config.seed, show_progress=show_progress)
        truth = StationTruth.from_env(recorder)
        meta: dict[str, Any] = {
            **asdict(config),
            "env_config": cast(InspectStationEnv, recorder.unwrapped).config.to_dict(),
            "episode_file": recorder.paths[-1].name,
        }
        if config.video:
            video = render_episode(
                load_episode(recorder.paths[-1]),
                out / "replay.mp4",
                fps=config.video_fps,
                speedup=config.video_speedup,
                show_progress=show_progress,
            )
            meta["video"] = video.name
        report = build_report(episode, truth, meta)
        write_report(report, truth, out)
    finally:
        recorder.close()
    return report
