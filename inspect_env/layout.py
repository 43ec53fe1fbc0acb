"""Station layouts: the JSON schema, loading, validation and procedural random stations.

A layout is a list of primitive components with poses plus one or more arm mounts; the schema
is documented in ``assets/stations/README.md``. Every check raises a ``ValueError`` that names
the component and the field, so a hand-written layout can be fixed from the message alone.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

import assets
from inspect_env.shapes import SHAPES, cached_mesh, check_shape, sample_surface, signed_distance

STATIONS_DIR = assets.path("stations")
"""Where the shipped layouts live (``load_layout(name)`` looks here)."""

ARM_REACH = 8.5
"""Distance from an arm mount that the LiDAR can be brought to, metres (see assets/arm)."""

ARM_SHOULDER_HEIGHT = 0.9
"""Distance from an arm mount along its outward normal (+z) to the shoulder-pitch joint, metres
(``assets/arm``: three 0.30 m links). Whatever the joints do, this column is part of the arm, so
it must be clear of every component."""

OVERLAP_TOLERANCE = 0.02
"""How deep one component's surface may sink into another before they overlap, metres.

Docked components touch (a module's end face on another's side); a few centimetres of contact
tolerance keeps those legal while catching interpenetration.
"""

VIEW_STANDOFFS = (1.0, 2.5)
"""Stand-off distances tried by the visibility check, metres."""

SAMPLING_EDGE = 1.0
"""Tessellation edge of the meshes that surface samples are drawn from (any edge is exact
for flat faces; curved ones keep the SAGITTA bound), metres."""


# The fields a layout, a component and an arm base may have (any other is an error).
LAYOUT_FIELDS = ("name", "components", "arm_bases")
COMPONENT_FIELDS = ("name", "shape", "size", "pos", "euler", "quat")
ARM_BASE_FIELDS = ("name", "pos", "euler", "quat")


def _check_fields(entry: dict[str, Any], allowed: tuple[str, ...], where: str) -> None:
    """A ValueError naming ``where`` for the first key of ``entry`` not in ``allowed``."""
    for key in entry:
        if key not in allowed:
            raise ValueError(f"{where}: unknown field {key!r}; allowed: {', '.join(allowed)}")


def _numbers(entry: dict[str, Any], key: str, where: str) -> np.ndarray:
    """Field ``key`` of ``entry`` as a float array, or a ValueError naming ``where`` and it."""
    try:
        return np.asarray(entry[key], dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: field {key!r} must be numbers, got {entry[key]!r}") from None


def _quat_from_entry(entry: dict[str, Any], where: str) -> np.ndarray:
    if "quat" in entry and "euler" in entry:
        raise ValueError(f"{where}: give either field 'euler' or field 'quat', not both")
    if "quat" in entry:
        quat = _numbers(entry, "quat", where)
        if quat.shape != (4,) or not np.all(np.isfinite(quat)):
            raise ValueError(
                f"{where}: field 'quat' must be 4 finite numbers [w, x, y, z], got {quat.tolist()}"
            )
        if np.linalg.norm(quat) < 1e-9:
            raise ValueError(f"{where}: field 'quat' {quat.tolist()} has zero length")
        return quat / np.linalg.norm(quat)
    euler = _numbers(entry, "euler", where) if "euler" in entry else np.zeros(3)
    if euler.shape != (3,) or not np.all(np.isfinite(euler)):
        raise ValueError(
            f"{where}: field 'euler' must be 3 finite angles (intrinsic XYZ, rad), "
            f"got {euler.tolist()}"
        )
    x, y, z, w = Rotation.from_euler("XYZ", euler).as_quat()
    return np.array([w, x, y, z])


def _vector(entry: dict[str, Any], key: str, where: str) -> np.ndarray:
    if key not in entry:
        raise ValueError(f"{where}: missing field {key!r}")
    value = _numbers(entry, key, where)
    if value.shape != (3,) or not np.all(np.isfinite(value)):
        raise ValueError(f"{where}: field {key!r} must be 3 finite numbers, got {entry[key]!r}")
    return value


def rotation_matrix(quat: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = quat
    return Rotation.from_quat([x, y, z, w]).as_matrix()


@dataclass(frozen=True, eq=False)
class Component:
    """One primitive part of the station, posed in the world frame."""

    name: str
    shape: str
    size: tuple[float, ...]
    pos: np.ndarray = field(repr=False)
    quat: np.ndarray = field(repr=False)  # [w, x, y, z], local frame -> world

    rotation: np.ndarray = field(init=False, repr=False)
    """Local-to-world rotation matrix (3, 3)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", rotation_matrix(self.quat))

    def to_local(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) in this component's local frame."""
        return (np.asarray(points_world, dtype=float) - self.pos) @ self.rotation

    def to_world(self, points_local: np.ndarray) -> np.ndarray:
        """Local points (N, 3) in the world frame."""
        return np.asarray(points_local, dtype=float) @ self.rotation.T + self.pos

    def signed_distance(self, points_world: np.ndarray) -> np.ndarray:
        """Exact signed distance (N,) from world points to the nominal component."""
        return signed_distance(self.shape, self.size, self.to_local(points_world))

    def clear_of(self, points_world: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: ``signed_distance(points_world) > margin``, the distance computed only
        for the points near the bounding sphere (the others are farther than ``margin``)."""
        points = np.asarray(points_world, dtype=float).reshape(-1, 3)
        offset = points - self.pos
        reach = self.bounding_radius() + margin
        near = np.einsum("ni,ni->n", offset, offset) <= reach * reach * (1 + 1e-9) + 1e-12
        clear = np.ones(len(points), dtype=bool)
        if near.any():
            clear[near] = self.signed_distance(points[near]) > margin
        return clear

    def bounding_radius(self) -> float:
        """Radius of a sphere about ``pos`` that holds the component."""
        s = np.asarray(self.size)
        if self.shape == "cube":
            return float(np.linalg.norm(s) / 2)
        if self.shape == "pyramid":
            return float(np.hypot(s[0] / np.sqrt(2), s[1] / 2))
        return float(np.hypot(s[0], s[1] / 2))


@dataclass(frozen=True, eq=False)
class ArmBase:
    """An arm mount: the arm's base frame (z = outward normal of the mount)."""

    name: str
    pos: np.ndarray = field(repr=False)
    quat: np.ndarray = field(repr=False)


@dataclass(frozen=True, eq=False)
class Layout:
    """A validated station layout (from :func:`layout_from_dict` or :func:`load_layout`)."""

    name: str
    components: tuple[Component, ...]
    arm_bases: tuple[ArmBase, ...]

    def component_index(self, name: str) -> int:
        """Index of the component called ``name``."""
        for i, component in enumerate(self.components):
            if component.name == name:
                return i
        raise ValueError(f"no component named {name!r}; components: {self.component_names}")

    @property
    def component_names(self) -> list[str]:
        return [c.name for c in self.components]

    def to_dict(self) -> dict[str, Any]:
        """The layout in the JSON schema (quaternions, so it round-trips exactly)."""
        return {
            "name": self.name,
            "components": [
                {
                    "name": c.name,
                    "shape": c.shape,
                    "size": list(c.size),
                    "pos": c.pos.tolist(),
                    "quat": c.quat.tolist(),
                }
                for c in self.components
            ],
            "arm_bases": [
                {"name": b.name, "pos": b.pos.tolist(), "quat": b.quat.tolist()}
                for b in self.arm_bases
            ],
        }

    def save(self, path: str | Path) -> Path:
        """Write the layout as JSON (atomically) and return the path."""
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        tmp.replace(path)
        return path


def shipped_layouts() -> list[str]:
    """Names of the layouts shipped in ``assets/stations``."""
    return sorted(p.stem for p in STATIONS_DIR.glob("*.json"))


def load_layout(name_or_path: str | Path, check_visibility: bool = True) -> Layout:
    """Load and validate a layout: a shipped name (``"gateway-mock"``) or a path to a JSON file."""
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = STATIONS_DIR / f"{name_or_path}.json"
        if not path.exists():
            raise ValueError(
                f"station {str(name_or_path)!r} is neither a shipped layout "
                f"({', '.join(shipped_layouts())}) nor a JSON file"
            )
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"station layout file {str(path)!r} does not exist") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"station layout {str(path)!r} is not valid JSON: {error}") from None
    return layout_from_dict(data, check_visibility=check_visibility)


