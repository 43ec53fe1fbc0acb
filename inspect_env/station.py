"""Assembly of the simulated world: station meshes (with damage) + the arm, in one MjModel.

:func:`build_station` places damage sites on the layout's components, damages their meshes,
adds them as static mesh geoms to the arm's MJCF through ``mujoco.MjSpec``, compiles one
``MjModel`` and returns a :class:`Station` that owns the model, its data, the ground truth
(damage sites, surface samples for coverage) and the arm's kinematics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import mujoco
import numpy as np
import trimesh

from inspect_env.damage import Crater, DamageConfig, damage_mesh, sample_crater
from inspect_env.kinematics import ARM_JOINTS, ARM_XML, LIDAR_SITE, ArmKinematics, IKConfig
from inspect_env.layout import Component, Layout, surface_points
from inspect_env.shapes import cached_mesh, primitive_mesh, sample_surface

STATION_GROUP = 0
"""MuJoCo geom group of the station's (damaged) meshes: the LiDAR sees only this group."""

COLLIDER_GROUP = 3
"""Geom group of the invisible nominal-shape colliders (hidden in renders by default)."""


SURFACE_DENSITY = 100.0
"""Ground-truth surface samples per square metre (about one per 10 cm x 10 cm)."""

SITE_VIEW_CLEARANCE = 0.15
"""A damage site needs this much free space along its normal (up to 1 m out), metres."""

COMPONENT_RGBA = np.array([0.78, 0.80, 0.84, 1.0])


@dataclass(frozen=True)
class DamageSite:
    """Ground truth for one damage site (world frame, metres)."""

    site_id: int
    component_id: int
    component: str
    center_world: np.ndarray = field(repr=False)
    normal_world: np.ndarray = field(repr=False)
    radius: float
    depth: float
    """The largest inward displacement the site really applied."""
    face_ids: np.ndarray = field(repr=False)
    """Faces of the component's damaged mesh (``Station.meshes[component_id]``) it changed."""
    crater: Crater = field(repr=False)
    """The pattern's parameters, in the component's local frame."""


@dataclass(frozen=True)
class SurfaceSamples:
    """Ground-truth samples of the station's visible surface, for coverage counting."""

    points_world: np.ndarray  # (N, 3) float32
    normals_world: np.ndarray  # (N, 3) float32
    component_id: np.ndarray  # (N,) int32

    def __len__(self) -> int:
        return len(self.component_id)


class Station:
    """A compiled station with its arm: the model, its state and the ground truth.

    Build one with :func:`build_station`. Attributes are read-only by convention; move the arm
    with :meth:`set_arm`.
    """

    def __init__(
        self,
        layout: Layout,
        model: mujoco.MjModel,
        meshes: list[trimesh.Trimesh],
        sites: list[DamageSite],
        surface: SurfaceSamples,
        base: str,
        ik_config: IKConfig,
        seed: int,
    ) -> None:
        self.layout = layout
        self.model = model
        self.data = mujoco.MjData(model)
        self.meshes = meshes
        """Damaged component meshes, each in its component's local frame."""
        self.sites = sites
        self.surface = surface
        self.base = base
        self.seed = seed
        self.kinematics = ArmKinematics(model, ik_config)
        self.lidar_site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, LIDAR_SITE)
        self.geom_component = np.full(model.ngeom, -1, dtype=np.int32)
        """Component index of every geom (-1 for the arm's geoms)."""
        self.component_geom = np.empty(len(layout.components), dtype=np.int32)
        """Each component's (damaged) mesh geom, in :data:`STATION_GROUP`."""
        for i, component in enumerate(layout.components):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, component.name)
            self.geom_component[gid] = i
            self.component_geom[i] = gid
        self.ray_model = nominal_model(layout)
        """The components' exact nominal shapes alone, geom ``i`` for component ``i`` (shared
        by every station of the layout; see :func:`nominal_model`)."""
        self.ray_data = mujoco.MjData(self.ray_model)
        mujoco.mj_kinematics(self.ray_model, self.ray_data)
        self.site_component = np.array([s.component_id for s in sites], dtype=np.int32)
        self.set_arm(self.kinematics.home)

    @property
    def components(self) -> tuple[Component, ...]:
        return self.layout.components

    @property
    def arm_q(self) -> np.ndarray:
        """The arm's joint vector (7,), radians."""
        return self.data.qpos[self.kinematics.qpos_indices].copy()

    def set_arm(self, q: Sequence[float] | np.ndarray) -> None:
        """Put the arm at joint vector ``q`` (7,) and update the kinematics."""
        q = np.asarray(q, dtype=float)
        if q.shape != (len(ARM_JOINTS),) or not np.all(np.isfinite(q)):
            raise ValueError(
                f"q must be {len(ARM_JOINTS)} finite joint angles, got shape {q.shape}"
            )
        k = self.kinematics
        if np.any(q < k.lower - 1e-9) or np.any(q > k.upper + 1e-9):
            raise ValueError("q is outside the joint limits (see Station.kinematics.lower/upper)")
        self.data.qpos[k.qpos_indices] = q
        mujoco.mj_kinematics(self.model, self.data)

    def sensor_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The LiDAR's pose now: position (3,) and rotation matrix (3, 3), sensor -> world."""
        position = self.data.site_xpos[self.lidar_site_id].copy()
        rotation = self.data.site_xmat[self.lidar_site_id].reshape(3, 3).copy()
        return position, rotation

    def solve_ik(
        self, position: np.ndarray | Sequence[float], look_at: np.ndarray | Sequence[float]
    ) -> np.ndarray | None:
        """Joint vector putting the LiDAR at ``position`` looking at ``look_at``, or None.

        None means unreachable: out of reach, beyond the joint limits, or every solution found
        collides with the station or with the arm itself. Deterministic; the arm is not moved.
        """
        origin = np.asarray(position, dtype=float)
        direction = np.asarray(look_at, dtype=float) - origin
        if np.linalg.norm(direction) < 1e-9:
            raise ValueError("look_at must differ from position")
        return self.kinematics.solve_ik(origin, direction / np.linalg.norm(direction))

    def in_collision(self, q: Sequence[float] | np.ndarray | None = None) -> bool:
        """Whether the arm at ``q`` (default: now) is closer than the clearance to anything."""
        return self.kinematics.in_collision(self.arm_q if q is None else np.asarray(q, float))

    @property
    def center(self) -> np.ndarray:
        """Centre of the station's bounding box, world frame."""
        lo, hi = self.bounds
        return (lo + hi) / 2

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (lo, hi) of the station's components."""
        pts = self.surface.points_world
        return pts.min(0).astype(float), pts.max(0).astype(float)


