"""The closed-loop expert that tracks our synthetic reference behaviours in MuJoCo.

Design (measured in `../shared/reference/embedded-expert.md`): a flat-footed A-pose standing
equilibrium from `mj_inverse`; one discounted LQR gain on the 0.03 s zero-order-hold map, linearised
with `mjd_transitionFD`; per behaviour a reference from IK with the root re-balanced by inverse
dynamics, whose joint torques give the feed-forward. The label is

    a = clip(u_ff(k) - K [q ⊖ q_ref(k), v - v_ref(k), act - act_ref(k)], -1, 1)

The standing ankle servos (kp 120 N·m/rad) are far weaker than m·g·h ≈ 690 N·m/rad, so the
posture is an open-loop unstable inverted pendulum: the feedback part is what keeps it up, and the
label therefore depends on the state, as a clip expert's does. Locomotion is out of reach of one
linearisation (the contact set changes); another expert would implement the same `TrackingExpert`
interface (`label(data, k)`).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np
from scipy.linalg import solve_discrete_are

from hmg.balance import STANCE_HALF_WIDTH, Footprint, Statics, a_pose
from hmg.humanoid import SUBSTEPS, Humanoid

FALL_HEAD_HEIGHT = 1.2  # metres; standing head height is about 1.79 m
_SPINE_AND_LEGS = ("femur", "tibia", "foot", "toes", "lowerback", "upperback", "thorax")


@dataclass(frozen=True)
class LQRConfig:
    """Weights of the discounted LQR (the feasibility study's setting)."""
    com_weight: float = 1000.0      # |J (CoM - mid-feet)|^2 in the horizontal plane
    leg_spine_weight: float = 100.0  # joint-angle error of legs and spine
    other_joint_weight: float = 0.3
    velocity_weight: float = 0.03  # 1.0 amplifies the σ = 0.1 execution noise
    activation_weight: float = 1e-3
    discount: float = 0.99          # moves the neutral translation/yaw modes off the unit circle


@dataclass
class Standing:
    """The standing equilibrium and the gain linearised about it."""
    qpos: np.ndarray          # (nq,)
    ctrl: np.ndarray          # (56,) servo activation that holds it
    gain: np.ndarray          # K, (56, 2 nv + na)
    feet: dict[str, Footprint]


def _activation_decay(humanoid: Humanoid) -> np.ndarray:
    """Fraction of an activation error left after one control step of the first-order filter."""
    tau = humanoid.model.actuator_dynprm[:, 0]
    return (1.0 - humanoid.model.opt.timestep / tau) ** SUBSTEPS


def standing_equilibrium(humanoid: Humanoid, statics: Statics) -> tuple[np.ndarray, np.ndarray, dict]:
    feet = {"l": Footprint(0.0, STANCE_HALF_WIDTH, 0.0), "r": Footprint(0.0, -STANCE_HALF_WIDTH, 0.0)}
    q, err = statics.solve(a_pose(humanoid), feet, np.zeros(2), pelvis_z=None, free_yaw=True)
    if err > 1e-4:
        raise RuntimeError(f"standing IK did not converge (error {err:.2e} m)")
    q, tau = statics.rebalance(q)
    statics.kinematics(q)
    feet = {side: statics.footprint(side) for side in "lr"}
    return q, np.clip(statics.servo_ctrl(q, tau), -1.0, 1.0), feet


def lqr_gain(humanoid: Humanoid, statics: Statics, qpos, ctrl, cfg: LQRConfig) -> np.ndarray:
    m, h = humanoid.model, humanoid
    nv, na = m.nv, m.na
    d = humanoid.new_data()
    h.set_state(d, qpos, act=ctrl)
    d.ctrl[:] = ctrl
    A = np.zeros((2 * nv + na, 2 * nv + na))
    B = np.zeros((2 * nv + na, m.nu))
    mujoco.mjd_transitionFD(m, d, 1e-6, True, A, B, None, None)
    A6, B6 = np.eye(len(A)), np.zeros_like(B)
    for _ in range(SUBSTEPS):  # zero-order hold over one control step
        B6 = A @ B6 + B
        A6 = A @ A6
    # CoM relative to the mid-point of the feet, horizontal plane, as a function of dq.
    statics.kinematics(qpos)
    jac = np.zeros((3, nv))
    mujoco.mj_jacSubtreeCom(m, statics.d, jac, h.root_body)
    feet_jac = np.zeros((3, nv))
    for foot in ("lfoot", "rfoot"):
        jp = np.zeros((3, nv))
        mujoco.mj_jacBody(m, statics.d, jp, None, h.body_names.index(foot))
        feet_jac += 0.5 * jp
    balance = (jac - feet_jac)[:2]
    joint_w = np.zeros(nv)
    for i, name in enumerate(h.joint_names):
        heavy = any(part in name for part in _SPINE_AND_LEGS)
        joint_w[h.dof_idx[i]] = cfg.leg_spine_weight if heavy else cfg.other_joint_weight
    Q = np.zeros_like(A)
    Q[:nv, :nv] = cfg.com_weight * balance.T @ balance + np.diag(joint_w)
    Q[nv:2 * nv, nv:2 * nv] = cfg.velocity_weight * np.eye(nv)
    Q[2 * nv:, 2 * nv:] = cfg.activation_weight * np.eye(na)
    R = np.eye(m.nu)
    g = cfg.discount
    P = solve_discrete_are(np.sqrt(g) * A6, np.sqrt(g) * B6, Q, R)
    return np.linalg.solve(R + g * B6.T @ P @ B6, g * B6.T @ P @ A6)


def build_standing(humanoid: Humanoid, cfg: LQRConfig = LQRConfig(),
                   cache_dir: str | os.PathLike | None = None) -> Standing:
    """The equilibrium and its gain, cached on disk (keyed by the config and MuJoCo version)."""
    statics = Statics(humanoid)
    key = hashlib.sha1(json.dumps([asdict(cfg), mujoco.__version__, 1]).encode()).hexdigest()[:12]
    path = Path(cache_dir) / f"standing-{key}.npz" if cache_dir else None
    if path is not None and path.exists():
        z = np.load(path)
        feet = {s: Footprint(*z[f"foot_{s}"]) for s in "lr"}
        return Standing(z["qpos"], z["ctrl"], z["gain"], feet)
    qpos, ctrl, feet = standing_equilibrium(humanoid, statics)
    gain = lqr_gain(humanoid, statics, qpos, ctrl, cfg)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, qpos=qpos, ctrl=ctrl, gain=gain,
                 **{f"foot_{s}": np.array([f.x, f.y, f.yaw, f.z]) for s, f in feet.items()})
        os.replace(tmp, path)
    return Standing(qpos, ctrl, gain, feet)