def parse_component(entry: dict[str, Any], index: int = 0) -> Component:
    """One component from its JSON entry (``index`` only names it in errors)."""
    where = f"component {entry.get('name', f'#{index}')!r}" if isinstance(entry, dict) else ""
    if not isinstance(entry, dict):
        raise ValueError(f"component #{index}: expected an object")
    _check_fields(entry, COMPONENT_FIELDS, where)
    for key in ("name", "shape", "size", "pos"):
        if key not in entry:
            raise ValueError(f"{where}: missing field {key!r}")
    size = _numbers(entry, "size", where)
    check_shape(entry["shape"], size, where)
    return Component(
        name=str(entry["name"]),
        shape=entry["shape"],
        size=tuple(float(s) for s in size),
        pos=_vector(entry, "pos", where),
        quat=_quat_from_entry(entry, where),
    )


def parse_arm_base(entry: dict[str, Any], index: int = 0) -> ArmBase:
    """One arm mount from its JSON entry."""
    if not isinstance(entry, dict) or "name" not in entry:
        raise ValueError(f"arm base #{index}: missing field 'name'")
    where = f"arm base {entry['name']!r}"
    _check_fields(entry, ARM_BASE_FIELDS, where)
    return ArmBase(
        name=str(entry["name"]),
        pos=_vector(entry, "pos", where),
        quat=_quat_from_entry(entry, where),
    )


