"""The CMU humanoid of MoCapAct (dm_control's `CMUHumanoidPositionControlledV2020`) and a fast path to
its observables.

dm_control builds the model; everything that runs in a hot loop (the expert, data collection, policy
rollouts) then works on the raw `MjModel`/`MjData`, with the observables gathered by precomputed
indices. `tests/test_humanoid.py` checks this fast path against dm_control's own observables.
"""

from __future__ import annotations

import copy
import functools

import mujoco
import numpy as np
from dm_control import composer
from dm_control.locomotion.arenas import floors
from dm_control.locomotion.walkers import cmu_humanoid

from hmg.mocapact.layout import (
    CONTROL_TIMESTEP,
    EMBEDDED_OBSERVABLES,
    GPT_OBSERVABLES,
    PHYSICS_TIMESTEP,
    observable_indices,
)

SUBSTEPS = round(CONTROL_TIMESTEP / PHYSICS_TIMESTEP)  # 6
_TOUCH_THRESHOLD = 1e-3  # dm_control legacy_base: touch observables are binarised at this value
_TORQUE_THRESHOLD = 60.0  # dm_control cmu_humanoid: torque observables are tanh(2 v / 60)
FOOT_BODIES = ("lfoot", "ltoes", "rfoot", "rtoes")
# The heavy chain that balance depends on: its joints get their own LQR weight and its clipped
# feed-forward is counted in the expert-quality table.
LEG_AND_SPINE_PARTS = ("femur", "tibia", "foot", "toes", "lowerback", "upperback", "thorax")


# The observables that determine the physics state (docs/protocols.md): root position and orientation,
# root velocities from the velocimeter and gyro at the root's origin, joint angles and velocities,
# actuator activations.
STATE_OBSERVABLES = (
    "position",
    "orientation",
    "joints_pos",
    "joints_vel",
    "sensors_velocimeter",
    "sensors_gyro",
    "actuator_activation",
)


def state_from_observables(o: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qpos, qvel, act) in the layout root-then-observable-joints (free joint 7 + 56, 6 + 56) from one
    row's `STATE_OBSERVABLES`; exact up to the float32 of the stored row."""
    o = {n: np.asarray(o[n], dtype=np.float64) for n in STATE_OBSERVABLES}
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, o["orientation"])
    rotation = o["orientation"].reshape(3, 3)
    qpos = np.r_[o["position"], quat, o["joints_pos"]]
    qvel = np.r_[rotation @ o["sensors_velocimeter"], o["sensors_gyro"], o["joints_vel"]]
    return qpos, qvel, o["actuator_activation"]


def expand_state(reduced: np.ndarray, root: int, idx: np.ndarray, size: int) -> np.ndarray:
    """A model's qpos or qvel (last axis `size`) from the layout root-then-observable-joints (of one state
    or of frames): `root` free-joint coordinates first, then one per joint, which goes to its address in `idx`."""
    reduced = np.asarray(reduced, dtype=np.float64)
    out = np.zeros((*reduced.shape[:-1], size))
    out[..., :root], out[..., idx] = reduced[..., :root], reduced[..., root:]
    return out


def is_leg_or_spine(name: str) -> bool:
    return any(part in name for part in LEG_AND_SPINE_PARTS)


class _StandTask(composer.Task):
    """The smallest composer task that holds the walker on a flat floor with MoCapAct's timing."""

    def __init__(self, walker, arena):
        self._walker, self._arena = walker, arena
        walker.create_root_joints(arena.attach(walker))
        self.set_timesteps(control_timestep=CONTROL_TIMESTEP, physics_timestep=PHYSICS_TIMESTEP)
        for name, obs in walker.observables.as_dict().items():
            # prev_action raises in this walker; cameras are not proprioception.
            obs.enabled = not any(s in name for s in ("prev_action", "camera"))

    @property
    def root_entity(self):
        return self._arena

    def get_reward(self, physics):
        return 0.0


def make_environment(seed: int = 0) -> composer.Environment:
    """A dm_control composer environment: the 2020 CMU humanoid on a flat floor, 0.005 s / 0.03 s."""
    walker = cmu_humanoid.CMUHumanoidPositionControlledV2020()
    return composer.Environment(
        _StandTask(walker, floors.Floor()), random_state=seed, strip_singleton_obs_buffer_dim=True
    )


