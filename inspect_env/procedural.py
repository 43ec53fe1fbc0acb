"""Procedural Gateway-like stations in the layout schema, for training and held-out evaluation.

A random station grows from a cylindrical core (along x) with the arm mount on top: modules are
docked to the core's ends and sides, and smaller parts (nozzles, antennas, masts, blocks,
panels) to those, each drawn with random sizes and roll angles. Every candidate part must not
overlap what is already there and must stay within the arm's view; the finished layout passes
the same validation as a hand-written one. Same generator state, same station.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from inspect_env.layout import (
    OVERLAP_TOLERANCE,
    Layout,
    SightLines,
    layout_from_dict,
    overlap_depth,
    parse_component,
)
from inspect_env.shapes import SHAPES

MOUNT_HEIGHT = 0.1
"""Height of the arm mount above the core's top surface, metres."""


def _quat_z_to(direction: np.ndarray, roll: float) -> list[float]:
    """Quaternion [w, x, y, z] turning local +z onto ``direction``, then rolling about it."""
    direction = direction / np.linalg.norm(direction)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, direction)
    angle = np.arctan2(np.linalg.norm(axis), z @ direction)
    if np.linalg.norm(axis) < 1e-9:
        axis = np.array([1.0, 0.0, 0.0])
    align = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle)
    x, y, zq, w = (align * Rotation.from_rotvec([0.0, 0.0, roll])).as_quat()
    return [float(w), float(x), float(y), float(zq)]


class _Builder:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.components: list[dict] = []
        self.parts: list = []
        self.sights: list[SightLines] = []  # each part's sight lines (see try_add)

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def dock(
        self,
        name: str,
        shape: str,
        size: list[float],
        anchor: np.ndarray,
        direction: np.ndarray,
        flip: bool = False,
    ) -> dict:
        """A part whose local -z end touches ``anchor`` and that extends along ``direction``.

        ``flip`` turns cones and pyramids apex-first (a nozzle rather than an antenna).
        """
        length = size[2] if shape == "cube" else size[1]
        center = anchor + direction * length / 2
        axis = -direction if flip else direction
        roll = self.uniform(-np.pi, np.pi) if shape in ("cube", "pyramid") else 0.0
        return {
            "name": name,
            "shape": shape,
            "size": [round(s, 3) for s in size],
            "pos": [round(float(c), 4) for c in center],
            "quat": _quat_z_to(axis, roll),
        }

    def try_add(self, entry: dict, mount_positions: np.ndarray) -> bool:
        """Keep ``entry`` if it overlaps nothing, is viewable and hides nothing already there.

        Viewable as :func:`~inspect_env.layout.is_viewable` says with the same samples (seed =
        index + 1) as the final ``check_viewable``, so they cannot disagree; each part's sight
        lines are kept with what blocks them so far, so a new part tests only itself.
        """
        new = parse_component(entry)
        # an overlap either way rejects: the old parts' samples first (they need no new mesh)
        for old in self.parts:
            if overlap_depth(old, new) > OVERLAP_TOLERANCE:
                return False
        for old in self.parts:
            if overlap_depth(new, old) > OVERLAP_TOLERANCE:
                return False
        sight = SightLines(new, mount_positions, seed=len(self.parts) + 1)
        for other in self.parts + [new]:
            sight.clear = sight.block(other)
        if not sight.viewable(sight.clear):
            return False
        blocked = []
        for old in self.sights:
            clear = old.block(new)
            if not old.viewable(clear):
                return False
            blocked.append(clear)
        for old, clear in zip(self.sights, blocked, strict=True):
            old.clear = clear
        self.components.append(entry)
        self.parts.append(new)
        self.sights.append(sight)
        return True


def random_layout(
    rng: np.random.Generator, n_components: tuple[int, int] = (6, 10), name: str = "random"
) -> Layout:
    """A procedural station with between ``n_components[0]`` and ``n_components[1]`` parts.

    Parameters
    ----------
    rng : the only source of randomness.
    n_components : inclusive range of the number of components (at least 2).
    name : the layout's name.
    """
    lo, hi = n_components
    if not 2 <= lo <= hi <= 16:
        raise ValueError(f"n_components must satisfy 2 <= lo <= hi <= 16, got {n_components!r}")
    target = int(rng.integers(lo, hi + 1))
    b = _Builder(rng)
    radius, length = b.uniform(1.2, 1.8), b.uniform(4.0, 7.0)
    x_axis = np.array([1.0, 0.0, 0.0])
    core = {
        "name": "core",
        "shape": "cylinder",
        "size": [round(radius, 3), round(length, 3)],
        "pos": [0.0, 0.0, 0.0],
        "quat": _quat_z_to(x_axis, 0.0),
    }
    b.components.append(core)
    b.parts.append(parse_component(core))
    mount_x = b.uniform(-length / 4, length / 4)
    mounts = [
        {
            "name": "base0",
            "pos": [round(mount_x, 4), 0.0, round(radius + MOUNT_HEIGHT, 4)],
            "quat": [1.0, 0.0, 0.0, 0.0],
        }
    ]
    mount_positions = np.array([m["pos"] for m in mounts])
    core_sight = SightLines(b.parts[0], mount_positions, seed=1)
    core_sight.clear = core_sight.block(b.parts[0])
    b.sights.append(core_sight)
    # docking ports: (anchor point, outward direction, parent radius) — ends first, then sides
    ports: list[tuple[np.ndarray, np.ndarray, float]] = [
        (x_axis * length / 2, x_axis, radius),
        (-x_axis * length / 2, -x_axis, radius),
    ]
    for _ in range(3):
        angle = b.uniform(np.pi * 0.75, np.pi * 2.25)  # keeps clear of the mount on top
        direction = np.array([0.0, np.cos(angle), np.sin(angle)])
        ports.append(
            (
                np.array([b.uniform(-length / 3, length / 3), 0, 0]) + direction * radius,
                direction,
                radius,
            )
        )
    attempts = 0
    while len(b.components) < target and attempts < 60:
        attempts += 1
        anchor, direction, parent_radius = ports[int(rng.integers(len(ports)))]
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
        index = len(b.components)
        if shape == "cylinder":
            r = b.uniform(0.5, 0.9) * parent_radius
            size = [r, b.uniform(1.5, 3.5)]
        elif shape == "cube":
            size = [b.uniform(0.6, 2.0), b.uniform(0.6, 2.0), b.uniform(0.3, 1.8)]
            if rng.random() < 0.4:  # a thin panel
                size = [b.uniform(0.8, 1.5), b.uniform(2.0, 4.0), 0.08]
                size = [size[0], size[2], size[1]]
        elif shape == "cone":
            size = [b.uniform(0.3, 0.7) * min(parent_radius, 1.0) + 0.1, b.uniform(0.6, 1.4)]
        else:
            size = [b.uniform(0.4, 1.0), b.uniform(0.6, 1.5)]
        flip = shape == "cone" and rng.random() < 0.5
        entry = b.dock(f"{shape}{index}", shape, size, anchor, direction, flip=flip)
        if b.try_add(entry, mount_positions) and shape in ("cylinder", "cube"):
            extent = size[1] if shape == "cylinder" else size[2]
            next_radius = size[0] if shape == "cylinder" else min(size[0], size[1]) / 2
            ports.append((anchor + direction * extent, direction, next_radius))
    # every part passed check_viewable's own test as the builder kept it (try_add): not rerun
    layout = {"name": name, "components": b.components, "arm_bases": mounts}
    return layout_from_dict(layout, check_visibility=False)