def build_station(
    layout: Layout,
    damage: DamageConfig | None = None,
    seed: int = 0,
    base: int | str = 0,
    ik_config: IKConfig | None = None,
) -> Station:
    """Damage the layout's components, mount the arm and compile the world.

    Parameters
    ----------
    layout : a validated :class:`Layout` (see :func:`inspect_env.load_layout`).
    damage : how many damage sites and which tier; default none.
    seed : seeds site placement and the crater patterns; same seed, same station.
    base : the arm mount to use, by index or name.
    ik_config : inverse kinematics settings.
    """
    damage = damage or DamageConfig()
    base_entry = _pick_base(layout, base)
    rng = np.random.default_rng(seed)
    nominal = [primitive_mesh(c.shape, c.size) for c in layout.components]
    craters = _place_craters(layout, nominal, damage, rng)
    meshes, sites = [], []
    for i, component in enumerate(layout.components):
        mine = [(sid, crater) for sid, (cid, crater) in enumerate(craters) if cid == i]
        if not mine:
            meshes.append(nominal[i])
            continue
        damaged = damage_mesh(nominal[i], [crater for _, crater in mine])
        meshes.append(damaged.mesh)
        rotation = component.rotation
        for k, (sid, crater) in enumerate(mine):
            sites.append(
                DamageSite(
                    site_id=sid,
                    component_id=i,
                    component=component.name,
                    center_world=component.to_world(crater.center[None])[0],
                    normal_world=rotation @ crater.normal,
                    radius=crater.radius,
                    depth=float(damaged.max_depths[k]),
                    face_ids=np.flatnonzero(damaged.face_site == k),
                    crater=crater,
                )
            )
    sites.sort(key=lambda s: s.site_id)
    model = _compile(layout, meshes, base_entry)
    return Station(
        layout,
        model,
        meshes,
        sites,
        surface_samples(layout),
        base_entry.name,
        ik_config or IKConfig(),
        seed,
    )


def _pick_base(layout: Layout, base: int | str):
    names = [b.name for b in layout.arm_bases]
    if isinstance(base, str):
        if base not in names:
            raise ValueError(
                f"base {base!r} is not an arm base of {layout.name!r}; allowed: {names}"
            )
        return layout.arm_bases[names.index(base)]
    if not 0 <= base < len(names):
        raise ValueError(f"base index {base} out of range; {layout.name!r} has {len(names)} bases")
    return layout.arm_bases[base]


