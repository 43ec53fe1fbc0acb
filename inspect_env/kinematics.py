"""Kinematics of the 7-DoF inspection arm: forward kinematics, collision checks and IK.

The arm is described by ``assets/arm/canadarm.xml`` (see ``assets/arm/README.md``). A station
builder loads that file with :class:`mujoco.MjSpec`, places ``arm_base`` on a mount, adds station
geoms and compiles; :class:`ArmKinematics` then works on the compiled model with its own private
:class:`mujoco.MjData`, so it never disturbs a simulation's state.

Inverse kinematics is damped least squares (DLS) on the ``lidar`` site with a 5-row task: the
3 position rows (metres) and the 2 orientation rows that tilt the boresight (site +z), expressed
in the site's x/y axes and weighted by ``IKConfig.orientation_weight`` (metres per radian). Roll
about the boresight is left free, which gives the 7-DoF arm two redundant degrees of freedom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

import assets
from detector.validation import check_int, check_real

ARM_JOINTS: tuple[str, ...] = (
    "shoulder_roll",
    "shoulder_yaw",
    "shoulder_pitch",
    "elbow_pitch",
    "wrist_pitch",
    "wrist_yaw",
    "wrist_roll",
)
"""Arm hinge joints in chain order (base to end effector)."""

LIDAR_SITE = "lidar"
"""Site on the end effector: +z boresight, +x horizontal scan axis, +y vertical scan axis."""

ARM_BASE_BODY = "arm_base"
"""Root body of the arm (welded to the world at the mount pose)."""

ARM_XML: Path = assets.path("arm", "canadarm.xml")
"""Path of the arm MJCF."""

HOME_QPOS: tuple[float, ...] = (0.0, 0.0, math.pi / 6, math.pi / 2, -math.pi / 6, 0.0, math.pi / 2)
"""Home configuration (radians): upper boom tilted 30 deg towards the base's +x, elbow bent
90 deg, wrist pitched back 30 deg so the LiDAR looks horizontally along the base's +x axis,
about 5.7 m out and 2.2 m above the mount; wrist rolled 90 deg so the scan axes are level
(site +x = base +y) and upright (site +y = base +z). Within limits and collision-free on a flat
mount."""

# IK constants (inspect_env.ik_batch runs the same descents).
MAX_TASK_STEP = 1.0
"""Metres: the position error fed to one DLS step is clipped to this norm."""

STALL_WINDOW = 15
"""DLS iterations without a 1 % improvement of the task error that end a start early."""

_RESTART_DRAWS = 200  # draws tried per restart configuration to find a collision-free one


@dataclass(frozen=True)
class IKConfig:
    """Settings of :meth:`ArmKinematics.solve_ik`.

    Parameters
    ----------
    restarts : int
        Seeded random initial configurations (uniform within the joint limits) tried after
        ``q_init`` and the home pose. ``>= 0``.
    max_iterations : int
        DLS iterations per start. ``>= 1``.
    damping : float
        DLS damping lambda (metres). ``> 0``.
    position_tolerance : float
        Accepted distance between the LiDAR site and the target position, metres. ``> 0``.
    angle_tolerance : float
        Accepted angle between the LiDAR boresight (+z) and the wanted view direction, radians.
        In ``(0, pi)``.
    clearance : float
        Metres. A contact (arm vs station or arm vs non-adjacent arm link) closer than this is a
        collision. ``>= 0`` and at most the arm geoms' MJCF ``margin`` (0.05): MuJoCo reports no
        contact farther apart than the margin.
    seed : int
        Seed of the restart generator. ``>= 0``. The restart configurations are drawn once, so
        ``solve_ik`` is a pure function of its arguments.
    orientation_weight : float
        Metres per radian applied to the orientation rows of the task. ``> 0``.
    max_step : float
        Largest joint change per iteration, radians (the whole step is scaled down to it). ``> 0``.
    """

    restarts: int = 8
    max_iterations: int = 150
    damping: float = 0.05
    position_tolerance: float = 0.005
    angle_tolerance: float = math.radians(0.5)
    clearance: float = 0.05
    seed: int = 0
    orientation_weight: float = 1.0
    max_step: float = 0.3

    def __post_init__(self) -> None:
        owner = "IKConfig"
        check_int(owner, "restarts", self.restarts, 0)
        check_int(owner, "max_iterations", self.max_iterations, 1)
        check_int(owner, "seed", self.seed, 0)
        for name in ("damping", "position_tolerance", "angle_tolerance", "orientation_weight"):
            check_real(owner, name, getattr(self, name), positive=True)
        if self.angle_tolerance >= math.pi:
            raise ValueError(
                f"IKConfig.angle_tolerance must be in (0, pi) radians, got {self.angle_tolerance!r}"
            )
        check_real(owner, "max_step", self.max_step, positive=True)
        check_real(owner, "clearance", self.clearance)


@lru_cache(maxsize=1)
def _arm_limits() -> tuple[np.ndarray, np.ndarray]:
    model = mujoco.MjModel.from_xml_path(str(ARM_XML))
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in ARM_JOINTS]
    return model.jnt_range[ids, 0].copy(), model.jnt_range[ids, 1].copy()


def arm_joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(7,) lower and (7,) upper joint limits of the arm (:data:`ARM_XML`), radians, in
    :data:`ARM_JOINTS` order (read once)."""
    lower, upper = _arm_limits()
    return lower.copy(), upper.copy()


