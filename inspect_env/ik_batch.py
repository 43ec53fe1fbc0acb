"""Damped-least-squares IK of the arm on many starts at once, in numpy.

:class:`Descents` is a pool of DLS descents (the ones :meth:`ArmKinematics.solve_ik` runs one
at a time: same task, damping, step cap, joint clamping and stall rule), advanced together one
iteration per :meth:`Descents.step`. Descents join and leave the pool between steps, so a
caller can keep it full while it walks its own start order (see
:mod:`inspect_env.env.viewpoint_search`). Forward kinematics and the site Jacobian come from
the compiled model's serial chain (one hinge per body, ``arm_base`` to the ``lidar`` site),
computed as ``mj_kinematics`` / ``mj_jacSite`` do, on component-major arrays ((3, B) vectors,
(3, 7, B) joint anchors and axes) so that every numpy operation runs over contiguous rows of
the whole pool.
"""

from __future__ import annotations

import math
from typing import Any, cast

import mujoco
import numpy as np

from inspect_env.kinematics import (
    ARM_BASE_BODY,
    MAX_TASK_STEP,
    STALL_WINDOW,
    ArmKinematics,
)


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


class ArmChain:
    """Forward kinematics of the arm's serial chain for (B, 7) joint vectors at once.

    Rotations are kept as their three columns, (B, 3) arrays each, so every product with a
    constant matrix is a few scaled sums; hinge axes must be coordinate axes of their bodies
    (as in ``assets/arm/canadarm.xml``).
    """

    def __init__(self, kinematics: ArmKinematics) -> None:
        m = kinematics.model
        base_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ARM_BASE_BODY)
        site = kinematics._site_id
        chain = []
        body = int(m.site_bodyid[site])
        while body != base_id:
            chain.append(body)
            body = int(m.body_parentid[body])
        chain.reverse()
        joints = [int(m.body_jntadr[b]) for b in chain]
        if [int(m.body_jntnum[b]) for b in chain] != [1] * len(chain) or joints != list(
            kinematics._jnt_ids
        ):
            raise ValueError("the arm must be a serial chain with one hinge per body, in order")
        data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, data)  # arm_base is welded: its world pose is fixed
        self._base_pos = data.xpos[base_id].copy()
        self._base_rot = data.xmat[base_id].reshape(3, 3).copy()
        self._body_pos = m.body_pos[chain].astype(np.float64)
        self._body_rot = [_unless_identity(_quat_to_mat(m.body_quat[b])) for b in chain]
        self._jnt_pos = m.jnt_pos[joints].astype(np.float64)
        self._hinges = []  # (axis index a, sign): rotation about +-e_a of the body frame
        for j in joints:
            axis = m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j])
            a = int(np.argmax(np.abs(axis)))
            if abs(abs(axis[a]) - 1.0) > 1e-12:
                raise ValueError(f"arm hinge {j} has axis {axis}, not a coordinate axis")
            self._hinges.append((a, float(np.sign(axis[a]))))
        self._qpos0 = m.qpos0[kinematics.qpos_indices].astype(np.float64)
        self._site_pos = m.site_pos[site].astype(np.float64)
        self._site_rot = _unless_identity(_quat_to_mat(m.site_quat[site]))
        # for forward: each vector's nonzero entries, the hinges' signs
        self._body_terms = [_terms(v) for v in self._body_pos]
        self._jnt_terms = [_terms(v) for v in self._jnt_pos]
        self._site_terms = _terms(self._site_pos)
        self._signs = np.array([sign for _, sign in self._hinges])[:, None]

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], np.ndarray, np.ndarray]:
        """Forward kinematics of joint vectors ``q`` (B, 7), world frame, component-major.

        Returns the site positions (3, B), the site rotation's columns (three (3, B): the
        scan x, y axes and the boresight), and the joint anchors and axes (3, 7, B).
        """
        n = len(q)
        pos: Any = self._base_pos[:, None]
        cols: list[Any] = [self._base_rot[:, k, None] for k in range(3)]
        anchors = np.empty((3, 7, n))
        axes = np.empty((3, 7, n))
        angle = np.ascontiguousarray((q - self._qpos0).T)
        sin, cos = np.sin(angle) * self._signs, np.cos(angle)  # (7, B)
        for j, (a, sign) in enumerate(self._hinges):
            pos = _plus(pos, cols, self._body_terms[j])
            cols = _rotate(cols, self._body_rot[j])
            anchor = _plus(pos, cols, self._jnt_terms[j])
            anchors[:, j] = anchor
            axes[:, j] = cols[a] * sign if sign < 0 else cols[a]
            b, c = (a + 1) % 3, (a + 2) % 3
            s, co = sin[j], cos[j]
            cols = list(cols)
            cols[b], cols[c] = co * cols[b] + s * cols[c], co * cols[c] - s * cols[b]
            pos = _plus(anchor, cols, self._jnt_terms[j], -1.0)
        site = _plus(pos, cols, self._site_terms)
        return site, _rotate(cols, self._site_rot), anchors, axes