def _place_craters(
    layout: Layout,
    nominal: list[trimesh.Trimesh],
    damage: DamageConfig,
    rng: np.random.Generator,
    max_tries: int = 200,
) -> list[tuple[int, Crater]]:
    """Draw damage sites on visible, uncovered surface, apart from each other and the mounts."""
    n_sites = damage.sample_n_sites(rng)
    areas = np.array([m.area for m in nominal])
    placed: list[tuple[int, Crater]] = []
    centres_world: list[tuple[np.ndarray, float]] = []
    mounts = np.array([b.pos for b in layout.arm_bases])
    for _ in range(n_sites):
        for _attempt in range(max_tries):
            cid = int(rng.choice(len(areas), p=areas / areas.sum()))
            component, mesh = layout.components[cid], nominal[cid]
            points, faces, _ = sample_surface(mesh, 1, rng)
            center_local = points[0]
            crater = sample_crater(rng, center_local, mesh.face_normals[faces[0]], damage)
            center = component.to_world(center_local[None])[0]
            normal = component.rotation @ crater.normal
            if _site_is_clear(layout, cid, center, normal, crater.radius, centres_world, mounts):
                placed.append((cid, crater))
                centres_world.append((center, crater.radius))
                break
        else:
            raise ValueError(
                f"damage: could not place {n_sites} sites of tier {damage.tier!r} on "
                f"{layout.name!r} (field 'n_sites' too large for the free surface)"
            )
    return placed


def _site_is_clear(
    layout: Layout,
    cid: int,
    center: np.ndarray,
    normal: np.ndarray,
    radius: float,
    others: list[tuple[np.ndarray, float]],
    mounts: np.ndarray,
) -> bool:
    for other_center, other_radius in others:
        if np.linalg.norm(center - other_center) < 2.0 * (radius + other_radius):
            return False
    if np.linalg.norm(mounts - center, axis=1).min() < radius + 1.0:
        return False
    probes = center + np.outer([0.05, 0.25, 0.5, 1.0], normal)
    for j, other in enumerate(layout.components):
        if j == cid:
            continue
        if other.signed_distance(center[None])[0] < radius + SITE_VIEW_CLEARANCE:
            return False
        if other.signed_distance(probes).min() < SITE_VIEW_CLEARANCE:
            return False
    return True


def surface_samples(layout: Layout, density: float = SURFACE_DENSITY) -> SurfaceSamples:
    """Ground-truth samples of the layout's visible surface (cached per layout and density).

    Samples that lie on a face touching another component (a docking interface) are dropped:
    no sensor can ever see them, so they must not count against coverage.
    """
    return _cached_samples(layout, float(density))


@lru_cache(maxsize=32)
def _cached_samples(layout: Layout, density: float) -> SurfaceSamples:
    points, normals, ids = [], [], []
    for i, component in enumerate(layout.components):
        area = cached_mesh(component.shape, component.size).area
        p, n = surface_points(component, max(1, int(round(area * density))), seed=1000 + i)
        probe = p + 0.03 * n
        free = np.ones(len(p), dtype=bool)
        for j, other in enumerate(layout.components):
            if j != i:
                free &= other.clear_of(probe)
        points.append(p[free])
        normals.append(n[free])
        ids.append(np.full(int(free.sum()), i, dtype=np.int32))
    return SurfaceSamples(
        np.concatenate(points).astype(np.float32),
        np.concatenate(normals).astype(np.float32),
        np.concatenate(ids),
    )


@lru_cache(maxsize=1)
def _arm_xml() -> str:
    return ARM_XML.read_text()


def _compile(layout: Layout, meshes: list[trimesh.Trimesh], base) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_string(_arm_xml())
    spec.meshdir = str(ARM_XML.parent)
    arm_base = spec.body("arm_base")
    arm_base.pos = base.pos
    arm_base.quat = base.quat
    for component, mesh in zip(layout.components, meshes, strict=True):
        _add_mesh(spec, f"{component.name}_mesh", mesh)
        geom = spec.worldbody.add_geom()
        geom.name = component.name
        geom.type = mujoco.mjtGeom.mjGEOM_MESH
        geom.meshname = f"{component.name}_mesh"
        geom.pos = component.pos
        geom.quat = component.quat
        geom.group = STATION_GROUP
        geom.rgba = COMPONENT_RGBA
        geom.contype = geom.conaffinity = 0  # rays and rendering only; see _add_collider
        _add_collider(spec, component)
    _add_scene(spec, layout)
    return spec.compile()


def _add_mesh(spec: mujoco.MjSpec, name: str, mesh: trimesh.Trimesh) -> None:
    spec_mesh = spec.add_mesh()
    spec_mesh.name = name
    # plain lists convert to MjSpec's vectors about 3x faster than numpy arrays
    spec_mesh.uservert = mesh.vertices.ravel().tolist()
    spec_mesh.userface = mesh.faces.ravel().tolist()


