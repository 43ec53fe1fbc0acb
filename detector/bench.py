"""Inference benchmark of a detector (``python -m detector bench``): batched and single cloud."""

from __future__ import annotations

import time

import numpy as np
import torch

from detector.scoring import Detector


def _synthetic_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    """A curved patch of skin 3 m in front of the sensor, like a LiDAR segment."""
    xy = rng.uniform(-1.0, 1.0, size=(n, 2))
    z = 3.0 + 0.15 * (xy**2).sum(1) + rng.normal(0, 0.0015, n)
    return np.column_stack([xy, z]).astype(np.float32)


def run(detector: Detector, n_points: int = 2048, batch: int = 64, repeats: int = 5) -> list[str]:
    """Clouds/s of ``score_batch`` on ``batch`` clouds and the latency of ``score``."""
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    clouds = [_synthetic_cloud(rng, n_points) for _ in range(batch)]
    detector.score_batch(clouds[:4])
    batched = []
    for _ in range(repeats):
        start = time.perf_counter()
        detector.score_batch(clouds)
        batched.append(time.perf_counter() - start)
    single = []
    for cloud in clouds[:20]:
        start = time.perf_counter()
        detector.score(cloud)
        single.append(time.perf_counter() - start)
    return [
        f"detector inference, {n_points} points per cloud, {torch.get_num_threads()} threads",
        f"batched ({batch} clouds): {batch / np.median(batched):,.0f} clouds/s",
        f"single cloud: median {1000 * np.median(single):.1f} ms "
        f"(p90 {1000 * np.percentile(single, 90):.1f} ms)",
    ]
