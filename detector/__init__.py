"""Point clouds in, damage scores out: PointNet classifier + decoder, patch autoencoder scores.

``det = detector.load(path)``; ``det.score(points)`` / ``det.score_batch(clouds)`` give a
:class:`DamageScore` (label, class_probs, score, is_damaged, point_scores) per cloud.

Knows nothing of MuJoCo or the environment: it works on ``(N, 3)`` / ``(B, N, 3)`` float
clouds.
"""

from pathlib import Path

import assets
from detector.chamfer import chamfer_distance, nearest_sq_dist
from detector.checkpoint import (
    Checkpoint,
    CheckpointError,
    checkpoint_kind,
    load_checkpoint,
    load_detector,
    load_raster_detector,
    save_checkpoint,
    save_detector,
    save_raster_detector,
)
from detector.model import (
    LABEL_MAP,
    LABELS,
    PointNet,
    PointNetConfig,
    PointNetOutput,
    normalize_cloud,
    normalize_clouds,
)
from detector.raster import RasterDetector, RasterScore
from detector.scoring import DamageScore, Detector

SHIPPED_MODEL = assets.path("detector", "detector.pt")
"""Where the shipped detector lives (see its model card, ``assets/detector/README.md``)."""
SHIPPED_FUSED_MODEL = assets.path("detector", "fused.pt")
"""The previous shipped detector's damage networks fine-tuned on clouds fused over several
scans (the env's second look; model card, "The fused-cloud model"); since 2026-12-17 the
shipped detector holds the same networks, with a shape head and single-scan thresholds."""
SHIPPED_RASTER_MODEL = assets.path("detector", "raster.pt")
"""The shipped raster scorer (:mod:`detector.raster`; model card, "The raster scorer")."""


def load(path: str | Path | None = None, device: str = "auto") -> Detector:
    """The shipped detector, or the detector checkpoint at ``path``, on ``device``.

    ``device``: ``"auto"`` (CUDA where torch sees a GPU, else CPU), ``"cpu"`` or ``"cuda"``
    (:func:`detector.device.resolve_device`).
    """
    path = Path(path) if path is not None else SHIPPED_MODEL
    if path == SHIPPED_MODEL and not path.exists():
        raise FileNotFoundError(
            f"no shipped detector at {path} yet; train one with `python -m detector train` "
            "and pass its best.pt to detector.load(path)"
        )
    return load_detector(path).to(device)


def load_raster(path: str | Path | None = None, device: str = "auto") -> RasterDetector:
    """The shipped raster scorer, or the raster checkpoint at ``path``, its network on
    ``device`` (as for :func:`load`; the features are computed on the CPU)."""
    path = Path(path) if path is not None else SHIPPED_RASTER_MODEL
    if path == SHIPPED_RASTER_MODEL and not path.exists():
        raise FileNotFoundError(
            f"no shipped raster scorer at {path} yet; train one with "
            "`python -m detector train-raster` and pass its raster.pt to detector.load_raster(path)"
        )
    return load_raster_detector(path).to(device)


__all__ = [
    "SHIPPED_MODEL",
    "SHIPPED_FUSED_MODEL",
    "SHIPPED_RASTER_MODEL",
    "RasterDetector",
    "RasterScore",
    "checkpoint_kind",
    "load_raster",
    "load_raster_detector",
    "save_raster_detector",
    "DamageScore",
    "Detector",
    "load",
    "load_detector",
    "save_detector",
    "LABELS",
    "LABEL_MAP",
    "Checkpoint",
    "CheckpointError",
    "PointNet",
    "PointNetConfig",
    "PointNetOutput",
    "chamfer_distance",
    "load_checkpoint",
    "nearest_sq_dist",
    "normalize_cloud",
    "normalize_clouds",
    "save_checkpoint",
]