class ArmKinematics:
    """Forward kinematics, collision checking and inverse kinematics of the arm in a model.

    Parameters
    ----------
    model : mujoco.MjModel
        Compiled model containing the arm (``arm_base`` body, the :data:`ARM_JOINTS` hinges and
        the :data:`LIDAR_SITE` site), e.g. a station with the arm mounted on it. Not modified.
    config : IKConfig, optional
        IK and clearance settings (default ``IKConfig()``).

    Attributes
    ----------
    qpos_indices : np.ndarray
        ``(7,)`` int indices of the arm joints into ``model.qpos`` / ``data.qpos``.
    dof_indices : np.ndarray
        ``(7,)`` int indices of the arm joints into ``data.qvel`` / Jacobian columns.
    lower, upper : np.ndarray
        ``(7,)`` joint limits, radians.
    home : np.ndarray
        ``(7,)`` home configuration (:data:`HOME_QPOS`), radians.
    shoulder_position : np.ndarray
        ``(3,)`` world position of the shoulder-roll joint (fixed: the base is welded).
    max_reach : float
        Upper bound of the distance from ``shoulder_position`` to the LiDAR site over all
        configurations, metres (8.6 m, reached with the arm straight).

    Notes
    -----
    An arm geom is a geom of ``arm_base`` or of one of its descendants. Collisions are found with
    ``mj_kinematics`` + ``mj_collision`` on a private ``MjData`` (nothing else is needed: the
    result equals ``mj_forward``'s). Contacts between parent and child bodies and pairs excluded
    in the MJCF ``<contact>`` section never count, and neither do contacts between two non-arm
    geoms. Geoms of bodies welded to the world (``arm_base``, the station) are never tested
    against each other by MuJoCo. MuJoCo's box-capsule collider can miss a capsule that pierces a
    primitive box with both ends outside, so arm capsules are also slab-tested against every
    collidable primitive box (meshes need no such patch).

    The model must not change after construction (joint limits, restarts and the collision
    tables are read once); build a new instance for a new model.
    """

    def __init__(self, model: mujoco.MjModel, config: IKConfig | None = None) -> None:
        self.model = model
        self.config = config if config is not None else IKConfig()
        self._data = mujoco.MjData(model)

        jnt_ids = []
        for name in ARM_JOINTS:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"model has no arm joint {name!r} (expected {ARM_JOINTS})")
            if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"arm joint {name!r} must be a hinge")
            if not model.jnt_limited[jid]:
                raise ValueError(f"arm joint {name!r} must be limited")
            jnt_ids.append(jid)
        self._jnt_ids = np.asarray(jnt_ids, dtype=np.int64)
        self.qpos_indices = model.jnt_qposadr[self._jnt_ids].astype(np.int64)
        self.dof_indices = model.jnt_dofadr[self._jnt_ids].astype(np.int64)
        self.lower = model.jnt_range[self._jnt_ids, 0].astype(np.float64).copy()
        self.upper = model.jnt_range[self._jnt_ids, 1].astype(np.float64).copy()
        for arr in (self.qpos_indices, self.dof_indices, self.lower, self.upper):
            arr.setflags(write=False)
        first = int(self.qpos_indices[0])  # a slice writes qpos faster, where it can
        contiguous = np.array_equal(self.qpos_indices, np.arange(first, first + len(jnt_ids)))
        self._qpos_span = slice(first, first + len(jnt_ids)) if contiguous else self.qpos_indices

        self._site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, LIDAR_SITE)
        if self._site_id < 0:
            raise ValueError(f"model has no site {LIDAR_SITE!r}")
        base_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, ARM_BASE_BODY)
        if base_id < 0:
            raise ValueError(f"model has no body {ARM_BASE_BODY!r}")

        # Arm bodies: arm_base and its descendants (bodies are stored parents first).
        arm_body = np.zeros(model.nbody, dtype=bool)
        arm_body[base_id] = True
        for b in range(base_id + 1, model.nbody):
            arm_body[b] = arm_body[model.body_parentid[b]]
        self._arm_body = arm_body
        self._is_arm_geom = arm_body[model.geom_bodyid]
        # Body pairs that never count as a self-collision: same body, parent/child, MJCF excludes.
        skip = np.eye(model.nbody, dtype=bool)
        for b in range(1, model.nbody):
            p = model.body_parentid[b]
            skip[b, p] = skip[p, b] = True
        for signature in np.asarray(model.exclude_signature).ravel():
            b1, b2 = int(signature) >> 16, int(signature) & 0xFFFF
            skip[b1, b2] = skip[b2, b1] = True
        self._skip_body_pair = skip
        self._init_box_pairs()

        arm_geoms = np.flatnonzero(
            self._is_arm_geom & ((model.geom_contype != 0) | (model.geom_conaffinity != 0))
        )
        if arm_geoms.size == 0:
            raise ValueError("the arm has no collision geoms")
        min_margin = float(model.geom_margin[arm_geoms].min())
        if self.config.clearance > min_margin + 1e-12:
            raise ValueError(
                f"IKConfig.clearance ({self.config.clearance}) exceeds the arm geoms' margin "
                f"({min_margin}); MuJoCo reports no contact beyond the margin, so clearance must "
                f"be <= {min_margin}"
            )
        if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
            raise ValueError("model has contacts disabled; the arm collision check needs them")

        self.home = np.clip(np.asarray(HOME_QPOS, dtype=np.float64), self.lower, self.upper)
        self.home.setflags(write=False)

        # Reach bound: joint anchors are fixed in their bodies, so by the triangle inequality the
        # site is at most the sum of anchor-to-anchor (and last anchor-to-site) distances away.
        d = self._data
        d.qpos[:] = model.qpos0
        mujoco.mj_kinematics(model, d)
        anchors = np.vstack([d.xanchor[self._jnt_ids], d.site_xpos[self._site_id]])
        self.shoulder_position = anchors[0].copy()
        self.shoulder_position.setflags(write=False)
        self.max_reach = float(np.linalg.norm(np.diff(anchors, axis=0), axis=1).sum())
        self._init_wrist_reach(anchors)

        # Preallocated work arrays.
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._jac5 = np.zeros((5, 7))
        self._err5 = np.zeros(5)
        self._gram = np.zeros((5, 5))
        self._sol = np.zeros(5)
        self._dq = np.zeros(7)
        self._damp_eye = (self.config.damping**2) * np.eye(5)

        # Restart configurations: drawn once (so every solve_ik call sees the same ones),
        # uniform within the limits and, where found, collision-free in this model: starts in
        # free space converge to collision-free solutions about twice as often.
        rng = np.random.default_rng(self.config.seed)
        restarts = np.empty((self.config.restarts, 7))
        for i in range(self.config.restarts):
            for _ in range(_RESTART_DRAWS):
                restarts[i] = rng.uniform(self.lower, self.upper)
                self._set_q(restarts[i])
                if not self._contacts(first_only=True):
                    break
        self._restarts = restarts
        self._restarts.setflags(write=False)

    def _init_wrist_reach(self, anchors: np.ndarray) -> None:
        """The wrist bound of :meth:`wrist_reachable`, where the arm has its shape: the
        second joint's anchor fixed, the sixth joint's anchor a fixed distance behind the site
        along the boresight (checked on a few configurations), else no bound."""
        self._wrist_offset = float(np.linalg.norm(anchors[-1] - anchors[5]))
        self._wrist_base = anchors[1].copy()
        self._wrist_reach = float(np.linalg.norm(np.diff(anchors[1:6], axis=0), axis=1).sum())
        d, rng = self._data, np.random.default_rng(0)
        for _ in range(16):
            self._set_q(rng.uniform(self.lower, self.upper))
            wrist = (
                d.site_xpos[self._site_id]
                - self._wrist_offset * d.site_xmat[self._site_id].reshape(3, 3)[:, 2]
            )
            base = d.xanchor[self._jnt_ids[1]]
            if (
                max(
                    np.abs(wrist - d.xanchor[self._jnt_ids[5]]).max(),
                    np.abs(base - self._wrist_base).max(),
                )
                > 1e-9
            ):
                self._wrist_reach = math.inf
                break

    def wrist_reachable(self, positions: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(N,) bool: False where no configuration puts the LiDAR within the IK tolerances of
        ``positions`` (N, 3) looking along unit ``directions`` (N, 3), so :meth:`solve_ik`
        cannot succeed: the wrist point (the sixth joint, a fixed distance behind the site on
        the boresight) would lie beyond the links' reach from the second joint."""
        cfg = self.config
        wrist = np.asarray(positions, float) - self._wrist_offset * np.asarray(directions, float)
        slack = cfg.position_tolerance + self._wrist_offset * cfg.angle_tolerance + 1e-9
        distance = np.linalg.norm(wrist - self._wrist_base, axis=1)
        return distance <= self._wrist_reach + slack

    # ------------------------------------------------------------------ forward kinematics
    def _set_q(self, q: np.ndarray) -> None:
        self._data.qpos[self._qpos_span] = q
        mujoco.mj_kinematics(self.model, self._data)

    def _check_q(self, q: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
        q_arr = np.asarray(q, dtype=np.float64)
        if q_arr.shape != (7,) or not np.all(np.isfinite(q_arr)):
            raise ValueError(f"q must be a finite (7,) joint vector, got shape {q_arr.shape}")
        return q_arr

    def site_pose(
        self, q: np.ndarray | list[float] | tuple[float, ...]
    ) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR site pose in the world frame.

        Parameters
        ----------
        q : array_like
            ``(7,)`` arm joint angles, radians, in :data:`ARM_JOINTS` order.

        Returns
        -------
        position_world : np.ndarray
            ``(3,)`` site position, metres.
        rotation_world : np.ndarray
            ``(3, 3)`` site rotation; columns are the site x (horizontal scan), y (vertical scan)
            and z (boresight) axes in world coordinates.
        """
        self._set_q(self._check_q(q))
        return (
            self._data.site_xpos[self._site_id].copy(),
            self._data.site_xmat[self._site_id].reshape(3, 3).copy(),
        )

    # ------------------------------------------------------------------ collisions
    def _init_box_pairs(self) -> None:
        """Arm-capsule / non-arm-box pairs for the piercing test (see :meth:`_box_piercings`)."""
        m = self.model
        capsule, box = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX
        moving = m.body_weldid[m.geom_bodyid] != 0
        caps = np.flatnonzero(self._is_arm_geom & (m.geom_type == capsule) & moving)
        boxes = np.flatnonzero(~self._is_arm_geom & (m.geom_type == box))
        pairs = []
        for c in caps:
            for b in boxes:
                compatible = (m.geom_contype[c] & m.geom_conaffinity[b]) or (
                    m.geom_contype[b] & m.geom_conaffinity[c]
                )
                excluded = self._excluded(int(m.geom_bodyid[c]), int(m.geom_bodyid[b]))
                if compatible and not excluded:
                    pairs.append((c, b))
        arr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self._pierce_caps, self._pierce_boxes = arr[:, 0], arr[:, 1]
        self._pierce_half_length = m.geom_size[self._pierce_caps, 1][:, None]
        self._pierce_half = m.geom_size[self._pierce_boxes]
        # a capsule axis farther than this from its box's centre cannot pass through the box
        self._pierce_reach = self._pierce_half_length[:, 0] + np.linalg.norm(
            self._pierce_half, axis=1
        )
        self._pierce_cap_ids = np.unique(self._pierce_caps)

    def _excluded(self, body1: int, body2: int) -> bool:
        signatures = np.asarray(self.model.exclude_signature).ravel()
        return bool(
            np.any(signatures == (body1 << 16) + body2)
            or np.any(signatures == (body2 << 16) + body1)
        )

    def _box_piercings(self) -> list[tuple[int, int, float]]:
        """Arm capsules whose axis segment passes through a primitive box geom.

        MuJoCo's box-capsule collider reports no contact when a capsule pierces a box with both
        segment ends outside it (observed in MuJoCo 3.x / 4.0.1); mesh, cylinder and other
        colliders do not have this gap. A slab test on the capsule axis closes it. The reported
        distance is ``-radius``, a bound on the penetration.
        """
        if self._pierce_caps.size == 0:
            return []
        cap_pos, cap_axis, box_pos, box_rot = self._pierce_poses()
        hit = self._pierced_near(cap_pos[None], cap_axis[None], box_pos, box_rot)[0]
        caps, boxes = self._pierce_caps[hit], self._pierce_boxes[hit]
        radius = self.model.geom_size[caps, 0]
        return [(int(c), int(b), -float(r)) for c, b, r in zip(caps, boxes, radius, strict=True)]

    def _pierce_poses(self) -> tuple[np.ndarray, ...]:
        """Capsule centres and axes, box positions and rotations of the piercing pairs now."""
        d = self._data
        caps, boxes = self._pierce_caps, self._pierce_boxes
        return (
            d.geom_xpos[caps],
            d.geom_xmat[caps, 2::3],  # capsule axes (third column of each rotation)
            d.geom_xpos[boxes],
            d.geom_xmat[boxes].reshape(-1, 3, 3),
        )

    def _pierced_near(
        self, cap_pos: np.ndarray, cap_axis: np.ndarray, box_pos: np.ndarray, box_rot: np.ndarray
    ) -> np.ndarray:
        """(B, P) bool: :meth:`_pierced` of the pairs of ``B`` configurations (capsule poses
        (B, P, 3), box poses (P, 3) and (P, 3, 3)), run only where the capsule's axis segment
        can reach its box (the others are False: the segment stays outside the box's
        circumsphere)."""
        offset = cap_pos - box_pos
        near = np.sqrt(np.einsum("bpi,bpi->bp", offset, offset)) <= self._pierce_reach + 1e-9
        out = np.zeros(near.shape, dtype=bool)
        if near.any():
            row, pair = np.nonzero(near)
            out[row, pair] = self._pierced(
                cap_pos[row, pair], cap_axis[row, pair], box_pos[pair], box_rot[pair], pair
            )
        return out

    def _pierced(
        self,
        cap_pos: np.ndarray,
        cap_axis: np.ndarray,
        box_pos: np.ndarray,
        box_rot: np.ndarray,
        pairs: np.ndarray,
    ) -> np.ndarray:
        """(N,) bool slab test of capsule segments against boxes: poses (N, 3), (N, 3),
        (N, 3) and (N, 3, 3) of ``N`` instances of the piercing pairs ``pairs`` (N,)."""
        axis = cap_axis * self._pierce_half_length[pairs]
        start = np.einsum("...pji,...pj->...pi", box_rot, cap_pos - axis - box_pos)  # box frame
        delta = np.einsum("...pji,...pj->...pi", box_rot, 2.0 * axis)
        half = self._pierce_half[pairs]
        parallel = np.abs(delta) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - start) / delta
            t2 = (half - start) / delta
        inside = np.abs(start) <= half
        t_in = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        t_out = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        return np.maximum(t_in.max(axis=-1), 0.0) <= np.minimum(t_out.min(axis=-1), 1.0)

    def _mujoco_contacts(self) -> list[tuple[int, int, float]]:
        """Counted contacts MuJoCo finds for the configuration already set."""
        mujoco.mj_collision(self.model, self._data)
        return self._counted_contacts()

    def _counted_contacts(self) -> list[tuple[int, int, float]]:
        """The counted ones of the contacts of the last collision pass."""
        m, d = self.model, self._data
        ncon = d.ncon
        if not ncon:
            return []
        contact = d.contact
        geoms = np.asarray(contact.geom).reshape(ncon, 2)
        dists = np.asarray(contact.dist).reshape(ncon)
        arm1 = self._is_arm_geom[geoms[:, 0]]
        arm2 = self._is_arm_geom[geoms[:, 1]]
        bodies = m.geom_bodyid[geoms]
        keep = (arm1 | arm2) & (dists < self.config.clearance)
        keep &= ~(arm1 & arm2 & self._skip_body_pair[bodies[:, 0], bodies[:, 1]])
        return [
            (int(g[0]), int(g[1]), float(r)) for g, r in zip(geoms[keep], dists[keep], strict=True)
        ]

    def _contacts(self, first_only: bool = False) -> list[tuple[int, int, float]]:
        """Counted contacts ``(geom1, geom2, dist)`` for the configuration already set.

        With ``first_only`` the box-piercing test is skipped once MuJoCo found a contact.
        """
        found = self._mujoco_contacts()
        if found and first_only:
            return found
        seen = {(g1, g2) for g1, g2, _ in found} | {(g2, g1) for g1, g2, _ in found}
        found.extend(p for p in self._box_piercings() if (p[0], p[1]) not in seen)
        return found

    def in_collision_many(self, qs: np.ndarray) -> np.ndarray:
        """(B,) bool: :meth:`in_collision` of each configuration of ``qs`` (B, 7), radians.

        MuJoCo's collision pass runs per configuration (reading the arm's capsule poses as one
        slice of geoms); the box-piercing test runs once for all of them, on the pairs whose
        capsule can reach its box.
        """
        qs = np.asarray(qs, dtype=np.float64).reshape(-1, 7)
        out = np.zeros(len(qs), dtype=bool)
        m, d = self.model, self._data
        caps = self._pierce_cap_ids  # each capsule once; only the arm moves between configs
        span = slice(int(caps.min()), int(caps.max()) + 1) if caps.size else slice(0, 0)
        cap_pos = np.empty((len(qs), span.stop - span.start, 3))  # geoms caps[0] to caps[-1]
        cap_mat = np.empty((len(qs), span.stop - span.start, 9))
        qpos, xpos, xmat = d.qpos, d.geom_xpos, d.geom_xmat  # views of d's buffers
        index = self._qpos_span
        for i, q in enumerate(qs):
            qpos[index] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            if d.ncon:
                out[i] = bool(self._counted_contacts())
            cap_pos[i], cap_mat[i] = xpos[span], xmat[span]
        if self._pierce_caps.size > 0:
            pair = self._pierce_caps - span.start
            box_pos = d.geom_xpos[self._pierce_boxes]
            box_rot = d.geom_xmat[self._pierce_boxes].reshape(-1, 3, 3)
            out |= self._pierced_near(
                cap_pos[:, pair], cap_mat[:, pair, 2::3], box_pos, box_rot
            ).any(-1)
        return out

    def in_collision(self, q: np.ndarray | list[float] | tuple[float, ...]) -> bool:
        """Whether configuration ``q`` violates the clearance.

        Parameters
        ----------
        q : array_like
            ``(7,)`` arm joint angles, radians.

        Returns
        -------
        bool
            True when an arm geom is nearer than ``config.clearance`` to a non-arm geom or to an
            arm geom of a non-adjacent link (penetration counts as negative distance).
        """
        self._set_q(self._check_q(q))
        return bool(self._contacts(first_only=True))

    def collision_pairs(
        self, q: np.ndarray | list[float] | tuple[float, ...]
    ) -> list[tuple[str, str, float]]:
        """Counted contacts at ``q`` as ``(geom1 name, geom2 name, distance)``; for diagnostics.

        Unnamed geoms are reported as ``"geom<id>"``. Distances are metres, negative when
        penetrating.
        """
        self._set_q(self._check_q(q))

        def name(g: int) -> str:
            return mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"

        return [(name(g1), name(g2), dist) for g1, g2, dist in self._contacts()]

    # ------------------------------------------------------------------ inverse kinematics
    def _descend(
        self, q0: np.ndarray, target: np.ndarray, direction: np.ndarray
    ) -> np.ndarray | None:
        """DLS from ``q0``; the final configuration when both tolerances are met, else None.

        The hot loop works on Python floats and preallocated arrays: small-array numpy calls
        (``np.cross``, ``np.linalg.solve``) cost more than the MuJoCo calls here.
        """
        m, d, cfg = self.model, self._data, self.config
        lo, hi = self.lower, self.upper
        qidx, didx = self.qpos_indices, self.dof_indices
        jacp, jacr, jac5, err5 = self._jacp, self._jacr, self._jac5, self._err5
        gram, sol, dq = self._gram, self._sol, self._dq
        damp_eye = self._damp_eye
        sid = self._site_id
        pos_view = d.site_xpos[sid]
        rot_view = d.site_xmat[sid].reshape(3, 3)
        rot_xy_t = rot_view.T[:2]  # rows: site x and y axes in world coordinates
        w = cfg.orientation_weight
        ptol, atol = cfg.position_tolerance, cfg.angle_tolerance
        max_step = cfg.max_step
        tx, ty, tz = target.tolist()
        dx, dy, dz = direction.tolist()

        q = np.clip(q0, lo, hi)
        best = math.inf
        best_iter = 0
        for it in range(cfg.max_iterations + 1):
            d.qpos[qidx] = q
            mujoco.mj_kinematics(m, d)
            px, py, pz = pos_view.tolist()
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot_view.tolist()
            ex, ey, ez = tx - px, ty - py, tz - pz
            dist = math.sqrt(ex * ex + ey * ey + ez * ez)
            # cross(z_site, direction) and the angle between them.
            cx = r12 * dz - r22 * dy
            cy = r22 * dx - r02 * dz
            cz = r02 * dy - r12 * dx
            sin_a = math.sqrt(cx * cx + cy * cy + cz * cz)
            angle = math.atan2(sin_a, r02 * dx + r12 * dy + r22 * dz)
            if dist <= ptol and angle <= atol:
                return q
            if it == cfg.max_iterations:
                break
            total = dist + w * angle  # stall detection on the weighted task error
            if total < 0.99 * best:
                best, best_iter = total, it
            elif it - best_iter >= STALL_WINDOW:
                break
            # Rotation vector turning z_site onto direction, in site x / y components.
            if sin_a > 1e-9:
                scale = w * angle / sin_a
                ox = scale * (r00 * cx + r10 * cy + r20 * cz)
                oy = scale * (r01 * cx + r11 * cy + r21 * cz)
            else:  # aligned (angle ~ 0) or anti-parallel: rotate about site x
                ox, oy = w * angle, 0.0
            if dist > MAX_TASK_STEP:
                shrink = MAX_TASK_STEP / dist
                ex, ey, ez = ex * shrink, ey * shrink, ez * shrink
            err5[:] = (ex, ey, ez, ox, oy)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            jac5[:3] = jacp[:, didx]
            np.matmul(rot_xy_t, jacr[:, didx], out=jac5[3:])
            jac5[3:] *= w
            # dq = J^T (J J^T + lambda^2 I)^-1 e, Cholesky on the 5x5 Gram matrix.
            np.matmul(jac5, jac5.T, out=gram)
            gram += damp_eye
            mujoco.mju_cholFactor(gram, 0.0)
            mujoco.mju_cholSolve(sol, gram, err5)
            np.matmul(jac5.T, sol, out=dq)
            step = float(np.abs(dq).max())
            if step > max_step:
                dq *= max_step / step
            q = q + dq
            np.minimum(np.maximum(q, lo, out=q), hi, out=q)
        return None

    def solve_ik(
        self,
        position: np.ndarray | list[float] | tuple[float, ...],
        direction: np.ndarray | list[float] | tuple[float, ...],
        q_init: np.ndarray | list[float] | tuple[float, ...] | None = None,
    ) -> np.ndarray | None:
        """Joint angles that put the LiDAR at ``position`` looking along ``direction``.

        Damped least squares on the LiDAR site (position and boresight direction; roll about the
        boresight is free), clamped to the joint limits every iteration, with the step capped at
        ``config.max_step``; a start ends early when the error stalls. Starts tried in order:
        ``q_init`` (if given), the home pose, then ``config.restarts`` random configurations
        (drawn once per instance from ``config.seed``, uniform within the limits and
        collision-free in this model). The first start that converges within both tolerances to
        a configuration that is not :meth:`in_collision` wins. Targets farther than
        :attr:`max_reach` from the shoulder return None at once.

        Parameters
        ----------
        position : array_like
            ``(3,)`` wanted site position in the world frame, metres.
        direction : array_like
            ``(3,)`` wanted boresight (site +z) direction in the world frame; normalised here.
        q_init : array_like, optional
            ``(7,)`` first initial guess, radians (clipped to the limits).

        Returns
        -------
        np.ndarray or None
            ``(7,)`` float64 joint angles within the limits, or None when no start succeeds.
            Depends only on the arguments (and the model / config), never on other MjData.
        """
        target = np.asarray(position, dtype=np.float64)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ValueError(f"position must be a finite (3,) vector, got shape {target.shape}")
        view = np.asarray(direction, dtype=np.float64)
        norm = float(np.linalg.norm(view)) if view.shape == (3,) else 0.0
        if not math.isfinite(norm) or norm < 1e-12:
            raise ValueError("direction must be a finite, non-zero (3,) vector")
        view = view / norm

        cfg = self.config
        reach = float(np.linalg.norm(target - self.shoulder_position))
        if reach > self.max_reach + cfg.position_tolerance:
            return None

        starts: list[np.ndarray] = []
        if q_init is not None:
            starts.append(self._check_q(q_init))
        starts.append(self.home)
        starts.extend(self._restarts)

        for q0 in starts:
            q = self._descend(q0, target, view)
            if q is None:
                continue
            self._set_q(q)
            if not self._contacts(first_only=True):
                return np.array(q, dtype=np.float64)
        return None
