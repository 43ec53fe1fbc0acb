"""``python -m agents bench-parallel``: capture and comparison throughput, serial vs Ray workers.

Both jobs run twice in one process, side by side: serially, then on a local Ray instance of
``workers`` CPUs started once for the benchmark (its start-up time is printed apart; each
parallel run includes starting its workers and their imports). Every pair's outputs are
compared byte for byte. The machine's load (``os.getloadavg``) is printed before and after:
other jobs on the same cores lower the ratio.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from detector.parallel import RayConfig, local_ray

BENCH_ENV = {"detector": "nominal", "scan_budget": 10}
"""Env options of the comparison benchmark (the nominal detector: no torch in the loop)."""
BENCH_POLICIES = ("random", "greedy")


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} CPUs"


def _same_tree(a: Path, b: Path) -> bool:
    """Same file names and bytes, ``meta.json``'s creation time aside."""
    names = sorted(p.name for p in a.iterdir())
    if names != sorted(p.name for p in b.iterdir()):
        return False

    def body(path: Path) -> bytes:
        data = path.read_bytes()
        if path.name == "meta.json":
            data = b"\n".join(x for x in data.splitlines() if b'"created"' not in x)
        return data

    return all(body(a / n) == body(b / n) for n in names)


def _timed(job: Callable[[], object]) -> float:
    start = time.perf_counter()
    job()
    return time.perf_counter() - start


def _line(name: str, units: float, unit: str, serial: float, parallel: float, same: bool) -> str:
    return (
        f"{name}: serial {units / serial:.3f} {unit}/s ({serial:.1f} s), "
        f"{units / parallel:.3f} {unit}/s ({parallel:.1f} s) in parallel: "
        f"{serial / parallel:.2f}x; outputs identical: {same}"
    )


@dataclass(frozen=True)
class BenchConfig:
    """Sizes of ``bench-parallel`` (the defaults are the command's)."""

    stations: int = 40
    """Capture stations (seed 0)."""
    scans: int = 6
    """Scans per capture station."""
    episodes: int = 30
    """Comparison episodes per policy on the held-out stations (3 per layout per policy)."""
    workers: int = 2


def run(config: BenchConfig) -> Iterator[str]:
    """Print lines: load, Ray start-up, capture and comparison figures, load again."""
    from agents.evaluate import HELD_OUT_STATIONS, evaluate, write_results
    from inspect_env.captures import CaptureConfig, capture

    cap = CaptureConfig(stations=config.stations, scans_per_station=config.scans, seed=0)
    ray = RayConfig(workers=config.workers)
    policies = list(BENCH_POLICIES)

    def compare(folder: Path, parallel: RayConfig) -> None:
        results = evaluate(
            policies, config.episodes, "held-out", 0, dict(BENCH_ENV), False, parallel
        )
        write_results(results, folder, {"description": "bench-parallel"})

    yield _load()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        # warm-up: imports, the held-out layouts and viewpoint-library caches, for both sides
        capture(root / "warm", CaptureConfig(stations=1, scans_per_station=1), False)
        n_layouts = min(config.episodes, HELD_OUT_STATIONS)  # every library the comparison uses
        evaluate(["random"], n_layouts, "held-out", 0, dict(BENCH_ENV), show_progress=False)
        serial_capture = _timed(lambda: capture(root / "cs", cap, False))
        serial_compare = _timed(lambda: compare(root / "es", RayConfig()))
        start = time.perf_counter()
        with local_ray(config.workers):
            up = time.perf_counter() - start
            yield f"Ray start-up (local, {config.workers} CPUs): {up:.1f} s"
            par_capture = _timed(lambda: capture(root / "cp", cap, False, parallel=ray))
            par_compare = _timed(lambda: compare(root / "ep", ray))
        yield _line(
            f"capture ({config.stations} stations x {config.scans} scans)",
            config.stations,
            "stations",
            serial_capture,
            par_capture,
            _same_tree(root / "cs", root / "cp"),
        )
        yield _line(
            f"evaluate ({len(policies)} policies x {config.episodes} episodes, held-out)",
            len(policies) * config.episodes,
            "episodes",
            serial_compare,
            par_compare,
            _same_tree(root / "es", root / "ep"),
        )
    yield _load()
