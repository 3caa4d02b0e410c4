"""Statics of the standing humanoid: whole-body IK with flat planted feet, and the inverse-dynamics
re-balance that makes the contacts carry the body's weight.

Both are what make an arbitrary upper-body pattern quasi-statically feasible: the IK solves legs and
root so that the soles stay flat on their footprints and the centre of mass stays over the support,
and the re-balance tilts and lowers the whole body about a ground pivot by fractions of a millimetre
until `mj_inverse` needs no force on the free joint (a 0.1 mm foot-height error changes the vertical
contact force by ~200 N, so the IK alone is not precise enough for a feed-forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import mujoco
import numpy as np
from scipy.optimize import least_squares

from hmg.sim.humanoid import Humanoid

LEG_JOINTS = tuple(
    f"{s}{j}" for s in "lr" for j in ("femurrx", "femurry", "femurrz", "tibiarx", "footrx", "footrz", "toesrx")
)
UPRIGHT_QUAT = np.array([0.859, 1.0, 1.0, 0.859]) / np.linalg.norm([0.859, 1.0, 1.0, 0.859])
STANCE_HALF_WIDTH = 0.10  # metres, foot centre to the body's sagittal plane

# A-pose arms (left and right rz mirrored); everything else at zero unless a behaviour moves it.
A_POSE = {"lhumerusrz": 1.0, "rhumerusrz": -1.0, "lradiusrx": 0.3, "rradiusrx": 0.3}
STANDING_PENETRATION = 1.5e-4  # m: how far the soles sink in to carry the body
FREE_JOINT_WEIGHT = 0.05  # soft pull of joints freed for the IK (spine roll) to their start
_LEG_NOMINAL = {"femurrx": -0.05, "tibiarx": 0.1}


@dataclass(frozen=True)
class Footprint:
    """Where a planted foot stands: sole centre (x, y), heading (rad) and sole height."""

    x: float
    y: float
    yaw: float
    z: float = 0.0


class _SolePoints(NamedTuple):
    """Per sole point (each capsule end, each toe sphere's centre): its geom, its offset along the
    geom's axis (-half length, +half length, or 0) and the geom's radius."""

    geom: np.ndarray
    offset: np.ndarray
    radius: np.ndarray


@dataclass(frozen=True)
class _SoftTerms:
    """The IK's soft terms on the joints it moves (`joints`, indices into the joint names): a pull
    of each to `nominal` with `weight`, and for the positions `bounded` (into `joints`) a wall of
    `bound_weight` outside (`low`, `high`)."""

    joints: np.ndarray
    nominal: np.ndarray
    weight: np.ndarray
    bounded: np.ndarray
    low: np.ndarray
    high: np.ndarray
    bound_weight: np.ndarray


class Statics:
    """IK, centre of mass and inverse dynamics on a private MjData of the humanoid's model."""

    def __init__(self, humanoid: Humanoid):
        self.h = humanoid
        self.m = humanoid.model
        self.d = humanoid.new_data()
        names = humanoid.joint_names
        self.leg = np.array([names.index(j) for j in LEG_JOINTS])
        self.leg_nominal = np.array([_LEG_NOMINAL.get(j[1:], 0.0) for j in LEG_JOINTS])
        self.sole_points = {side: self._sole_points(side) for side in "lr"}

    def _sole_points(self, side) -> _SolePoints:
        m = self.m
        capsule = mujoco.mjtGeom.mjGEOM_CAPSULE
        points = [
            (g, sign * m.geom_size[g, 1], m.geom_size[g, 0])
            for g in self.h.sole_geoms[side]
            for sign in ((-1.0, 1.0) if m.geom_type[g] == capsule else (0.0,))
        ]
        return _SolePoints(*(np.array(c) for c in zip(*points)))

    # -- kinematics -----------------------------------------------------------------------
    def _sole_ends(self, side: str) -> np.ndarray:
        """The centres of the sole's capsule ends and toe spheres, (n, 3), after kinematics."""
        points = self.sole_points[side]
        axes = self.d.geom_xmat[points.geom][:, 2::3]  # each geom's z axis (third column)
        return self.d.geom_xpos[points.geom] + points.offset[:, None] * axes

    def sole(self, side: str) -> np.ndarray:
        """Lowest points of the sole's capsule ends and toe spheres, (n, 3), after kinematics."""
        pts = self._sole_ends(side)
        pts[:, 2] -= self.sole_points[side].radius
        return pts

    def footprint(self, side: str) -> Footprint:
        return self._footprint(self.sole(side), side)

    def _footprint(self, pts: np.ndarray, side: str) -> Footprint:
        """The footprint of the sole points `pts` (`sole(side)`)."""
        axis = self.d.geom_xmat[self.sole_points[side].geom[0]].reshape(3, 3)[:, 2]  # along the sole
        axis = axis if axis[0] >= 0 else -axis  # heel to toe: forward when standing
        yaw = np.arctan2(axis[1], axis[0])
        centre = pts.mean(axis=0)
        return Footprint(centre[0], centre[1], yaw, centre[2])

    def kinematics(self, qpos: np.ndarray) -> None:
        self.d.qpos[:] = qpos
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)

    def com(self) -> np.ndarray:
        return self.d.subtree_com[self.h.root_body].copy()

    # -- IK -------------------------------------------------------------------------------
    def _sole_jacobian(self, side: str) -> np.ndarray:
        """d(sole points)/d(qvel), (n, 3, nv), matching `sole` point for point."""
        m, geom = self.m, self.sole_points[side].geom
        ends = self._sole_ends(side)
        jacs = np.zeros((len(geom), 3, m.nv))
        for jp, e, g in zip(jacs, ends, geom):
            # The lowest point moves with the capsule end's centre (the offset stays vertical).
            mujoco.mj_jac(m, self.d, jp, None, e, m.geom_bodyid[g])
        return jacs

    def _ik_residual(
        self, q, feet, com_xy, pelvis_z, free_yaw, upright, dofs, soft_terms: _SoftTerms, roll_weight
    ) -> tuple[np.ndarray, float, Callable[[], np.ndarray]]:
        """Weighted residual (hard constraints x100, then soft preferences), the largest hard-constraint
        error, and a function that returns the residual's Jacobian over `dofs` while the kinematics
        are still q's: only an accepted step needs it."""
        m, h = self.m, self.h
        self.kinematics(q)
        rows, yaw_error = [], {}
        for side, fp in feet.items():
            pts = self.sole(side)
            now = self._footprint(pts, side)
            rows += [pts[:, 2] - fp.z, [now.x - fp.x, now.y - fp.y]]
            if not free_yaw:
                yaw_error[side] = now.yaw - fp.yaw
                rows.append([0.1 * np.sin(yaw_error[side])])
        rows.append(self.com()[:2] - com_xy)
        if pelvis_z is not None:
            rows.append([self.d.xpos[h.root_body, 2] - pelvis_z])
        hard = np.concatenate([np.ravel(r) for r in rows])
        # Soft: root near upright (rotation in the root's axes: x sideways, y up, z forward, so
        # z is the pelvis roll), legs near their nominal angles, freed joints near their start.
        rel, rotvec = np.zeros(4), np.zeros(3)
        mujoco.mju_negQuat(rel, upright)
        mujoco.mju_mulQuat(rel, rel, q[3:7])
        mujoco.mju_quat2Vel(rotvec, rel, 1.0)
        # Bounded joints are pushed back by how far they are outside their (low, high).
        t = soft_terms
        angles = q[h.qpos_idx[t.joints]]
        outside = angles[t.bounded] - np.clip(angles[t.bounded], t.low, t.high)
        root_w = np.array([0.3, 0.3, roll_weight])
        soft = np.concatenate([root_w * rotvec, t.weight * (angles - t.nominal), t.bound_weight * outside])

        def jacobian() -> np.ndarray:
            jac = []  # row blocks in the order of `rows`
            for side in feet:
                jp = self._sole_jacobian(side)
                jac += [jp[:, 2], jp[:, :2].mean(axis=0)]
                if side in yaw_error:
                    jr = np.zeros((3, m.nv))
                    mujoco.mj_jacBody(m, self.d, None, jr, h.body_names.index(f"{side}foot"))
                    jac.append(0.1 * np.cos(yaw_error[side]) * jr[2:3])
            jc = np.zeros((3, m.nv))
            mujoco.mj_jacSubtreeCom(m, self.d, jc, h.root_body)
            jac.append(jc[:2])
            if pelvis_z is not None:
                jp = np.zeros((3, m.nv))
                mujoco.mj_jacBody(m, self.d, jp, None, h.root_body)
                jac.append(jp[2:3])
            J_soft = np.zeros((len(soft), len(dofs)))
            J_soft[0:3, 3:6] = np.diag(root_w)
            J_soft[3 : 3 + len(t.joints), 6:] = np.diag(t.weight)
            J_soft[3 + len(t.joints) + np.arange(len(t.bounded)), 6 + t.bounded] = t.bound_weight * (outside != 0.0)
            return np.vstack([100.0 * np.vstack(jac)[:, dofs], J_soft])

        return np.concatenate([100.0 * hard, soft]), float(np.abs(hard).max()), jacobian

    def solve(
        self,
        qpos: np.ndarray,
        feet: dict[str, Footprint],
        com_xy: np.ndarray,
        pelvis_z: float | None,
        upright: np.ndarray = UPRIGHT_QUAT,
        free_yaw: bool = False,
        iterations: int = 100,
        free_joints: tuple[str, ...] = (),
        roll_weight: float = 0.3,
        preferences: dict[str, tuple[float, float]] | None = None,
        bounds: dict[str, tuple[float, float, float]] | None = None,
    ) -> tuple[np.ndarray, float]:
        """Legs and root such that both soles lie flat on their footprints, the centre of mass is at
        `com_xy` and the pelvis at `pelvis_z` (free if None); the upper body stays as in `qpos`.
        With `free_yaw` the feet keep the heading that suits the leg joints' nominal angles.
        `free_joints` may move too (stepping frees the spine's lateral bend), and a low
        `roll_weight` lets the pelvis roll, which a leg without ankle roll needs in single support.
        `preferences` (joint -> (angle, weight)) replaces a moving joint's soft pull; `bounds`
        (joint -> (low, high, weight)) adds a soft wall on each side of the range a joint should keep.
        Levenberg-Marquardt on analytic Jacobians. Returns the pose and the largest hard-constraint
        error (metres)."""
        m, h = self.m, self.h
        extra = np.array([h.joint_names.index(j) for j in free_joints], dtype=int)
        joints = np.r_[self.leg, extra]
        dofs = np.r_[np.arange(6), h.dof_idx[joints]]
        lo, hi = h.joint_range[joints].T
        # Soft: legs near their nominal angles, the freed joints near where they start.
        nominal = np.r_[self.leg_nominal, qpos[h.qpos_idx[extra]]]
        weight = np.r_[np.full(len(self.leg), 0.03), np.full(len(extra), FREE_JOINT_WEIGHT)]
        moved = [h.joint_names[j] for j in joints]

        def position(joint: str) -> int:
            if joint not in moved:
                raise ValueError(
                    f"{joint!r} is not moved by the IK; expected a leg joint or one of free_joints {free_joints}"
                )
            return moved.index(joint)

        for joint, (angle, w) in (preferences or {}).items():
            i = position(joint)
            nominal[i], weight[i] = angle, w
        bounds = bounds or {}
        bounded = np.array([position(j) for j in bounds], dtype=int)
        low, high, bound_weight = (np.array([b[i] for b in bounds.values()], dtype=float) for i in range(3))
        soft_terms = _SoftTerms(joints, nominal, weight, bounded, low, high, bound_weight)
        args = (feet, com_xy, pelvis_z, free_yaw, upright, dofs, soft_terms, roll_weight)
        q = qpos.copy()
        r, err, jacobian = self._ik_residual(q, *args)
        J = jacobian()
        damping = 1e-4
        for _ in range(iterations):
            if err < 1e-7:
                break
            g, H = J.T @ r, J.T @ J
            step = -np.linalg.solve(H + damping * np.diag(np.diag(H) + 1e-9), g)
            dq = np.zeros(m.nv)
            dq[dofs] = step
            trial = q.copy()
            mujoco.mj_integratePos(m, trial, dq, 1.0)
            trial[h.qpos_idx[joints]] = np.clip(trial[h.qpos_idx[joints]], lo, hi)
            r2, err2, jacobian = self._ik_residual(trial, *args)
            if r2 @ r2 < r @ r:
                q, r, err, J = trial, r2, err2, jacobian()
                damping = max(damping / 3.0, 1e-9)
            else:
                damping *= 4.0
                if damping > 1e6:
                    break
        return q, err

    # -- inverse dynamics -----------------------------------------------------------------
    def inverse(self, qpos, qvel=None, qacc=None) -> np.ndarray:
        """Generalised forces that produce qacc at (qpos, qvel) with the contacts active."""
        d = self.d
        d.qpos[:] = qpos
        d.qvel[:] = 0.0 if qvel is None else qvel
        d.qacc[:] = 0.0 if qacc is None else qacc
        mujoco.mj_inverse(self.m, d)
        return d.qfrc_inverse.copy()

    def _tilted(self, qpos, p, pivot):
        """The whole body rotated by (p[1], p[2]) about `pivot` and lowered by p[0]."""
        q = qpos.copy()
        rot = np.zeros(4)
        mujoco.mju_axisAngle2Quat(rot, np.array([1.0, 0.0, 0.0]), p[1])
        roty = np.zeros(4)
        mujoco.mju_axisAngle2Quat(roty, np.array([0.0, 1.0, 0.0]), p[2])
        mujoco.mju_mulQuat(rot, rot, roty)
        offset = np.zeros(3)
        mujoco.mju_rotVecQuat(offset, qpos[0:3] - pivot, rot)
        q[0:3] = pivot + offset + np.array([0.0, 0.0, p[0]])
        mujoco.mju_mulQuat(q[3:7], rot, qpos[3:7])
        return q

    def rebalance(self, qpos, qvel=None, qacc=None, x0=None) -> tuple[np.ndarray, np.ndarray]:
        """Tilt and lower the body so that mj_inverse needs no vertical force and no roll/pitch
        torque on the free joint: the contacts then carry the body. Returns (qpos, joint torques)."""
        self.kinematics(qpos)
        soles = [self.sole(side) for side in "lr"]
        planted = [p for p in soles if p[:, 2].min() < 1e-4] or soles  # tilt about the support
        pivot = np.mean([p.mean(axis=0) for p in planted], axis=0)
        pivot[2] = 0.0
        root = self.h.root_body

        def residual(p):
            f = self.inverse(self._tilted(qpos, p, pivot), qvel, qacc)
            torque = self.d.xmat[root].reshape(3, 3) @ f[3:6]  # the free joint's torque is body-frame
            return [f[2] / 100.0, torque[0] / 10.0, torque[1] / 10.0, 0.3 * p[1], 0.3 * p[2]]

        p = least_squares(
            residual,
            np.zeros(3) if x0 is None else x0,
            method="lm",
            x_scale=np.array([1e-4, 1e-3, 1e-3]),
            xtol=1e-12,
            ftol=1e-12,
        ).x
        q = self._tilted(qpos, p, pivot)
        tau = self.inverse(q, qvel, qacc)
        return q, tau[self.h.dof_idx]

    def servo_ctrl(self, qpos, joint_torque) -> np.ndarray:
        """The activation at which the position servos exert `joint_torque` at pose `qpos`."""
        h = self.h
        q = qpos[h.qpos_idx]
        return (joint_torque - h.bias0 + h.kp * q) / h.gain


def other_foot(side: str) -> str:
    """'r' for 'l' and 'l' for 'r'."""
    return "r" if side == "l" else "l"


def a_pose(humanoid: Humanoid) -> np.ndarray:
    """Arms in an A, upright root, legs at their nominal angles (the feet are not yet planted)."""
    q = np.zeros(humanoid.model.nq)
    q[2] = 1.143
    q[3:7] = UPRIGHT_QUAT
    names = humanoid.joint_names
    for joint, value in A_POSE.items():
        q[humanoid.qpos_idx[names.index(joint)]] = value
    for j, value in zip(LEG_JOINTS, [_LEG_NOMINAL.get(j[1:], 0.0) for j in LEG_JOINTS]):
        q[humanoid.qpos_idx[names.index(j)]] = value
    return q