def layout_from_dict(data: dict[str, Any], check_visibility: bool = True) -> Layout:
    """Parse and validate a layout dictionary in the JSON schema.

    Raises
    ------
    ValueError
        On a missing or unknown field, an unknown shape, a non-positive size, overlapping
        components, a duplicate name, or (with ``check_visibility``) a component no arm mount
        can view.
    """
    if not isinstance(data, dict):
        raise ValueError(
            "layout: expected a JSON object with fields 'name', 'components', 'arm_bases'"
        )
    _check_fields(data, LAYOUT_FIELDS, "layout")
    for key in LAYOUT_FIELDS:
        if key not in data:
            raise ValueError(f"layout: missing field {key!r}")
    if not isinstance(data["components"], list) or not data["components"]:
        raise ValueError("layout: field 'components' must be a non-empty list")
    if not isinstance(data["arm_bases"], list) or not data["arm_bases"]:
        raise ValueError("layout: field 'arm_bases' must be a non-empty list")
    components = [parse_component(entry, i) for i, entry in enumerate(data["components"])]
    bases = [parse_arm_base(entry, i) for i, entry in enumerate(data["arm_bases"])]
    for kind, items in (("component", components), ("arm base", bases)):
        names = [item.name for item in items]
        for name in names:
            if names.count(name) > 1:
                raise ValueError(f"{kind} {name!r}: field 'name' is used more than once")
    layout = Layout(name=str(data["name"]), components=tuple(components), arm_bases=tuple(bases))
    check_overlaps(layout)
    check_arm_bases(layout)
    if check_visibility:
        check_viewable(layout)
    return layout


@lru_cache(maxsize=1024)
def _local_samples(shape: str, size: tuple[float, ...], count: int, seed: int):
    mesh = cached_mesh(shape, size, SAMPLING_EDGE)
    points, faces, _ = sample_surface(mesh, count, np.random.default_rng(seed))
    return points, mesh.face_normals[faces]


def surface_points(component: Component, count: int, seed: int = 0):
    """Area-weighted samples of a component's nominal surface: world points and normals (N, 3)."""
    points, normals = _local_samples(component.shape, component.size, count, seed)
    return component.to_world(points), normals @ component.rotation.T


def overlap_depth(a: Component, b: Component, samples: int = 400) -> float:
    """How deep (metres) component ``a``'s surface sinks into ``b`` (<= 0: no overlap).

    A component that swallows the other's centre counts as infinitely deep.
    """
    if np.linalg.norm(a.pos - b.pos) > a.bounding_radius() + b.bounding_radius():
        return 0.0
    if b.signed_distance(a.pos[None])[0] < -OVERLAP_TOLERANCE:
        return float("inf")
    return float(-b.signed_distance(surface_points(a, samples)[0]).min())


def check_overlaps(layout: Layout) -> None:
    """Raise ``ValueError`` if two components interpenetrate by more than the tolerance."""
    for a in layout.components:
        for b in layout.components:
            if a is not b and (depth := overlap_depth(a, b)) > OVERLAP_TOLERANCE:
                raise ValueError(
                    f"component {a.name!r}: field 'pos' places it inside component {b.name!r} "
                    f"(overlap {depth:.3f} m, tolerance {OVERLAP_TOLERANCE} m)"
                )


