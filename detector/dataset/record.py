"""One point cloud with its ground truth (:class:`CloudRecord`), and records of chunk arrays."""

from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Any

import numpy as np

from detector.dataset.format import LABELS, MAX_SOURCES, TIERS

_POSE_ATOL = 1e-3
"""Tolerance of the rigid-transform check of ``sensor_pose``."""


@dataclass(frozen=True, eq=False)
class CloudRecord:
    """One point cloud with its ground truth, validated on construction.

    Parameters
    ----------
    points : np.ndarray
        ``(N, 3)`` coordinates in metres, in the cloud's frame; converted to float32, finite.
        ``N`` may be 0.
    damage_mask : np.ndarray
        ``(N,)`` per point: lies on damage; bool (or integer 0/1, converted).
    label : int
        Component class, index into :data:`LABELS`.
    damaged : bool
        Cloud-level flag; must be True when ``damage_mask`` marks any point (a damaged
        component whose damage the scan missed may have an all-False mask).
    sensor_pose : np.ndarray
        ``(4, 4)`` sensor-to-world rigid transform of the cloud's frame, converted to float32
        (identity where not applicable).
    source : int
        Capture style, index into the dataset's ``meta["sources"]`` (0 .. 127).
    tier : int
        Damage size tier, index into :data:`TIERS` (0 = ``"none"``).

    Records read from a :class:`Dataset` hold read-only views of the loaded chunk.
    """

    points: np.ndarray
    damage_mask: np.ndarray
    label: int
    damaged: bool
    sensor_pose: np.ndarray
    source: int = 0
    tier: int = 0

    def __post_init__(self) -> None:
        points = _real_array(self.points, "points")
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"CloudRecord.points must have shape (N, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("CloudRecord.points must be finite (no NaN or inf)")
        mask = _bool_array(self.damage_mask, "damage_mask")
        if mask.shape != (points.shape[0],):
            raise ValueError(
                f"CloudRecord.damage_mask must have shape ({points.shape[0]},) to match points, "
                f"got {mask.shape}"
            )
        label = _code(self.label, "label", len(LABELS), f"an index into {LABELS}")
        damaged = _flag(self.damaged, "damaged")
        if not damaged and mask.any():
            raise ValueError(
                "CloudRecord.damaged must be True when damage_mask marks any point, got False"
            )
        pose = _check_pose(_real_array(self.sensor_pose, "sensor_pose"))
        source = _code(self.source, "source", MAX_SOURCES, 'an index into meta["sources"]')
        tier = _code(self.tier, "tier", len(TIERS), f"an index into {TIERS}")
        for name, value in (
            ("points", points),
            ("damage_mask", mask),
            ("label", label),
            ("damaged", damaged),
            ("sensor_pose", pose),
            ("source", source),
            ("tier", tier),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def _unchecked(cls, **fields: Any) -> CloudRecord:
        """Build a record from already validated chunk data, skipping ``__post_init__``."""
        record = object.__new__(cls)
        for name, value in fields.items():
            object.__setattr__(record, name, value)
        return record

    @property
    def n_points(self) -> int:
        """Number of points ``N``."""
        return int(self.points.shape[0])

    def __repr__(self) -> str:
        return (
            f"CloudRecord(n_points={self.n_points}, label={LABELS[self.label]!r}, "
            f"damaged={self.damaged}, damage_points={int(self.damage_mask.sum())}, "
            f"source={self.source}, tier={TIERS[self.tier]!r})"
        )


def _real_array(value: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"CloudRecord.{name} must be a numeric array: {exc}") from exc
    if array.dtype.kind not in "fiu":
        raise ValueError(
            f"CloudRecord.{name} must be a real numeric array, got dtype {array.dtype}"
        )
    return array.astype(np.float32, copy=False)


def _bool_array(value: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"CloudRecord.{name} must be a bool array: {exc}") from exc
    if array.dtype.kind == "b":
        return array
    if array.dtype.kind in "iu" and np.isin(array, (0, 1)).all():
        return array.astype(np.bool_)
    raise ValueError(
        f"CloudRecord.{name} must be a bool array (or integers 0/1), got dtype {array.dtype}"
    )


def _code(value: Any, name: str, n: int, meaning: str) -> int:
    if isinstance(value, bool | np.bool_):
        raise ValueError(f"CloudRecord.{name} must be an integer ({meaning}), got {value!r}")
    try:
        code = operator.index(value)
    except TypeError:
        raise ValueError(
            f"CloudRecord.{name} must be an integer ({meaning}), got {value!r}"
        ) from None
    if not 0 <= code < n:
        raise ValueError(f"CloudRecord.{name} must be in 0..{n - 1} ({meaning}), got {code}")
    return code


def _flag(value: Any, name: str) -> bool:
    if isinstance(value, bool | np.bool_):
        return bool(value)
    try:
        number = operator.index(value)
    except TypeError:
        number = None
    if number in (0, 1):
        return bool(number)
    raise ValueError(f"CloudRecord.{name} must be a bool, got {value!r}")


def _check_pose(pose: np.ndarray) -> np.ndarray:
    if pose.shape != (4, 4):
        raise ValueError(f"CloudRecord.sensor_pose must have shape (4, 4), got {pose.shape}")
    if not np.isfinite(pose).all():
        raise ValueError("CloudRecord.sensor_pose must be finite")
    if not np.allclose(pose[3], (0.0, 0.0, 0.0, 1.0), atol=_POSE_ATOL):
        raise ValueError(f"CloudRecord.sensor_pose bottom row must be (0, 0, 0, 1), got {pose[3]}")
    rotation = pose[:3, :3].astype(np.float64)
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=_POSE_ATOL) or (
        np.linalg.det(rotation) < 0
    ):
        raise ValueError(
            "CloudRecord.sensor_pose must be a rigid transform (rotation + translation)"
        )
    return pose


def chunk_records(arrays: dict[str, np.ndarray]) -> list[CloudRecord]:
    """Every record of a chunk's arrays (:func:`~detector.dataset.format.read_chunk`)."""
    return [record_at(arrays, j) for j in range(arrays["label"].shape[0])]


def record_at(arrays: dict[str, np.ndarray], j: int) -> CloudRecord:
    """Record ``j`` of a checked chunk's arrays: read-only views, no copy, no re-validation."""
    a, b = int(arrays["offsets"][j]), int(arrays["offsets"][j + 1])
    return CloudRecord._unchecked(
        points=arrays["points"][a:b],
        damage_mask=arrays["damage_mask"][a:b],
        label=int(arrays["label"][j]),
        damaged=bool(arrays["damaged"][j]),
        sensor_pose=arrays["sensor_pose"][j],
        source=int(arrays["source"][j]),
        tier=int(arrays["tier"][j]),
    )
