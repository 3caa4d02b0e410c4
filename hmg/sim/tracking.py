"""A behaviour's expert ready to run: its tracking references, and one rollout of it in MuJoCo.

`track` builds (or takes) a behaviour's reference and wraps it in the `TrackingExpert`; `run_episode`
rolls the expert out with executed action clip(label + N(0, σ²)), the clean label kept as the data's
`mean_actions`, as MoCapAct recorded its clip experts. Collection, the expert-quality table and
motion completion's prompt all run the expert through here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmg.mocapact.layout import CONTROL_TIMESTEP, TERMINATION_ERROR
from hmg.sim import clips
from hmg.sim.balance import Statics
from hmg.sim.expert import (
    GAIN_EVERY,
    Reference,
    Standing,
    SteppingConfig,
    TrackingExpert,
    build_reference,
    fallen,
    gain_schedule,
    shipped_stepping_expert,
)
from hmg.sim.humanoid import Humanoid


@dataclass
class Tracked:
    """A behaviour ready to be tracked: its expert and the reference that the error is measured on."""

    behaviour: clips.Behaviour
    expert: TrackingExpert
    ref_joints: np.ndarray  # (N, 56)
    ref_bodies: np.ndarray  # (N, 31, 3)
    resamples: int


def run_episode(
    h: Humanoid,
    tracked: Tracked,
    start: int,
    n_steps: int,
    noise: float,
    rng: np.random.Generator,
    data=None,
    stop_on_error: bool = True,
) -> dict:
    """One expert rollout from the reference state at frame `start`; arrays as the layout stores them."""
    data = h.new_data() if data is None else data
    ex = tracked.expert
    ex.reset(data, start)
    obs, actions, labels = [h.proprioceptive(data)], [], []
    early, survived = False, n_steps
    last = len(tracked.ref_joints) - 1
    for t in range(n_steps):
        k = start + t
        label = ex.label(data, k)
        action = np.clip(label + noise * rng.standard_normal(label.shape), -1.0, 1.0)
        h.step(data, action)
        obs.append(h.proprioceptive(data))
        actions.append(action)
        labels.append(label)
        f = min(k + 1, last)
        if (
            stop_on_error
            and h.termination_error(data, tracked.ref_joints[f], tracked.ref_bodies[f]) > TERMINATION_ERROR
        ):
            early = True
            break
        if not stop_on_error and fallen(h, data):
            survived = t + 1
            break
    return {
        "proprioceptive": np.array(obs, dtype=np.float32),
        "actions": np.array(actions, dtype=np.float32),
        "mean_actions": np.array(labels, dtype=np.float32),
        "early_termination": early,
        "norm_episode_length": float(len(actions) / n_steps),
        "survived_steps": survived,
    }


def track(
    h: Humanoid,
    statics: Statics,
    standing: Standing,
    behaviour: clips.Behaviour,
    reference: Reference | None = None,
    stepping: SteppingConfig | None = None,
) -> Tracked:
    """The behaviour's expert, from `reference` or built; a stepping one with `stepping` (default:
    the expert its family ships with, `SHIPPED_STEPPING_EXPERT`)."""
    if reference is None:
        plan = clips.step_plan(standing, behaviour)
        if plan is not None and stepping is None:
            stepping = shipped_stepping_expert(behaviour.family)
        poses = clips.solve_poses(
            h, statics, standing, behaviour, hold_pelvis_height=plan is not None and stepping.hold_pelvis_height
        )
        reference = build_reference(h, statics, poses, CONTROL_TIMESTEP, stepping=plan is not None)
        if plan is not None:  # stepping: gains along the reference instead of the standing one
            reference = gain_schedule(h, statics, reference, plan.left_load, GAIN_EVERY, stepping=stepping)
    joints, bodies = [], []
    for q in reference.qpos:
        statics.kinematics(q)
        joints.append(q[h.qpos_idx])
        bodies.append(statics.d.xpos[h.tracking_bodies].copy())
    return Tracked(behaviour, TrackingExpert(h, standing, reference), np.array(joints), np.array(bodies), 0)


def clean_rollout_survives(h: Humanoid, tracked: Tracked) -> bool:
    n = tracked.behaviour.n_frames - 1
    ep = run_episode(h, tracked, 0, n, 0.0, np.random.default_rng(0), stop_on_error=False)
    return ep["survived_steps"] == n


def load(h: Humanoid, statics: Statics, standing: Standing, path: str | Path) -> Tracked:
    """The tracked behaviour saved at `path` (an `.expert.npz` that `collect` wrote)."""
    z = np.load(path)
    tracked = track(h, statics, standing, clips.Behaviour.from_json(str(z["behaviour"])), Reference.load(z))
    tracked.resamples = int(z["resamples"])
    return tracked
