"""Damped-least-squares IK of the arm on many starts at once, compiled with numba.

:class:`Descents` is a pool of DLS descents (the ones :meth:`ArmKinematics.solve_ik` runs one
at a time: same task, damping, step cap, joint clamping and stall rule), advanced together one
iteration per :meth:`Descents.step`. Descents join and leave the pool between steps, so a
caller can keep it full while it walks its own start order (see
:mod:`inspect_env.env.viewpoint_search`). Forward kinematics and the site Jacobian come from
the compiled model's serial chain (one hinge per body, ``arm_base`` to the ``lidar`` site),
computed as ``mj_kinematics`` / ``mj_jacSite`` do. One step is one call of a numba kernel
over the pool's rows. Each row's arithmetic is written out in a fixed order (sums left to
right, a constant's zero entries skipped, no fused multiply-adds): reordering it changes the
last bits of some viewpoints, and so the libraries (``docs/dev/environment-notes.md``).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from detector.compiled import jit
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
    """The arm's serial chain as the arrays the descent kernel reads.

    Hinge axes must be coordinate axes of their bodies (as in ``assets/arm/canadarm.xml``);
    ``body_rot[j]`` and ``site_rot`` are used only where ``body_turns[j]`` / ``site_turns``
    say the rotation is not the identity.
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
        self.base_pos = data.xpos[base_id].copy()
        self.base_rot = data.xmat[base_id].reshape(3, 3).copy()
        self.body_pos = m.body_pos[chain].astype(np.float64)
        self.body_rot = np.array([_quat_to_mat(m.body_quat[b]) for b in chain])
        self.body_turns = np.array([not np.array_equal(r, np.eye(3)) for r in self.body_rot])
        self.jnt_pos = m.jnt_pos[joints].astype(np.float64)
        axes, signs = [], []  # rotation about +-e_a of the body frame
        for j in joints:
            axis = m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j])
            a = int(np.argmax(np.abs(axis)))
            if abs(abs(axis[a]) - 1.0) > 1e-12:
                raise ValueError(f"arm hinge {j} has axis {axis}, not a coordinate axis")
            axes.append(a)
            signs.append(float(np.sign(axis[a])))
        self.hinge_axis = np.array(axes, dtype=np.int64)
        self.hinge_sign = np.array(signs)
        self.qpos0 = m.qpos0[kinematics.qpos_indices].astype(np.float64)
        self.site_pos = m.site_pos[site].astype(np.float64)[None]  # (1, 3)
        self.site_rot = _quat_to_mat(m.site_quat[site])[None]  # (1, 3, 3)
        self.site_turns = not np.array_equal(self.site_rot[0], np.eye(3))


@jit(inline="always")
def _plus(pts, dst, src, cols, vecs, row, sign):  # pragma: no cover - compiled
    """``pts[dst] = pts[src] + sign * R @ vecs[row]``, R's columns ``cols[k]``, the vector's
    zero entries skipped (rows index the arrays directly: views would cost refcounts)."""
    for x in range(3):
        acc = 0.0
        first = True
        for i in range(3):
            if vecs[row, i] != 0.0:
                term = vecs[row, i] * cols[i, x]
                acc = term if first else acc + term
                first = False
        if first:
            pts[dst, x] = pts[src, x]
        elif sign > 0:
            pts[dst, x] = pts[src, x] + acc
        else:
            pts[dst, x] = pts[src, x] - acc


@jit(inline="always")
def _rotate(cols, mats, row, scratch):  # pragma: no cover - compiled
    """``cols`` becomes the columns of ``R @ mats[row]``: column k sums ``mat[i, k] * cols[i]``
    over the matrix's nonzeros."""
    for k in range(3):
        for x in range(3):
            acc = 0.0
            for i in range(3):
                if mats[row, i, k] != 0.0:
                    acc = acc + mats[row, i, k] * cols[i, x]
            scratch[k, x] = acc
    for k in range(3):
        for x in range(3):
            cols[k, x] = scratch[k, x]