def _terms(v: np.ndarray) -> list[tuple[int, float]]:
    return [(i, float(v[i])) for i in range(3) if v[i] != 0.0]


def _plus(pos: Any, cols: list[Any], terms: list[tuple[int, float]], sign: float = 1.0) -> Any:
    """``pos + sign * R @ v`` for a rotation given by its columns and a constant vector given
    by its nonzero ``terms`` (the sums as :func:`_times` forms them)."""
    if not terms:
        return pos
    out = None
    for i, value in terms:
        out = value * cols[i] if out is None else out + value * cols[i]
    return pos + out if sign > 0 else pos - out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the last axis (of length 3)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _times(cols: list[np.ndarray], v: np.ndarray) -> np.ndarray | float:
    """``R @ v`` for a rotation given by its columns and a constant vector (zeros skipped)."""
    out: np.ndarray | float = 0.0
    for i in range(3):
        if v[i] != 0.0:
            out = out + v[i] * cols[i]
    return out


def _rotate(cols: list[np.ndarray], mat: np.ndarray | None) -> list[np.ndarray]:
    """Columns of ``R @ mat`` for a constant ``mat`` (3, 3); None is the identity."""
    if mat is None:
        return cols
    # a rotation's columns are nonzero, so each is an array
    return [cast(np.ndarray, _times(cols, mat[:, k])) for k in range(3)]


def _unless_identity(mat: np.ndarray) -> np.ndarray | None:
    return None if np.array_equal(mat, np.eye(3)) else mat


