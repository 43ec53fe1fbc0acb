"""``python -m inspect_env bench-env``: InspectStation-v1 speed, measured side by side in one run.

On ``gateway-mock`` with the default LiDAR (128 x 128 rays), uniformly random actions in
episodes of the default budget (20 scans; resets are timed apart, the evidence map starts
empty at each): steps/s with the shipped detector (when ``assets/detector/detector.pt``
exists; on 1 and 2 threads, with the previous resample gate, with every chunk given all four
resamples instead of the gated ones, and with one resample a chunk), the raster scorer (when
``assets/detector/raster.pt`` exists; also on new stations, where every scan is new), the
oracle and the nominal-model detector, in viewpoint mode (moves between viewpoints already
checked, see below) and joint mode; reset time on the fixed layout with new damage, and with
``station="random"``; rgb_array frames/s; and Gymnasium's ``Pusher-v5`` (a 7-DoF MuJoCo arm)
steps/s on the same machine as the reference.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from inspect_env.bench import Timing, time_calls
from inspect_env.env import viewpoint_cache, viewpoint_library
from inspect_env.env.environment import InspectStationEnv
from inspect_env.env.evidence import EvidenceMap
from inspect_env.procedural import random_layout
from inspect_env.station import build_station

SHIPPED_DETECTOR_SETTINGS: tuple[dict[str, Any], ...] = (
    {"detector_threads": 1},
    {"detector_threads": 2},
    {"detector_threads": 1, "detector_resample_gate": -2.0},
    {"detector_threads": 1, "detector_resample_gate": -1e9},
    {"detector_threads": 1, "detector_resamples": 1},
)
"""The shipped detector's env settings ``bench-env`` times: its checkpoint's resamples and
gate on 1 and 2 threads, the lower gate shipped before (-2: more chunks rescored), every chunk
with every resample (a gate below any logit), and one resample a chunk."""


WARMUP_STEPS = 10
"""Untimed steps before each rate (compiled kernels and caches load on the first)."""


def _steps_per_second(env: gym.Env, steps: int, seed: int = 0) -> float:
    """Random-action steps/s, resets excluded."""
    return _timed_steps(env, steps, seed)[0]


def _timed_steps(env: gym.Env, steps: int, seed: int = 0) -> tuple[float, float]:
    """Random-action steps/s after :data:`WARMUP_STEPS`, resets excluded, and the milliseconds
    of a step its detector's ``score_segments`` took (0 for an env that is not
    InspectStation)."""
    unwrapped = env.unwrapped
    detector = unwrapped.detector if isinstance(unwrapped, InspectStationEnv) else None
    scoring = [0.0]
    if detector is not None:
        score_segments = detector.score_segments

        def timed(*args: Any) -> Any:
            start = time.perf_counter()
            result = score_segments(*args)
            scoring[0] += time.perf_counter() - start
            return result

        detector.score_segments = timed  # type: ignore[method-assign,assignment]
    try:
        env.action_space.seed(seed)
        env.reset(seed=seed)
        elapsed = 0.0
        for k in range(WARMUP_STEPS + steps):
            if k == WARMUP_STEPS:
                elapsed, scoring[0] = 0.0, 0.0
            action = env.action_space.sample()
            start = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            elapsed += time.perf_counter() - start
            if terminated or truncated:
                env.reset()
    finally:
        if detector is not None:
            del detector.score_segments  # the class's method again
    return steps / elapsed, scoring[0] / steps * 1e3


def _map_cost(env: InspectStationEnv, scans: int) -> str:
    """Milliseconds per scan of the evidence map alone (fusion and detections), replaying
    ``scans`` random-action scans of ``env`` into a fresh map."""
    env.reset(seed=1)
    inputs = []
    for _ in range(scans):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        scan = env.last_scan
        assert scan is not None and env.last_point_log_odds is not None  # set by step()
        inputs.append((scan.points_reported(), scan.component_id, env.last_point_log_odds))
        if terminated or truncated:
            env.reset()
    det = env.detector
    fused = EvidenceMap.for_detector(env.config.evidence, det)
    times = []
    for points, component, log_odds in inputs:
        start = time.perf_counter()
        fused.add_scan(points, component, log_odds, det.independent_returns)
        times.append(time.perf_counter() - start)
    late = np.median(times[-max(1, scans // 4) :]) * 1e3
    return (
        f"evidence map alone, per scan ({det.name}): {np.median(times) * 1e3:.1f} ms median over "
        f"{scans} scans, {late:.1f} ms over the last quarter ({len(fused):,} cells)"
    )


def _median_iqr(times: Timing) -> str:
    q1, med, q3 = times.q25 * 1e3, times.median * 1e3, times.q75 * 1e3
    return f"{med:.0f} ms median (IQR {q1:.0f}-{q3:.0f})"


@contextlib.contextmanager
def _cache_at(folder: str) -> Iterator[None]:
    """Point the viewpoint-library cache at ``folder`` (memory cache too) for a while."""
    old = os.environ.get("INSPECT_ENV_CACHE")
    os.environ["INSPECT_ENV_CACHE"] = folder
    saved = dict(viewpoint_cache._memory)
    viewpoint_cache.clear_memory()
    try:
        yield
    finally:
        viewpoint_cache.clear_memory()
        viewpoint_cache._memory.update(saved)
        if old is None:
            os.environ.pop("INSPECT_ENV_CACHE")
        else:
            os.environ["INSPECT_ENV_CACHE"] = old


def _scoring_row(label: str, env: InspectStationEnv, settings: dict[str, Any], steps: int) -> str:
    """A learned detector's row: steps/s over a quarter of ``steps`` (at least 50), the
    milliseconds of a step and of its scoring, with the env ``settings`` it was built with."""
    rate, scoring = _timed_steps(env, max(50, steps // 4))
    chosen = ", ".join(f"{k}={v:g}" for k, v in settings.items())
    return (
        f"steps/s, {label}, viewpoint mode, {chosen}: {rate:.1f} "
        f"({1e3 / rate:.0f} ms a step, {scoring:.1f} ms of them scoring)"
    )


def _shipped_detector_rows(steps: int) -> Iterator[str]:
    """The shipped detector's rows: its settings on 1 and 2 threads, then the previous gate,
    every chunk with every resample (no gate), then one resample a chunk (what the gate and
    the resamples cost)."""
    for settings in SHIPPED_DETECTOR_SETTINGS:
        try:
            shipped = InspectStationEnv(detector="pointnet", **settings)
        except FileNotFoundError:
            yield "steps/s, shipped detector: not measured (assets/detector/detector.pt missing)"
            return
        yield _scoring_row("shipped detector", shipped, settings, steps)


def _raster_rows(steps: int) -> Iterator[str]:
    """The raster scorer's rows on 1 and 2 threads, on new stations (a random layout each
    episode, its library built in a temporary cache, resets excluded: every scan is new, as in
    a survey of unseen stations), then the map alone with its evidence."""
    for threads in (1, 2):
        try:
            raster = InspectStationEnv(detector="raster", detector_threads=threads)
        except FileNotFoundError:
            yield "steps/s, raster scorer: not measured (assets/detector/raster.pt missing)"
            return
        yield _scoring_row("raster scorer", raster, {"detector_threads": threads}, steps)
    with tempfile.TemporaryDirectory() as cache, _cache_at(cache):
        new_stations = InspectStationEnv(detector="raster", station="random")
        yield _scoring_row(
            "raster scorer, new stations", new_stations, {"detector_threads": 1}, steps
        )
    yield _map_cost(raster, min(steps, 200))


LEARNED_ROWS = ("pointnet", "raster")
"""The learned detectors whose rows :func:`run` can time (their checkpoints are shipped)."""


def run(
    steps: int = 2000,
    resets: int = 30,
    random_resets: int = 3,
    learned: Sequence[str] = LEARNED_ROWS,
) -> Iterator[str]:
    """Yield the benchmark's report lines; ``learned`` picks the learned detectors' rows (the
    shipped detector's five take most of the run)."""
    unknown = sorted(set(learned) - set(LEARNED_ROWS))
    if unknown:
        raise ValueError(
            f"bench-env: learned detector(s) {', '.join(unknown)} unknown; allowed: "
            f"{', '.join(LEARNED_ROWS)}"
        )
    start = time.perf_counter()
    env = InspectStationEnv(detector="oracle")
    built = time.perf_counter() - start
    rays = env.config.lidar.n_rays
    yield f"InspectStation-v1 on gateway-mock, {rays:,} rays per scan, {steps} random steps each"
    yield f"env construction (library from the disk cache or built): {built:.1f} s"
    env.reset(seed=0)
    lib, layout = env.library, env.layout
    assert lib is not None and layout is not None and env.station is not None  # reset()
    start = time.perf_counter()
    before = len(lib.paths)
    pairs = lib.warm_paths(env.station)
    lib.save_paths()
    if pairs > before:
        per_pair = (time.perf_counter() - start) / (pairs - before) * 1e3
        yield f"checking the straight moves between viewpoints: {pairs - before} new pairs, " \
              f"{per_pair:.1f} ms each (cached on disk once checked)"  # fmt: skip

    oracle = _steps_per_second(env, steps)
    yield f"steps/s, oracle detector, viewpoint mode: {oracle:.0f}"
    yield _map_cost(env, min(steps, 200))
    nominal = _steps_per_second(InspectStationEnv(detector="nominal"), steps)
    yield f"steps/s, nominal detector, viewpoint mode: {nominal:.0f}"
    joint = _steps_per_second(InspectStationEnv(detector="oracle", action_mode="joint"), steps // 4)
    yield f"steps/s, oracle detector, joint mode (every ray cast, path checked): {joint:.0f}"
    if "pointnet" in learned:
        yield from _shipped_detector_rows(steps)
    if "raster" in learned:
        yield from _raster_rows(steps)

    times = time_calls(lambda: env.reset(), resets, warmup=0)
    yield f"reset, gateway-mock, new damage: {_median_iqr(times)} over {resets}"
    seeds = iter(range(resets))
    times = time_calls(
        lambda: build_station(layout, env.config.damage, seed=next(seeds)), resets, warmup=0
    )
    yield f"  of which build_station (damage + MjSpec compile), alone: {_median_iqr(times)}"
    if random_resets:
        # drawn first: the figure is the library alone (the reset below includes the draw)
        layouts = iter([random_layout(np.random.default_rng(s)) for s in range(random_resets)])
        times = time_calls(
            lambda: viewpoint_library.build_library(
                next(layouts),
                env.config.n_viewpoints,
                env.config.viewpoint_standoffs,
                env.config.lidar,
            ),
            random_resets,
            warmup=0,
        )
        yield f"viewpoint library build, new random layout: {_median_iqr(times)} ({random_resets})"
        rnd = InspectStationEnv(detector="oracle", station="random")
        with tempfile.TemporaryDirectory() as cache, _cache_at(cache):
            seeds = iter(range(random_resets))
            times = time_calls(lambda: rnd.reset(seed=next(seeds)), random_resets, warmup=0)
            yield (
                f"reset, station='random', new layout (builds its library: IK for "
                f"{env.config.n_viewpoints} views and their home-move checks; scans on first "
                f"use): "
                f"{_median_iqr(times)} over {random_resets}"
            )
            per_step = []
            for seed in range(random_resets):  # the layouts just built, in an episode each
                rnd.reset(seed=seed)
                rnd.action_space.seed(seed)
                start, done, n = time.perf_counter(), False, 0
                while not done:
                    done = any(rnd.step(rnd.action_space.sample())[2:4])
                    n += 1
                per_step.append((time.perf_counter() - start) / n)
            yield (
                f"  steps/s on those layouts (a viewpoint's first scan also makes its nominal "
                f"scan): {1.0 / np.median(per_step):.0f}"
            )
            viewpoint_cache.clear_memory()
            seeds = iter(range(random_resets))
            times = time_calls(lambda: rnd.reset(seed=next(seeds)), random_resets, warmup=0)
            yield f"reset, station='random', layout seen before (library from disk): " \
                  f"{_median_iqr(times)}"  # fmt: skip

    frames = InspectStationEnv(detector="oracle", render_mode="rgb_array", scan_budget=10**6)
    frames.reset(seed=0)
    frames.step(0)
    frames.render()  # GL context
    k = iter(range(1, 10**6))
    times = time_calls(
        lambda: (frames.step(next(k) % frames.config.n_viewpoints), frames.render()), 10, warmup=0
    )
    render = times.median - 1.0 / oracle  # less the step
    yield f"render, rgb_array 640x480 with the scan: {1.0 / render:.1f} frames/s"
    frames.close()

    pusher = gym.make("Pusher-v5")
    yield f"reference: Gymnasium Pusher-v5 steps/s: {_steps_per_second(pusher, steps * 5):.0f}"
    env.close()