def check_arm_bases(layout: Layout) -> None:
    """Raise ``ValueError`` naming an arm base that lies inside a component or faces into one.

    The base point must not sink into a component by more than :data:`OVERLAP_TOLERANCE`, and
    the shoulder column (:data:`ARM_SHOULDER_HEIGHT` along the base's +z) must be clear of
    every component: a mount whose +z points into its module leaves no reachable pose.
    """
    heights = np.linspace(0.1, ARM_SHOULDER_HEIGHT, 9)
    for base in layout.arm_bases:
        column = base.pos + heights[:, None] * rotation_matrix(base.quat)[:, 2]
        for c in layout.components:
            depth = -float(c.signed_distance(base.pos[None])[0])
            if depth > OVERLAP_TOLERANCE:
                raise ValueError(
                    f"arm base {base.name!r}: field 'pos' places it inside component "
                    f"{c.name!r} ({depth:.3f} m deep, tolerance {OVERLAP_TOLERANCE} m)"
                )
            blocked = c.signed_distance(column) < -OVERLAP_TOLERANCE
            if blocked.any():
                raise ValueError(
                    f"arm base {base.name!r}: its orientation (field 'euler' or 'quat') points "
                    f"its +z, the mount's outward normal, into component {c.name!r}: the arm's "
                    f"first {ARM_SHOULDER_HEIGHT} m along +z must be clear (blocked at "
                    f"{heights[blocked.argmax()]:.2f} m)"
                )


class SightLines:
    """The stand-off sight lines of :func:`is_viewable` for one component, and which of them
    are still clear of the components tested so far (:meth:`block`).

    Parameters are those of :func:`is_viewable`.
    """

    def __init__(self, component: Component, bases: np.ndarray, samples: int = 300, seed: int = 1):
        points, normals = surface_points(component, samples, seed=seed)
        self.probes: list[np.ndarray] = []
        """Per stand-off with an eye point in reach: (8, M, 3) probe points at 8 fractions of
        the M sight lines from those eyes back to their surface points."""
        self.clear: list[np.ndarray] = []
        """Per entry of :attr:`probes`: which sight lines are clear so far."""
        for standoff in VIEW_STANDOFFS:
            eye = points + standoff * normals
            near = np.linalg.norm(eye[:, None] - bases[None], axis=2).min(1) <= ARM_REACH
            if not near.any():
                continue
            eye, target = eye[near], points[near]
            self.probes.append(
                np.stack([eye + t * (target - eye) for t in np.linspace(0.1, 0.95, 8)])
            )
            self.clear.append(np.ones(len(eye), dtype=bool))

    def block(self, other: Component) -> list[np.ndarray]:
        """:attr:`clear` once ``other`` is tested too (this object is left as it is)."""
        out = []
        for probes, clear in zip(self.probes, self.clear, strict=True):
            lines = np.flatnonzero(clear)
            clear = clear.copy()
            if len(lines):  # a line is clear when all its probes are
                clear[lines] = other.clear_of(probes[:, lines].reshape(-1, 3)).reshape(8, -1).all(0)
            out.append(clear)
        return out

    @staticmethod
    def viewable(clear: list[np.ndarray]) -> bool:
        """Whether some sight line of ``clear`` (as :meth:`block` returns it) is clear."""
        return any(c.any() for c in clear)


def is_viewable(
    component: Component,
    components: tuple[Component, ...] | list[Component],
    bases: np.ndarray,
    samples: int = 300,
    seed: int = 1,
) -> bool:
    """Whether some surface point of ``component`` has a clear stand-off point in arm reach.

    A stand-off point lies along the outward normal at one of :data:`VIEW_STANDOFFS`, within
    :data:`ARM_REACH` of an arm mount (``bases``: (M, 3) positions), with a clear line of sight
    back to the surface. This is a fast necessary check; the viewpoint library (IK + LiDAR) is
    the full test.
    """
    sight = SightLines(component, bases, samples, seed)
    for other in components:
        sight.clear = sight.block(other)
    return sight.viewable(sight.clear)


def check_viewable(layout: Layout) -> None:
    """Raise ``ValueError`` for a component that no arm mount can plausibly view."""
    bases = np.array([b.pos for b in layout.arm_bases])
    for i, component in enumerate(layout.components):
        if not is_viewable(component, layout.components, bases, seed=i + 1):
            raise ValueError(
                f"component {component.name!r}: field 'pos' puts it where no arm base can view it "
                f"(no clear stand-off point within {ARM_REACH} m of an arm base)"
            )


__all__ = [
    "ARM_REACH",
    "SHAPES",
    "ARM_SHOULDER_HEIGHT",
    "ArmBase",
    "Component",
    "SightLines",
    "Layout",
    "check_arm_bases",
    "check_overlaps",
    "check_viewable",
    "is_viewable",
    "layout_from_dict",
    "load_layout",
    "overlap_depth",
    "rotation_matrix",
    "shipped_layouts",
]