@dataclass
class Reference:
    """A behaviour as the expert tracks it, one row per 0.03 s frame."""
    qpos: np.ndarray   # (N, nq)
    qvel: np.ndarray   # (N, nv)
    act: np.ndarray    # (N, 56): the activation that exerts the inverse-dynamics torques
    ctrl: np.ndarray   # (N, 56): the feed-forward ctrl that makes the filtered activation follow act


def feedforward(humanoid: Humanoid, statics: Statics, qpos: np.ndarray, dt: float) -> Reference:
    """Velocities, accelerations and re-balanced inverse-dynamics activations along a pose sequence."""
    m = humanoid.model
    n = len(qpos)
    qvel = np.zeros((n, m.nv))
    for k in range(n - 1):
        mujoco.mj_differentiatePos(m, qvel[k], dt, qpos[k], qpos[k + 1])
    qvel[-1] = qvel[-2] if n > 1 else 0.0
    qvel = 0.5 * (qvel + np.vstack([qvel[:1], qvel[:-1]]))  # central differences
    qacc = np.gradient(qvel, dt, axis=0) if n > 2 else np.zeros_like(qvel)
    balanced, act = np.empty_like(qpos), np.empty((n, m.nu))
    for k in range(n):
        balanced[k], tau = statics.rebalance(qpos[k], qvel[k], qacc[k])
        act[k] = statics.servo_ctrl(balanced[k], tau)
    act = np.clip(act, -1.0, 1.0)
    # ctrl that brings the filtered activation from act[k] to act[k+1] in one control step.
    alpha = _activation_decay(humanoid)
    nxt = np.vstack([act[1:], act[-1:]])
    ctrl = np.clip((nxt - alpha * act) / (1.0 - alpha), -1.0, 1.0)
    return Reference(balanced, qvel, act, ctrl)


class TrackingExpert:
    """The LQR tracking policy for one reference: `label(data, k)` is the clean action at frame k."""

    def __init__(self, humanoid: Humanoid, standing: Standing, reference: Reference):
        self.h, self.ref, self.K = humanoid, reference, standing.gain
        nv = humanoid.model.nv
        self._error = np.zeros(2 * nv + humanoid.model.na)

    def frame(self, k: int) -> int:
        return min(max(k, 0), len(self.ref.qpos) - 1)

    def label(self, data: mujoco.MjData, k: int) -> np.ndarray:
        k = self.frame(k)
        m, nv, e = self.h.model, self.h.model.nv, self._error
        mujoco.mj_differentiatePos(m, e[:nv], 1.0, self.ref.qpos[k], data.qpos)
        e[nv:2 * nv] = data.qvel - self.ref.qvel[k]
        e[2 * nv:] = data.act - self.ref.act[k]
        return np.clip(self.ref.ctrl[k] - self.K @ e, -1.0, 1.0)

    def feedforward(self, k: int) -> np.ndarray:
        return self.ref.ctrl[self.frame(k)]

    def reset(self, data: mujoco.MjData, k: int) -> None:
        """Put the humanoid in the reference state of frame k."""
        k = self.frame(k)
        self.h.set_state(data, self.ref.qpos[k], self.ref.qvel[k], self.ref.act[k])


def fallen(humanoid: Humanoid, data: mujoco.MjData) -> bool:
    """Fallen: the head is below 1.2 m or a body other than the feet touches the floor."""
    return data.xpos[humanoid.head_body, 2] < FALL_HEAD_HEIGHT or humanoid.non_foot_ground_contact(data)