@jit
def _step_rows(
    q,
    target,
    direction,
    it,
    best,
    best_it,
    base_pos,
    base_rot,
    body_pos,
    body_rot,
    body_turns,
    jnt_pos,
    hinge_axis,
    hinge_sign,
    qpos0,
    site_pos,
    site_rot,
    site_turns,
    lower,
    upper,
    w,
    position_tolerance,
    angle_tolerance,
    max_iterations,
    damping2,
    max_step,
    tag,
    finished_tag,
    finished_converged,
    finished_q,
):  # pragma: no cover - compiled
    """One DLS iteration of every row (see :meth:`Descents.step`). The finished rows' tags,
    outcomes and configurations go to ``finished_*``; the others are stepped and packed to
    the front of the row arrays, in order. Returns (rows kept, rows finished)."""
    n = q.shape[1]  # joints
    pts = np.empty((n + 2, 3))  # the joint anchors, then the body origin, then the site
    here, site = n, n + 1
    axes = np.empty((n, 3))
    cols, scratch = np.empty((3, 3)), np.empty((3, 3))  # cols[k] is the rotation's column k
    jac = np.empty((5, n))
    gram = np.empty((5, 5))
    low = np.zeros((5, 5))
    rhs, y, sol = np.empty(5), np.empty(5), np.empty(5)
    dq = np.empty(n)
    kept = n_done = 0
    for r in range(q.shape[0]):
        for x in range(3):
            pts[here, x] = base_pos[x]
            for k in range(3):
                cols[k, x] = base_rot[x, k]
        for j in range(n):
            _plus(pts, here, here, cols, body_pos, j, 1.0)
            if body_turns[j]:
                _rotate(cols, body_rot, j, scratch)
            _plus(pts, j, here, cols, jnt_pos, j, 1.0)
            a, sign = hinge_axis[j], hinge_sign[j]
            for x in range(3):
                axes[j, x] = cols[a, x] * sign if sign < 0 else cols[a, x]
            b, c = (a + 1) % 3, (a + 2) % 3
            angle = q[r, j] - qpos0[j]
            s, co = math.sin(angle) * sign, math.cos(angle)
            for x in range(3):
                cb, cc = cols[b, x], cols[c, x]
                cols[b, x] = co * cb + s * cc
                cols[c, x] = co * cc - s * cb
            _plus(pts, here, j, cols, jnt_pos, j, -1.0)
        _plus(pts, site, here, cols, site_pos, 0, 1.0)
        if site_turns:
            _rotate(cols, site_rot, 0, scratch)
        s0, s1, s2 = pts[site, 0], pts[site, 1], pts[site, 2]
        e0, e1, e2 = target[r, 0] - s0, target[r, 1] - s1, target[r, 2] - s2
        dist = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        d0, d1, d2 = direction[r, 0], direction[r, 1], direction[r, 2]
        z0, z1, z2 = cols[2, 0], cols[2, 1], cols[2, 2]
        x0, x1, x2 = z1 * d2 - z2 * d1, z2 * d0 - z0 * d2, z0 * d1 - z1 * d0  # boresight x wanted
        sin_a = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        tilt = math.atan2(sin_a, z0 * d0 + z1 * d1 + z2 * d2)
        converged = (dist <= position_tolerance) and (tilt <= angle_tolerance)
        total = dist + w * tilt  # stall detection on the weighted task error
        better = total < 0.99 * best[r]
        if better:
            best[r] = total
            best_it[r] = it[r]
        stalled = (not better) and (it[r] - best_it[r] >= STALL_WINDOW)
        if converged or stalled or (it[r] >= max_iterations):
            finished_tag[n_done] = tag[r]
            finished_converged[n_done] = converged
            for j in range(n):
                finished_q[n_done, j] = q[r, j]
            n_done += 1
            continue
        # the DLS step, as ArmKinematics._descend takes it: dq = J^T (J J^T + lambda^2 I)^-1 e
        aligned = sin_a <= 1e-9
        scale = 0.0 if aligned else w * tilt / sin_a
        if aligned:
            ox = w * tilt
        else:
            ox = scale * (cols[0, 0] * x0 + cols[0, 1] * x1 + cols[0, 2] * x2)
        oy = scale * (cols[1, 0] * x0 + cols[1, 1] * x1 + cols[1, 2] * x2)
        shrink = MAX_TASK_STEP / max(dist, 1e-300)
        shrink = shrink if shrink < 1.0 else 1.0
        rhs[0], rhs[1], rhs[2], rhs[3], rhs[4] = e0 * shrink, e1 * shrink, e2 * shrink, ox, oy
        for j in range(n):
            a0, a1, a2 = axes[j, 0], axes[j, 1], axes[j, 2]
            v0, v1, v2 = s0 - pts[j, 0], s1 - pts[j, 1], s2 - pts[j, 2]
            jac[0, j] = a1 * v2 - a2 * v1
            jac[1, j] = a2 * v0 - a0 * v2
            jac[2, j] = a0 * v1 - a1 * v0
            jac[3, j] = w * (a0 * cols[0, 0] + a1 * cols[0, 1] + a2 * cols[0, 2])
            jac[4, j] = w * (a0 * cols[1, 0] + a1 * cols[1, 1] + a2 * cols[1, 2])
        for i in range(5):
            for k in range(i + 1):
                acc = jac[i, 0] * jac[k, 0]
                for j in range(1, n):
                    acc = acc + jac[i, j] * jac[k, j]
                gram[i, k] = acc + (damping2 if i == k else 0.0)
        for i in range(5):  # Cholesky, then the two triangular solves
            for k in range(i + 1):
                acc = gram[i, k]
                for p in range(k):
                    acc = acc - low[i, p] * low[k, p]
                low[i, k] = math.sqrt(acc) if i == k else acc / low[k, k]
        for i in range(5):
            acc = rhs[i]
            for p in range(i):
                acc = acc - low[i, p] * y[p]
            y[i] = acc / low[i, i]
        for i in range(4, -1, -1):
            acc = y[i]
            for p in range(i + 1, 5):
                acc = acc - low[p, i] * sol[p]
            sol[i] = acc / low[i, i]
        biggest = 0.0
        for j in range(n):
            acc = jac[0, j] * sol[0]
            for i in range(1, 5):
                acc += jac[i, j] * sol[i]
            dq[j] = acc
            biggest = max(biggest, abs(acc))
        factor = max_step / max(biggest, 1e-300)
        factor = factor if factor < 1.0 else 1.0
        for j in range(n):  # row r steps into row `kept` (kept <= r: read before written)
            moved = q[r, j] + dq[j] * factor
            q[kept, j] = min(max(moved, lower[j]), upper[j])
        for x in range(3):
            target[kept, x] = target[r, x]
            direction[kept, x] = direction[r, x]
        tag[kept], best[kept], best_it[kept], it[kept] = tag[r], best[r], best_it[r], it[r] + 1
        kept += 1
    return kept, n_done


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
        cfg, chain, n = self.config, self.chain, len(self.q)
        tags = np.empty(n, dtype=np.int64)
        converged = np.empty(n, dtype=np.bool_)
        qs = np.empty((n, 7))
        kept = done = 0
        if n:
            kept, done = _step_rows(
                self.q, self.target, self.direction, self._it, self._best, self._best_it,
                chain.base_pos, chain.base_rot, chain.body_pos, chain.body_rot,
                chain.body_turns, chain.jnt_pos, chain.hinge_axis, chain.hinge_sign,
                chain.qpos0, chain.site_pos, chain.site_rot, chain.site_turns,
                self.lower, self.upper, cfg.orientation_weight, cfg.position_tolerance,
                cfg.angle_tolerance, cfg.max_iterations, cfg.damping**2, cfg.max_step,
                self.tag, tags, converged, qs,
            )  # fmt: skip
        for name in ("q", "target", "direction", "tag", "_it", "_best", "_best_it"):
            setattr(self, name, getattr(self, name)[:kept])  # packed in place by the kernel
        return tags[:done], converged[:done], qs[:done]