class Humanoid:
    """The walker's raw MuJoCo model plus index tables for its observables and actuators.

    `step` advances the physics as dm_control does (`legacy_step`: mj_step2, mj_step, mj_step1), so
    `data` always holds up-to-date position- and velocity-dependent fields, and a trajectory stepped
    here is the same trajectory that `composer.Environment.step` produces.
    """

    def __init__(self):
        self.env = make_environment()
        self.env.reset()
        physics = self.env.physics
        walker = self.env.task._walker
        self.walker = walker
        # Composer recompiles its physics at every reset; this model is ours for the hot loops.
        self.model: mujoco.MjModel = physics.model.ptr
        m = self.model
        act = physics.bind(walker.actuators)
        joints = physics.bind(walker.observable_joints)
        self.actuator_names = tuple(a.name for a in walker.actuators)
        self.joint_names = tuple(j.name for j in walker.observable_joints)
        self.leg_or_spine_joints = np.array([is_leg_or_spine(n) for n in self.joint_names])
        self.leg_or_spine_actuators = np.array([is_leg_or_spine(n) for n in self.actuator_names])
        self.qpos_idx = np.asarray(joints.qposadr, dtype=np.int64)
        self.dof_idx = np.asarray(joints.dofadr, dtype=np.int64)
        self.joint_range = np.asarray(joints.range, dtype=np.float64)  # (56, 2)
        # Position servo: force = gain * act + b0 + b1 * q  (b1 = -kp).
        self.gain = np.asarray(act.gainprm[:, 0], dtype=np.float64)
        self.bias0 = np.asarray(act.biasprm[:, 0], dtype=np.float64)
        self.kp = -np.asarray(act.biasprm[:, 1], dtype=np.float64)
        self.root_body = physics.bind(walker.root_body).element_id
        self.head_body = physics.bind(walker.head).element_id
        self.end_effector_bodies = np.array([physics.bind(b).element_id for b in walker.end_effectors])
        self._appendages = np.r_[self.end_effector_bodies, self.head_body]
        self.body_names = tuple(m.body(i).name.split("/")[-1] for i in range(m.nbody))
        # The 31 bodies that dm_control's tracking tasks compare with the reference (all but root).
        self.tracking_bodies = np.array([physics.bind(b).element_id for b in walker.mocap_tracking_bodies])

        def sensor_cols(sensors):
            bound = physics.bind(sensors)
            return np.concatenate([np.arange(a, a + d) for a, d in zip(bound.adr, bound.dim)])

        sensor = walker.mjcf_model.sensor
        self._velocimeter = sensor_cols(sensor.velocimeter)
        self._gyro = sensor_cols(sensor.gyro)
        self._accelerometer = sensor_cols(sensor.accelerometer)
        self._touch = sensor_cols(sensor.touch)
        self._torque = sensor_cols(sensor.torque)
        self._end_effectors = sensor_cols(walker.end_effectors_pos_sensors)
        self.foot_geoms = self._geoms_below(("lfoot", "rfoot"))
        self.sole_geoms = {
            s: np.array([g for g in self._geoms_below((f"{s}foot",)) if m.geom_contype[g]]) for s in "lr"
        }
        # Per geom: 0 for a left sole geom, 1 for a right one, -1 otherwise (a lookup for contact loops).
        self.sole_foot = np.full(m.ngeom, -1)
        for i, s in enumerate("lr"):
            self.sole_foot[self.sole_geoms[s]] = i
        self.floor_geoms = np.array([i for i in range(m.ngeom) if m.geom_bodyid[i] == 0])
        self._lifted_models: dict[str, mujoco.MjModel] = {}

    def model_with_foot_lifted(self, side: str) -> mujoco.MjModel:
        """A copy of the model in which the `side` ('l' or 'r') foot's sole cannot touch the floor
        (the expert linearises a foot about to lift this way); made once, `model` stays untouched."""
        if side not in self._lifted_models:
            m = copy.copy(self.model)
            m.geom_contype[self.sole_geoms[side]] = 0
            m.geom_conaffinity[self.sole_geoms[side]] = 0
            self._lifted_models[side] = m
        return self._lifted_models[side]

    def _geoms_below(self, body_names) -> np.ndarray:
        m = self.model
        roots = {self.body_names.index(n) for n in body_names}
        inside = set()
        for b in range(m.nbody):  # bodies are ordered parents first
            if b in roots or m.body_parentid[b] in inside:
                inside.add(b)
        return np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in inside])

    # -- actuation -------------------------------------------------------------------------
    def q_to_ctrl(self, q: np.ndarray) -> np.ndarray:
        """The ctrl in [-1, 1] whose servo target is the joint angle q (the range maps affinely)."""
        lo, hi = self.joint_range[:, 0], self.joint_range[:, 1]
        return 2.0 * (q - lo) / (hi - lo) - 1.0

    def ctrl_to_q(self, ctrl: np.ndarray) -> np.ndarray:
        lo, hi = self.joint_range[:, 0], self.joint_range[:, 1]
        return lo + (np.asarray(ctrl) + 1.0) * 0.5 * (hi - lo)

    # -- simulation ------------------------------------------------------------------------
    def model_qpos(self, reduced: np.ndarray) -> np.ndarray:
        """qpos from the free joint's 7 then the observable joints' 56 coordinates (`expand_state`)."""
        return expand_state(reduced, 7, self.qpos_idx, self.model.nq)

    def model_qvel(self, reduced: np.ndarray) -> np.ndarray:
        """qvel from the free joint's 6 then the observable joints' 56 velocities (`expand_state`)."""
        return expand_state(reduced, 6, self.dof_idx, self.model.nv)

    def new_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    def set_state(self, data: mujoco.MjData, qpos, qvel=None, act=None, model: mujoco.MjModel | None = None) -> None:
        """The state, and its derived quantities computed on `model` (default: the humanoid's)."""
        data.qpos[:] = qpos
        data.qvel[:] = 0.0 if qvel is None else qvel
        data.act[:] = 0.0 if act is None else act
        data.time = 0.0
        mujoco.mj_forward(self.model if model is None else model, data)

    def step(self, data: mujoco.MjData, ctrl: np.ndarray) -> None:
        """One control step (6 physics steps) with ctrl held, in dm_control's stepping convention."""
        data.ctrl[:] = ctrl
        mujoco.mj_step2(self.model, data)
        mujoco.mj_step(self.model, data, SUBSTEPS - 1)
        mujoco.mj_step1(self.model, data)

    def non_foot_ground_contact(self, data: mujoco.MjData) -> bool:
        """MoCapAct's fall test: a walker geom outside the feet touches the floor."""
        if data.ncon == 0:
            return False
        g1, g2 = data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]
        floor1, floor2 = np.isin(g1, self.floor_geoms), np.isin(g2, self.floor_geoms)
        other = np.where(floor1, g2, np.where(floor2, g1, -1))
        other = other[other >= 0]
        return bool(np.any(~np.isin(other, self.foot_geoms)))

    def termination_error(self, data: mujoco.MjData, ref_joints: np.ndarray, ref_bodies: np.ndarray) -> float:
        """dm_control's tracking error: 0.5 mean |body position error| + 0.5 mean |joint error|."""
        bodies = np.mean(np.abs(data.xpos[self.tracking_bodies] - ref_bodies))
        joints = np.mean(np.abs(data.qpos[self.qpos_idx] - ref_joints))
        return float(0.5 * bodies + 0.5 * joints)

    # -- observables -----------------------------------------------------------------------
    def observables(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """The walker observables that we store, computed from raw MjData as dm_control does."""
        root_xmat = data.xmat[self.root_body].reshape(3, 3)
        root_xpos = data.xpos[self.root_body]
        appendages = self._appendages
        s = data.sensordata
        return {
            "actuator_activation": data.act.copy(),
            "appendages_pos": ((data.xpos[appendages] - root_xpos) @ root_xmat).reshape(-1),
            "body_height": root_xpos[2:3].copy(),
            "end_effectors_pos": s[self._end_effectors].copy(),
            "head_height": data.xpos[self.head_body, 2:3].copy(),
            "joints_pos": data.qpos[self.qpos_idx].copy(),
            "joints_vel": data.qvel[self.dof_idx].copy(),
            "orientation": data.xmat[self.root_body].copy(),
            "position": root_xpos.copy(),
            "sensors_accelerometer": s[self._accelerometer].copy(),
            "sensors_gyro": s[self._gyro].copy(),
            "sensors_torque": np.tanh(2.0 * s[self._torque] / _TORQUE_THRESHOLD),
            "sensors_touch": (s[self._touch] > _TOUCH_THRESHOLD).astype(np.float64),
            "sensors_velocimeter": s[self._velocimeter].copy(),
            "world_zaxis": root_xmat[2].copy(),
        }

    def proprioceptive(self, data: mujoco.MjData) -> np.ndarray:
        """One `proprioceptive` row of our files: EMBEDDED_OBSERVABLES concatenated, float32."""
        obs = self.observables(data)
        return np.concatenate([obs[n] for n, _ in EMBEDDED_OBSERVABLES]).astype(np.float32)

    def gpt_observation(self, data: mujoco.MjData) -> np.ndarray:
        """MoCapAct's 206-dim GPT observation (float32)."""
        obs = self.observables(data)
        return np.concatenate([obs[n] for n, _ in GPT_OBSERVABLES]).astype(np.float32)


@functools.cache
def embedded_indices() -> dict[str, np.ndarray]:
    return observable_indices(EMBEDDED_OBSERVABLES)
