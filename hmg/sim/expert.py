"""The closed-loop expert that tracks our synthetic reference behaviours in MuJoCo.

Design (docs/expert.md): a flat-footed A-pose standing
equilibrium from `mj_inverse`; one discounted LQR gain on the 0.03 s zero-order-hold map, linearised
with `mjd_transitionFD`; per behaviour a reference from IK with the root re-balanced by inverse
dynamics, whose joint torques give the feed-forward. The label is

    a = clip(u_ff(k) - K [q ⊖ q_ref(k), v - v_ref(k), act - act_ref(k)], -1, 1)

The standing ankle servos (kp 120 N·m/rad) are far weaker than m·g·h ≈ 690 N·m/rad, so the
posture is an open-loop unstable inverted pendulum: the feedback part is what keeps it up, and the
label therefore depends on the state, as a clip expert's does.

Stepping (`hmg.sim.gait`) changes the contact set, so one linearisation cannot hold it: a stepping
reference carries its own gains (`gain_schedule`), one discounted LQR every 0.18 s about the
reference's pose, its balance cost taken about the feet in proportion to their planned load, and a
foot that carries under 15 % linearised as if lifted (its unilateral contacts cannot pull, as a
linearised contact would) and its world pose held by the cost. `TrackingExpert.label(data, k)`
interpolates between them; in-place behaviours keep the one standing gain. The side step ships with
a second stepping expert, `STEPPING_EXPERTS["force_aware"]`: the swing foot held relative to the
stance foot, each foot's floor load penalised (docs/expert.md), and the pelvis
kept at one height. It keeps more side steps up and fewer marches (`SHIPPED_STEPPING_EXPERT`).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import mujoco
import numpy as np
from scipy.linalg import solve_discrete_are

from hmg.io import atomic_path
from hmg.sim.balance import STANCE_HALF_WIDTH, STANDING_PENETRATION, Footprint, Statics, a_pose, other_foot
from hmg.sim.humanoid import SUBSTEPS, Humanoid

FALL_HEAD_HEIGHT = 1.2  # metres; standing head height is about 1.79 m
GAIN_EVERY = 6  # stepping: one LQR gain per 0.18 s of reference, interpolated between


@dataclass(frozen=True)
class LQRConfig:
    """Weights of the discounted LQR (docs/expert.md)."""

    com_weight: float = 1000.0  # |J (CoM - mid-feet)|^2 in the horizontal plane
    leg_spine_weight: float = 100.0  # joint-angle error of legs and spine
    other_joint_weight: float = 0.3
    velocity_weight: float = 0.03  # 1.0 amplifies the σ = 0.1 execution noise
    activation_weight: float = 1e-3
    discount: float = 0.99  # moves the neutral translation/yaw modes off the unit circle
    # A foot grazing the floor makes a stiff, barely controllable contact mode; a gain that answers
    # it (entries of 10^3: a 1 mrad error saturates the servo) is not used (standing: 25).
    max_gain: float = 100.0


@dataclass(frozen=True)
class SteppingConfig:
    """What only a stepping reference's posture and gains use (apart from LQRConfig, so that tuning
    them leaves the cached standing gain, and with it every in-place behaviour, as it is)."""

    light_load: float = 0.15  # below this share of the weight a foot is linearised as lifted
    # A lifted foot's position and orientation error: without it the LQR lets the swing leg serve
    # as a counterweight and the foot lands 5-11 cm off its foothold (clean march, then a fall).
    swing_foot_weight: float = 1000.0
    swing_foot_rotation_weight: float = 30.0
    # The lifted foot's pose relative to the stance foot instead of in the world: the whole body
    # displaced is then not corrected by the swing foot alone (clean side steps started 1-2 cm off
    # sideways fell, marches did not; relative, neither falls).
    swing_foot_relative: bool = False
    # Weight on each foot's floor load (normal force and its moments about the foot) after the
    # control step, deviating from the reference's: a linearised contact can pull, the floor cannot,
    # and in a wide double support the LQR otherwise lifts the foot that has just landed.
    contact_force_weight: float = 0.0
    # The reference's pelvis kept at the height of its first frame (`clips.solve_poses`). Free, the
    # IK lifts it 3-4 cm and straightens the knees onto their bound whenever a foot is set out by
    # 3 cm or more, so a side step's body changes posture during each swing.
    hold_pelvis_height: bool = False


# The stepping experts that `make locomotion` measures on every family (figures/locomotion_quality_<name>.md),
# and the one each family ships with: force_aware keeps 33/40 noisy side steps up (plain: 5/40) but
# 11/40 marches (plain: 36/40).
STEPPING_EXPERTS = {
    "plain": SteppingConfig(),
    "force_aware": SteppingConfig(swing_foot_relative=True, contact_force_weight=1e-6, hold_pelvis_height=True),
}
SHIPPED_STEPPING_EXPERT = {
    "march": "plain",
    "side_step": "force_aware",
    "turn": "plain",
    "walk": "plain",
    "march_gesture": "plain",
}


def shipped_stepping_expert(family: str) -> SteppingConfig:
    return STEPPING_EXPERTS[SHIPPED_STEPPING_EXPERT[family]]


@dataclass
class Standing:
    """The standing equilibrium and the gain linearised about it."""

    qpos: np.ndarray  # (nq,)
    ctrl: np.ndarray  # (56,) servo activation that holds it
    gain: np.ndarray  # K, (56, 2 nv + na)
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


def linearise(
    humanoid: Humanoid,
    statics: Statics,
    qpos,
    act,
    cfg: LQRConfig,
    load: dict[str, float] | None = None,
    ctrl: np.ndarray | None = None,
    floating: str | None = None,
    stepping: SteppingConfig = SteppingConfig(),
) -> tuple[np.ndarray, ...]:
    """The 0.03 s map (A, B) about the state (qpos, rest, activation `act`) under `ctrl` (= act),
    and the LQR costs: state Q, action R and cross term N. With `floating` ('l' or 'r') that foot's
    floor contacts are left out of the linearisation; `load` weights the feet that the centre of
    mass is balanced over."""
    m, h = humanoid.model, humanoid
    nv, na = m.nv, m.na
    d = humanoid.new_data()
    A = np.zeros((2 * nv + na, 2 * nv + na))
    B = np.zeros((2 * nv + na, m.nu))
    fd_model = h.model_with_foot_lifted(floating) if floating else m
    h.set_state(d, qpos, act=act, model=fd_model)
    d.ctrl[:] = act if ctrl is None else ctrl
    mujoco.mjd_transitionFD(fd_model, d, 1e-6, True, A, B, None, None)
    A6, B6 = np.eye(len(A)), np.zeros_like(B)
    for _ in range(SUBSTEPS):  # zero-order hold over one control step
        B6 = A @ B6 + B
        A6 = A @ A6
    # CoM relative to the load-weighted feet, horizontal plane, as a function of dq.
    statics.kinematics(qpos)
    jac = np.zeros((3, nv))
    mujoco.mj_jacSubtreeCom(m, statics.d, jac, h.root_body)
    foot = {side: (np.zeros((3, nv)), np.zeros((3, nv))) for side in "lr"}  # translation, rotation
    for side, (jp, jr) in foot.items():
        mujoco.mj_jacBody(m, statics.d, jp, jr, h.body_names.index(f"{side}foot"))
    balance = (jac - sum(share * foot[side][0] for side, share in (load or {"l": 0.5, "r": 0.5}).items()))[:2]
    joint_w = np.zeros(nv)
    joint_w[h.dof_idx] = np.where(h.leg_or_spine_joints, cfg.leg_spine_weight, cfg.other_joint_weight)
    Q = np.zeros_like(A)
    Q[:nv, :nv] = cfg.com_weight * balance.T @ balance + np.diag(joint_w)
    if floating:  # the foot's pose in the world (the stance foot stands still) or relative to it
        jp, jr = foot[floating]
        if stepping.swing_foot_relative:
            stance = foot[other_foot(floating)]
            jp, jr = jp - stance[0], jr - stance[1]
        Q[:nv, :nv] += stepping.swing_foot_weight * jp.T @ jp + stepping.swing_foot_rotation_weight * jr.T @ jr
    Q[nv : 2 * nv, nv : 2 * nv] = cfg.velocity_weight * np.eye(nv)
    Q[2 * nv :, 2 * nv :] = cfg.activation_weight * np.eye(na)
    R, N = np.eye(m.nu), np.zeros((len(A), m.nu))
    if stepping.contact_force_weight and load is not None:
        # The loads after the step, F (A6 dx + B6 du): a cost on the state, the action and both.
        F = foot_load_jacobian(h, fd_model, qpos, act)
        Fa, Fb, w = F @ A6, F @ B6, stepping.contact_force_weight
        Q += w * Fa.T @ Fa
        R += w * Fb.T @ Fb
        N = w * Fa.T @ Fb
    return A6, B6, Q, R, N


def foot_loads(humanoid: Humanoid, model: mujoco.MjModel, data: mujoco.MjData, centre: np.ndarray) -> np.ndarray:
    """Per foot (left, right): the floor's normal force on its soles and that force's moments about
    `centre` (2, 2) in x and y, divided by 5 cm so that all six numbers are newtons."""
    out, force = np.zeros(6), np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        for foot in {humanoid.sole_foot[c.geom1], humanoid.sole_foot[c.geom2]} - {-1}:
            mujoco.mj_contactForce(model, data, i, force)
            out[3 * foot] += force[0]
            out[3 * foot + 1 : 3 * foot + 3] += force[0] * (c.pos[:2] - centre[foot]) / 0.05
    return out


def foot_load_jacobian(humanoid: Humanoid, model: mujoco.MjModel, qpos, act, eps: float = 1e-6) -> np.ndarray:
    """d foot_loads / d(dq, qvel, act) at (qpos, rest, act) by forward differences, (6, 2 nv + na),
    moments about the feet's body origins. ctrl does not enter: a servo's force follows its
    filtered activation."""
    nv, na = model.nv, model.na
    d = mujoco.MjData(model)
    humanoid.set_state(d, qpos, act=act, model=model)
    centre = np.array([d.xpos[humanoid.body_names.index(f"{s}foot"), :2] for s in "lr"])

    def loads(dx: np.ndarray) -> np.ndarray:
        d.qpos[:] = qpos
        mujoco.mj_integratePos(model, d.qpos, dx[:nv], 1.0)
        d.qvel[:] = dx[nv : 2 * nv]
        d.act[:] = act + dx[2 * nv :]
        mujoco.mj_forward(model, d)
        return foot_loads(humanoid, model, d, centre)

    base, step = loads(np.zeros(2 * nv + na)), np.zeros(2 * nv + na)
    F = np.empty((6, len(step)))
    for i in range(len(step)):
        step[i] = eps
        F[:, i] = (loads(step) - base) / eps
        step[i] = 0.0
    return F


def solve_riccati(
    a,
    b,
    q,
    r,
    s=None,
    tol: float = 1e-13,
    max_iterations: int = 60,
) -> tuple[np.ndarray, np.ndarray]:
    """The stabilising solution P of the discrete Riccati equation
    aᵀPa - P - (aᵀPb + s)(r + bᵀPb)⁻¹(bᵀPa + sᵀ) + q = 0, and its gain K = (r + bᵀPb)⁻¹(bᵀPa + sᵀ).

    Structure-preserving doubling (13 iterations on the expert's 180-state maps, 6x faster than
    scipy's QZ, gains equal to 1e-10); scipy's `solve_discrete_are` where doubling does not
    converge. Either answer is checked: near a singular pencil a solver can return a wrong P
    without failing."""
    s = np.zeros_like(b) if s is None else s
    r_inv_s = np.linalg.solve(r, s.T)
    A, G, H = a - b @ r_inv_s, b @ np.linalg.solve(r, b.T), q - s @ r_inv_s  # s folded into a and q
    n, eye = len(a), np.eye(len(a))
    with np.errstate(all="ignore"):  # a diverging iteration is caught by the check below
        for _ in range(max_iterations):
            Y = np.linalg.solve(eye + G @ H, np.hstack([A, G]))
            H_next = H + A.T @ H @ Y[:, :n]
            G = G + A @ Y[:, n:] @ A.T
            A = A @ Y[:, :n]
            H_next, G = 0.5 * (H_next + H_next.T), 0.5 * (G + G.T)
            change = np.abs(H_next - H).max() / max(1.0, np.abs(H_next).max())
            H = H_next
            if not change >= tol:  # converged, or NaN
                break
        for solver in ("doubling", "qz"):
            P = H if solver == "doubling" else solve_discrete_are(a, b, q, r, s=s if s.any() else None)
            K = np.linalg.solve(r + b.T @ P @ b, b.T @ P @ a + s.T)
            residual = q + a.T @ P @ a - (a.T @ P @ b + s) @ K - P
            if (
                np.abs(residual).max() < 1e-6 * max(1.0, np.abs(P).max())
                and np.abs(np.linalg.eigvals(a - b @ K)).max() < 1.0
            ):
                return P, K
    raise np.linalg.LinAlgError("the discrete Riccati solution does not satisfy its equation")


def lqr_gain(humanoid: Humanoid, statics: Statics, qpos, act, cfg: LQRConfig, **kwargs) -> np.ndarray:
    """The discounted infinite-horizon LQR gain about one state (see `linearise`)."""
    A, B, Q, R, N = linearise(humanoid, statics, qpos, act, cfg, **kwargs)
    g = np.sqrt(cfg.discount)
    _, K = solve_riccati(g * A, g * B, Q, R, N)  # K = (R + γBᵀPB)⁻¹(γBᵀPA + Nᵀ)
    if np.abs(K).max() > cfg.max_gain:
        raise np.linalg.LinAlgError(f"gain entry {np.abs(K).max():.0f} above {cfg.max_gain:g}")
    return K


def build_standing(
    humanoid: Humanoid, cfg: LQRConfig = LQRConfig(), cache_dir: str | os.PathLike | None = None
) -> Standing:
    """The equilibrium and its gain, cached on disk (keyed by the config and MuJoCo version)."""
    statics = Statics(humanoid)
    key = hashlib.sha1(json.dumps([asdict(cfg), mujoco.__version__, 2]).encode()).hexdigest()[:12]
    path = Path(cache_dir) / f"standing-{key}.npz" if cache_dir else None
    if path is not None and path.exists():
        z = np.load(path)
        feet = {s: Footprint(*z[f"foot_{s}"]) for s in "lr"}
        return Standing(z["qpos"], z["ctrl"], z["gain"], feet)
    qpos, ctrl, feet = standing_equilibrium(humanoid, statics)
    gain = lqr_gain(humanoid, statics, qpos, ctrl, cfg)
    if path is not None:
        with atomic_path(path, keep_suffix=True) as tmp:
            np.savez(
                tmp,
                qpos=qpos,
                ctrl=ctrl,
                gain=gain,
                **{f"foot_{s}": np.array([f.x, f.y, f.yaw, f.z]) for s, f in feet.items()},
            )
    return Standing(qpos, ctrl, gain, feet)


@dataclass
class Reference:
    """A behaviour as the expert tracks it, one row per 0.03 s frame."""

    qpos: np.ndarray  # (N, nq)
    qvel: np.ndarray  # (N, nv)
    act: np.ndarray  # (N, 56): the activation that exerts the inverse-dynamics torques
    ctrl: np.ndarray  # (N, 56): the feed-forward ctrl that makes the filtered activation follow act
    # Stepping: gains linearised along the reference at frames `knots` (linearly interpolated in
    # between); None for in-place behaviours, which all use the standing gain.
    knots: np.ndarray | None = None  # (n,) frame indices, increasing
    gains: np.ndarray | None = None  # (n, 56, 2 nv + na), float32

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"qpos": self.qpos, "qvel": self.qvel, "act": self.act, "ctrl": self.ctrl}
        return out if self.gains is None else {**out, "knots": self.knots, "gains": self.gains}

    @staticmethod
    def load(z) -> "Reference":
        """From the arrays of an `.expert.npz` (see `arrays`)."""
        has_gains = "gains" in z
        return Reference(
            z["qpos"],
            z["qvel"],
            z["act"],
            z["ctrl"],
            z["knots"] if has_gains else None,
            z["gains"] if has_gains else None,
        )


def build_reference(
    humanoid: Humanoid, statics: Statics, qpos: np.ndarray, dt: float, stepping: bool = False
) -> Reference:
    """Velocities, accelerations and re-balanced inverse-dynamics activations along a pose sequence.
    When `stepping`, every re-balance starts from feet pressed in: from first touch (no contact
    force, so no gradient in the tilt) it can settle on a balance on one sole's outer edge."""
    m = humanoid.model
    n = len(qpos)
    qvel = np.zeros((n, m.nv))
    for k in range(n - 1):
        mujoco.mj_differentiatePos(m, qvel[k], dt, qpos[k], qpos[k + 1])
    qvel[-1] = qvel[-2] if n > 1 else 0.0
    qvel = 0.5 * (qvel + np.vstack([qvel[:1], qvel[:-1]]))  # central differences
    qacc = np.gradient(qvel, dt, axis=0) if n > 2 else np.zeros_like(qvel)
    balanced, act = np.empty_like(qpos), np.empty((n, m.nu))
    pressed = np.array([-STANDING_PENETRATION, 0.0, 0.0]) if stepping else None
    for k in range(n):
        balanced[k], tau = statics.rebalance(qpos[k], qvel[k], qacc[k], x0=pressed)
        act[k] = statics.servo_ctrl(balanced[k], tau)
    act = np.clip(act, -1.0, 1.0)
    # ctrl that brings the filtered activation from act[k] to act[k+1] in one control step.
    alpha = _activation_decay(humanoid)
    nxt = np.vstack([act[1:], act[-1:]])
    ctrl = np.clip((nxt - alpha * act) / (1.0 - alpha), -1.0, 1.0)
    return Reference(balanced, qvel, act, ctrl)


def knot_support(left_load: float, stepping: SteppingConfig) -> tuple[dict[str, float], str | None]:
    """The feet's planned shares of the weight at a gain knot, and the foot linearised as if in the
    air (None if both carry `stepping.light_load` or more): one about to lift, or just landed, carries
    almost nothing, and its unilateral contacts cannot pull as linearised contacts would."""
    load = {"l": left_load, "r": 1.0 - left_load}
    light = min(load, key=load.get)
    return load, light if load[light] < stepping.light_load else None


def gain_schedule(
    humanoid: Humanoid,
    statics: Statics,
    reference: Reference,
    left_load: np.ndarray,
    every: int,
    cfg: LQRConfig = LQRConfig(),
    stepping: SteppingConfig = SteppingConfig(),
) -> Reference:
    """The reference with a gain linearised every `every` frames about its pose, activation and
    feed-forward (frozen-time LQR), the balance cost taken about the feet in proportion to their
    planned load. (A time-varying Riccati pass along the same maps fell sooner in the clean march.)"""
    n = len(reference.qpos)
    knots, gains = [], []
    for k in sorted(set(range(0, n, every)) | {n - 1}):
        load, floating = knot_support(float(left_load[k]), stepping)
        try:
            gains.append(
                lqr_gain(
                    humanoid,
                    statics,
                    reference.qpos[k],
                    reference.act[k],
                    cfg,
                    load=load,
                    ctrl=reference.ctrl[k],
                    floating=floating,
                    stepping=stepping,
                )
            )
            knots.append(k)
        except (np.linalg.LinAlgError, ValueError):  # ValueError: scipy's QZ reordering failed
            # A foot grazing the floor can leave a mode on the unit circle or call for an extreme
            # gain: the neighbouring knots' gains are interpolated across this frame instead.
            continue
    if not knots:
        raise RuntimeError("no frame of the reference admits an LQR gain")
    return replace(reference, knots=np.array(knots), gains=np.stack(gains).astype(np.float32))


class TrackingExpert:
    """The LQR tracking policy for one reference: `label(data, k)` is the clean action at frame k."""

    def __init__(self, humanoid: Humanoid, standing: Standing, reference: Reference):
        self.h, self.ref, self.K = humanoid, reference, standing.gain
        nv = humanoid.model.nv
        self._error = np.zeros(2 * nv + humanoid.model.na)
        # Stored as float32; widened once here rather than at every control step.
        self._gains = None if reference.gains is None else reference.gains.astype(np.float64)

    def frame(self, k: int) -> int:
        return min(max(k, 0), len(self.ref.qpos) - 1)

    def _knot(self, k: float) -> tuple[int, float]:
        """The knot at or before frame k and the weight of the next one."""
        knots = self.ref.knots
        i = int(np.searchsorted(knots, k, side="right")) - 1
        if i >= len(knots) - 1:
            return len(knots) - 1, 0.0
        return i, (k - knots[i]) / (knots[i + 1] - knots[i])

    def label(self, data: mujoco.MjData, k: int) -> np.ndarray:
        k = self.frame(k)
        m, nv, e = self.h.model, self.h.model.nv, self._error
        mujoco.mj_differentiatePos(m, e[:nv], 1.0, self.ref.qpos[k], data.qpos)
        e[nv : 2 * nv] = data.qvel - self.ref.qvel[k]
        e[2 * nv :] = data.act - self.ref.act[k]
        if self._gains is None:
            feedback = self.K @ e
        else:  # two matrix-vector products instead of an interpolated 56 x 180 matrix
            i, w = self._knot(k)
            feedback = self._gains[i] @ e
            if w:
                feedback = (1.0 - w) * feedback + w * (self._gains[i + 1] @ e)
        return np.clip(self.ref.ctrl[k] - feedback, -1.0, 1.0)

    def feedforward(self, k: int) -> np.ndarray:
        return self.ref.ctrl[self.frame(k)]

    def reset(self, data: mujoco.MjData, k: int) -> None:
        """Put the humanoid in the reference state of frame k."""
        k = self.frame(k)
        self.h.set_state(data, self.ref.qpos[k], self.ref.qvel[k], self.ref.act[k])


def fallen(humanoid: Humanoid, data: mujoco.MjData) -> bool:
    """Fallen: the head is below 1.2 m or a body other than the feet touches the floor."""
    return data.xpos[humanoid.head_body, 2] < FALL_HEAD_HEIGHT or humanoid.non_foot_ground_contact(data)
