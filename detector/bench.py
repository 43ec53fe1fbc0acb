"""Inference benchmark of a detector (``python -m detector bench``): batched and single cloud.

For the PointNet detector every figure is measured in the same run for 1 and 2 torch threads,
with the full output (classifier, thesis Chamfer score, damage scores) and with damage scores
only (``classify=False``, what the environment asks for), then the CPU time of the shape head's
descriptors alone. The load average is printed first: on a machine shared with other jobs two
threads can be several times slower than one. A raster scorer (:mod:`detector.raster`) is
timed on segments cut from its raster (:func:`raster_cloud`), and on one whole raster.
"""

from __future__ import annotations

import os
import time

import numpy as np

from detector.descriptors import descriptors_batch
from detector.device import torch_threads
from detector.raster import RasterDetector
from detector.raster_features import Raster
from detector.scoring import Detector


def _synthetic_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    """A curved patch of skin 3 m in front of the sensor, like a LiDAR segment."""
    xy = rng.uniform(-1.0, 1.0, size=(n, 2))
    z = 3.0 + 0.15 * (xy**2).sum(1) + rng.normal(0, 0.0015, n)
    return np.column_stack([xy, z]).astype(np.float32)


def raster_cloud(rng: np.random.Generator, n: int, raster: Raster) -> np.ndarray:
    """About ``n`` returns of a square block of the raster's pixels on a curved skin 3 m in
    front of the sensor (at most the whole raster), in the sensor frame."""
    side = min(int(round(np.sqrt(n))), raster.rows, raster.cols)
    r0, c0 = (raster.rows - side) // 2, (raster.cols - side) // 2
    rows, cols = np.meshgrid(np.arange(r0, r0 + side), np.arange(c0, c0 + side), indexing="ij")
    d = raster.directions(rows.ravel(), cols.ravel())
    ranges = (
        3.0 / d[:, 2] + 0.15 * (d[:, 0] ** 2 + d[:, 1] ** 2) * 9 + rng.normal(0, 0.0015, len(d))
    )
    return (d * ranges[:, None]).astype(np.float32)


def _timings(
    detector: Detector | RasterDetector, clouds: list[np.ndarray], classify: bool, repeats: int
) -> tuple[float, float, float]:
    """(clouds/s batched, median and p90 single-cloud latency in ms)."""
    detector.score_batch(clouds[:4], classify=classify)
    batched = []
    for _ in range(repeats):
        start = time.perf_counter()
        detector.score_batch(clouds, classify=classify)
        batched.append(time.perf_counter() - start)
    single = []
    for cloud in clouds[:20]:
        start = time.perf_counter()
        detector.score_batch([cloud], classify=classify)
        single.append(time.perf_counter() - start)
    return (
        len(clouds) / float(np.median(batched)),
        1000 * float(np.median(single)),
        1000 * float(np.percentile(single, 90)),
    )


def _load_average() -> str:
    return ", ".join(f"{x:.1f}" for x in os.getloadavg()) + f" on {os.cpu_count()} cores"


def _thread_rows(
    detector: Detector | RasterDetector,
    cases: list[tuple[str, list[np.ndarray], bool]],
    repeats: int,
) -> list[str]:
    """One table row per thread count (1, 2) and case ``(label, clouds, classify)``."""
    rows = []
    for threads in (1, 2):
        with torch_threads(threads):
            for label, clouds, classify in cases:
                rate, median, p90 = _timings(detector, clouds, classify, repeats)
                rows.append(f"| {threads} | {label} | {rate:,.0f} | {median:.1f} | {p90:.1f} |")
    return rows


def run(detector: Detector, n_points: int = 2048, batch: int = 64, repeats: int = 5) -> list[str]:
    """Printable lines: clouds/s of ``score_batch`` on ``batch`` clouds and single-cloud latency."""
    rng = np.random.default_rng(0)
    clouds = [_synthetic_cloud(rng, n_points) for _ in range(batch)]
    lines = [
        f"detector inference, {n_points} points per cloud, batches of {batch}, "
        f"{detector.config.resamples} resample(s); load average {_load_average()}",
        "| threads | output | batched clouds/s | single cloud median ms | p90 ms |",
        "| --- | --- | --- | --- | --- |",
        *_thread_rows(detector, [("full", clouds, True), ("damage only", clouds, False)], repeats),
    ]
    head = detector.net.shape_head
    if head is not None:
        descriptors_batch(clouds, head.config.descriptors)  # warm-up
        start = time.process_time()
        descriptors_batch(clouds, head.config.descriptors)
        per_cloud = 1000 * (time.process_time() - start) / len(clouds)
        lines.append(f"shape-head descriptors (numpy, one core): {per_cloud:.1f} ms of CPU a cloud")
    return lines


def run_raster(
    detector: RasterDetector, n_points: int = 2048, batch: int = 64, repeats: int = 5
) -> list[str]:
    """Printable lines: segments/s and single-segment latency of a raster scorer on segments
    of about ``n_points`` returns, and on one whole raster, on 1 and 2 threads."""
    rng = np.random.default_rng(0)
    raster = detector.raster
    clouds = [raster_cloud(rng, n_points, raster) for _ in range(batch)]
    whole = [raster_cloud(rng, raster.rows * raster.cols, raster) for _ in range(4)]
    lines = [
        f"raster scorer inference, segments of {len(clouds[0])} returns (batches of {batch}) and "
        f"of the whole {raster.rows} x {raster.cols} raster; load average {_load_average()}",
        "| threads | segment | segments/s | single segment median ms | p90 ms |",
        "| --- | --- | --- | --- | --- |",
    ]
    cases = [(f"{len(clouds[0])} returns", clouds, False), ("whole raster", whole, False)]
    lines += _thread_rows(detector, cases, repeats)
    return lines