def _dot0(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the first axis (of length 3)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross0(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the first axis (of length 3)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (``np.cross`` without its per-call overhead)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _solve_spd5(gram: list[list[np.ndarray]], rhs: list[np.ndarray]) -> list[np.ndarray]:
    """Solve ``gram x = rhs`` per row by Cholesky; ``gram`` (5 x 5 of (B,)) is symmetric
    positive definite (damped), ``rhs`` five (B,) arrays."""
    size = len(rhs)
    low: list[list[Any]] = [[None] * size for _ in range(size)]
    for i in range(size):
        for k in range(i + 1):
            acc = gram[i][k]
            for p in range(k):
                acc = acc - low[i][p] * low[k][p]
            low[i][k] = np.sqrt(acc) if i == k else acc / low[k][k]
    y: list[np.ndarray] = []
    for i in range(size):
        acc = rhs[i]
        for p in range(i):
            acc = acc - low[i][p] * y[p]
        y.append(acc / low[i][i])
    x: list[Any] = [None] * size
    for i in reversed(range(size)):
        acc = y[i]
        for p in range(i + 1, size):
            acc = acc - low[p][i] * x[p]
        x[i] = acc / low[i][i]
    return x


class Descents:
    """A pool of DLS descents towards their own targets, stepped together.

    Parameters
    ----------
    kinematics : ArmKinematics
        The arm (limits and :class:`~inspect_env.kinematics.IKConfig`).
    """

    def __init__(self, kinematics: ArmKinematics) -> None:
        self.chain = ArmChain(kinematics)
        self.config = kinematics.config
        self.lower, self.upper = kinematics.lower, kinematics.upper
        self.q = np.zeros((0, 7))
        self.target = np.zeros((0, 3))
        self.direction = np.zeros((0, 3))
        self.tag = np.zeros(0, dtype=np.int64)
        self._it = np.zeros(0, dtype=np.int64)
        self._best = np.zeros(0)
        self._best_it = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.q)

    def add(self, q0: np.ndarray, target: np.ndarray, direction: np.ndarray, tag: np.ndarray):
        """Start descents from ``q0`` (B, 7) towards sensor positions ``target`` (B, 3) looking
        along unit ``direction`` (B, 3); ``tag`` (B,) int identifies each in :meth:`step`."""
        n = len(q0)
        self.q = np.concatenate([self.q, np.clip(q0, self.lower, self.upper)])
        self.target = np.concatenate([self.target, target])
        self.direction = np.concatenate([self.direction, direction])
        self.tag = np.concatenate([self.tag, np.asarray(tag, dtype=np.int64)])
        self._it = np.concatenate([self._it, np.zeros(n, dtype=np.int64)])
        self._best = np.concatenate([self._best, np.full(n, math.inf)])
        self._best_it = np.concatenate([self._best_it, np.zeros(n, dtype=np.int64)])

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the descents where ``mask`` (B,) is True."""
        for name in ("q", "target", "direction", "tag", "_it", "_best", "_best_it"):
            setattr(self, name, getattr(self, name)[mask])

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One DLS iteration of every descent; the finished ones leave the pool.

        Returns
        -------
        tag : np.ndarray
            (F,) tags of the descents that finished.
        converged : np.ndarray
            (F,) bool: met both tolerances (else stalled or out of iterations).
        q : np.ndarray
            (F, 7) their final configurations (meaningful where ``converged``).
        """
        cfg = self.config
        w = cfg.orientation_weight
        pos, cols, anchors, axes = self.chain.forward(self.q)  # component-major: (3, B), ...
        direction = self.direction.T
        err = self.target.T - pos
        dist = np.sqrt(_dot0(err, err))
        cross = _cross0(cols[2], direction)  # boresight x wanted direction
        sin_a = np.sqrt(_dot0(cross, cross))
        angle = np.arctan2(sin_a, _dot0(cols[2], direction))
        converged = (dist <= cfg.position_tolerance) & (angle <= cfg.angle_tolerance)
        total = dist + w * angle  # stall detection on the weighted task error
        better = total < 0.99 * self._best
        self._best = np.where(better, total, self._best)
        self._best_it = np.where(better, self._it, self._best_it)
        stalled = ~better & (self._it - self._best_it >= STALL_WINDOW)
        done = converged | stalled | (self._it >= cfg.max_iterations)
        finished = (self.tag[done], converged[done], self.q[done].copy())
        if len(self.q):  # every row steps (the finished ones leave afterwards)
            self._descend(err, dist, cross, sin_a, angle, pos, cols, anchors, axes)
        if done.any():
            self.keep(~done)
        return finished

    def _descend(self, err, dist, cross, sin_a, angle, pos, cols, anchors, axes) -> None:
        """The DLS step of :meth:`ArmKinematics._descend` for every row (see there), on the
        component-major arrays of :meth:`ArmChain.forward`."""
        cfg = self.config
        w = cfg.orientation_weight
        aligned = sin_a <= 1e-9
        scale = np.where(aligned, 0.0, w * angle / np.where(aligned, 1.0, sin_a))
        ox = np.where(aligned, w * angle, scale * _dot0(cols[0], cross))
        oy = scale * _dot0(cols[1], cross)
        shrink = np.minimum(1.0, MAX_TASK_STEP / np.maximum(dist, 1e-300))
        rhs = [err[0] * shrink, err[1] * shrink, err[2] * shrink, ox, oy]
        linear = _cross0(axes, pos[:, None, :] - anchors)  # (3, 7, B)
        jac = [linear[0], linear[1], linear[2]]  # five (7, B) task rows
        jac.append(w * _dot0(axes, cols[0][:, None, :]))
        jac.append(w * _dot0(axes, cols[1][:, None, :]))
        # dq = J^T (J J^T + lambda^2 I)^-1 e
        damp = cfg.damping**2
        gram: list[list[Any]] = [[None] * 5 for _ in range(5)]
        for i in range(5):
            for k in range(i + 1):
                gram[i][k] = gram[k][i] = (jac[i] * jac[k]).sum(axis=0) + (damp if i == k else 0.0)
        sol = _solve_spd5(gram, rhs)
        dq = jac[0] * sol[0]
        for row, x in zip(jac[1:], sol[1:], strict=True):
            dq += row * x
        step = np.abs(dq).max(axis=0)
        dq *= np.minimum(1.0, cfg.max_step / np.maximum(step, 1e-300))
        self.q = np.clip(self.q + dq.T, self.lower, self.upper)
        self._it = self._it + 1
