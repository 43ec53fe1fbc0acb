"""Point clouds in, damage scores out: PointNet classifier + decoder, Chamfer distance, checkpoints.

Knows nothing of MuJoCo or the environment: it works on ``(N, 3)`` / ``(B, N, 3)`` float
clouds.
"""

from detector.chamfer import chamfer_distance, nearest_sq_dist
from detector.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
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

__all__ = [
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