@lru_cache(maxsize=32)
def nominal_model(layout: Layout) -> mujoco.MjModel:
    """A model of the layout's exact nominal shapes alone, for fast ray casting (cached).

    Geom ``i`` is component ``i``: MuJoCo's box or cylinder for a cube or a cylinder (exact:
    a mesh's cylinder is a polygon within ``shapes.SAGITTA`` inside it), the nominal mesh for
    a cone or a pyramid, which MuJoCo lacks. It holds no arm and no damage, so a ray costs
    little (``mj_multiRay`` visits every geom of a model for every ray); damage never moves a
    surface outward, so what it hits bounds the station's hits (:mod:`inspect_env.raycast`).
    """
    spec = mujoco.MjSpec()
    for component in layout.components:
        geom = _placed_geom(spec, component, "nominal", STATION_GROUP)
        geom.rgba = COMPONENT_RGBA  # MuJoCo's rays skip fully transparent geoms
        geom.contype = geom.conaffinity = 0
        if not _set_primitive(geom, component):
            _add_mesh(spec, f"{component.name}_mesh", cached_mesh(component.shape, component.size))
            geom.type = mujoco.mjtGeom.mjGEOM_MESH
            geom.meshname = f"{component.name}_mesh"
    return spec.compile()


def _add_collider(spec: mujoco.MjSpec, component: Component) -> None:
    """The component's nominal convex shape as an invisible collision geom (group 3).

    Damage is millimetres to centimetres deep, far below the arm's clearance, so collisions
    use MuJoCo's native box and cylinder and small convex meshes for cones and pyramids; the
    damaged triangle meshes then need no convex hull, which halves compile time.
    """
    geom = _placed_geom(spec, component, "collider", COLLIDER_GROUP)
    geom.rgba = [0.5, 0.5, 0.5, 0.0]
    if not _set_primitive(geom, component):
        mesh = spec.add_mesh()
        mesh.name = f"{component.name}_hull"
        mesh.uservert = _hull_vertices(component.shape, tuple(component.size)).ravel().tolist()
        geom.type = mujoco.mjtGeom.mjGEOM_MESH
        geom.meshname = mesh.name


def _placed_geom(spec: mujoco.MjSpec, component: Component, role: str, group: int):
    """A new world geom named ``<component>_<role>`` at the component's pose."""
    geom = spec.worldbody.add_geom()
    geom.name = f"{component.name}_{role}"
    geom.pos = component.pos
    geom.quat = component.quat
    geom.group = group
    return geom


def _set_primitive(geom, component: Component) -> bool:
    """Make ``geom`` MuJoCo's exact box or cylinder for a cube or cylinder component; False
    (geom untouched) for the shapes MuJoCo lacks (cone, pyramid)."""
    size = np.asarray(component.size, dtype=float)
    if component.shape == "cube":
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        geom.size = size / 2
    elif component.shape == "cylinder":
        geom.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        geom.size = [size[0], size[1] / 2, 0.0]
    else:
        return False
    return True


@lru_cache(maxsize=256)
def _hull_vertices(shape: str, size: tuple[float, ...]) -> np.ndarray:
    """Vertices of a cone's (circumscribed 32-gon) or a pyramid's convex hull, local frame."""
    r, height = size
    if shape == "pyramid":
        s = r / 2
        base = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    else:
        angles = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        base = r / np.cos(np.pi / 32) * np.stack([np.cos(angles), np.sin(angles)], 1)
    ring = np.column_stack([base, np.full(len(base), -height / 2)])
    return np.vstack([ring, [[0.0, 0.0, height / 2]]])


def _add_scene(spec: mujoco.MjSpec, layout: Layout) -> None:
    """Lights and statistics so the default free camera frames the whole station."""
    lo = np.min([c.pos - c.bounding_radius() for c in layout.components], axis=0)
    hi = np.max([c.pos + c.bounding_radius() for c in layout.components], axis=0)
    center, extent = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
    spec.stat.center = center
    spec.stat.extent = extent
    spec.visual.map.zfar = 50.0
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    for k, direction in enumerate(([-0.4, -0.3, -1.0], [0.5, 0.6, -0.3])):
        light = spec.worldbody.add_light()
        light.name = f"sun{k}"
        light.pos = center - 3 * extent * np.asarray(direction)
        light.dir = direction
        light.diffuse = [0.6, 0.6, 0.6] if k == 0 else [0.3, 0.3, 0.35]
