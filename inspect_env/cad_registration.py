"""Registration of a segment to its component's CAD surface: the pose error taken out.

With a sensor pose error every return lands displaced, so its depth below the nominal
surface mixes damage with the error. Registering the segment to the undamaged component
before measuring depth removes most of it; what is left is the damage (and what the
registration absorbed of it). This is the strongest practical CAD reference for a learned
detector, which needs neither the CAD model nor the pose.

The alignment is point-to-plane ICP on the component's exact signed distance
(:meth:`inspect_env.layout.Component.signed_distance`): each Gauss-Newton step linearises
``sd(R p + t)`` about the current pose (the gradient of the signed distance is the surface
normal) and solves a damped least-squares problem for a small rotation and translation.
Against the analytic surface it needs no surface samples (no sampling bias at millimetre
depths) and is fast. Returns deeper than a few noise deviations are down-weighted (Huber), so
the craters pull the fit less than the surrounding skin holds it; damping keeps the
directions a flat or cylindrical patch cannot constrain (in-plane shifts) near zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from detector.validation import check_int, check_real
from inspect_env.layout import Component


@dataclass(frozen=True)
class CadRegistrationConfig:
    """Point-to-plane ICP against the CAD surface (validated)."""

    iterations: int = 15
    max_points: int = 2000
    """Returns used for the fit (an evenly strided subset)."""
    huber: float = 0.003
    """Residuals (metres) above which a return's weight falls as 1 / residual."""
    max_distance: float = 0.05
    """Returns farther than this from the surface at the start are left out, metres."""
    damping: float = 1e-6
    """Added to the normal equations' diagonal (relative to their scale)."""
    max_translation: float = 0.15
    max_rotation: float = np.radians(5.0)
    """A larger correction is refused (the identity is returned)."""

    def __post_init__(self) -> None:
        for name in ("iterations", "max_points"):
            check_int("CadRegistrationConfig", name, getattr(self, name), 1)
        for name in ("huber", "max_distance", "damping", "max_translation", "max_rotation"):
            check_real("CadRegistrationConfig", name, getattr(self, name), positive=True)


def _gradient(component: Component, points: np.ndarray, step: float = 1e-4) -> np.ndarray:
    """(N, 3) unit gradient of the component's signed distance (the outward normal)."""
    grad = np.stack(
        [
            component.signed_distance(points + step * axis)
            - component.signed_distance(points - step * axis)
            for axis in np.eye(3)
        ],
        axis=1,
    )
    return grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)


def cad_correction(
    points_world: np.ndarray, component: Component, config: CadRegistrationConfig | None = None
) -> np.ndarray:
    """The (4, 4) rigid transform that moves ``points_world`` (N, 3) onto ``component``'s
    nominal surface (identity where too few returns lie near it or the correction is
    implausibly large)."""
    config = config or CadRegistrationConfig()
    points = np.asarray(points_world, np.float64)
    points = points[:: max(1, len(points) // config.max_points)]
    near = np.abs(component.signed_distance(points)) < config.max_distance
    source = points[near]
    identity = np.eye(4)
    if len(source) < 6:
        return identity
    rotation, translation = np.eye(3), np.zeros(3)
    center = source.mean(axis=0)
    for _ in range(config.iterations):
        moved = source @ rotation.T + translation
        residual = component.signed_distance(moved)
        normal = _gradient(component, moved)
        jacobian = np.hstack([np.cross(moved - center, normal), normal])  # (N, 6): rot, shift
        weight = np.minimum(1.0, config.huber / np.maximum(np.abs(residual), 1e-12))
        lhs = (jacobian * weight[:, None]).T @ jacobian
        lhs += config.damping * np.trace(lhs) * np.eye(6)
        delta = np.linalg.solve(lhs, -(jacobian * weight[:, None]).T @ residual)
        turn = Rotation.from_rotvec(delta[:3]).as_matrix()
        # rotate about the centroid, then shift: p' = turn (p - c) + c + d
        rotation = turn @ rotation
        translation = turn @ (translation - center) + center + delta[3:]
        if np.linalg.norm(delta) < 1e-9:
            break
    angle = np.linalg.norm(Rotation.from_matrix(rotation).as_rotvec())
    shift = np.linalg.norm(rotation @ center + translation - center)
    if shift > config.max_translation or angle > config.max_rotation:
        return identity
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return out


def registered_depth(
    points_world: np.ndarray, component: Component, config: CadRegistrationConfig | None = None
) -> np.ndarray:
    """Signed depth (N,) of each return below the nominal surface after registering the
    returns to it (positive below the surface), metres."""
    transform = cad_correction(points_world, component, config)
    moved = np.asarray(points_world, np.float64) @ transform[:3, :3].T + transform[:3, 3]
    return -component.signed_distance(moved)
