"""Synthetic reference behaviours for the CMU humanoid, written as dm_control mocap clips.

A behaviour is a few sinusoidal channels on upper-body joints (and on pelvis height and the centre
of mass), drawn from a seed. Legs and root are never specified: whole-body IK solves them so that
both soles stay flat on their footprints and the centre of mass stays over the support, which
makes every behaviour quasi-statically feasible. Clips are named in MoCapAct's style
(`SYN_wave_003`), their snippets `<clip>-<start>-<end>` (frames, end inclusive).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import h5py
import mujoco
import numpy as np
from dm_control.locomotion.tasks.reference_pose import utils

from hmg.config import FAMILIES, IN_PLACE_FAMILIES, LOCOMOTION_FAMILIES
from hmg.io import atomic_path, write_text
from hmg.mocapact.layout import CONTROL_TIMESTEP, SNIPPET_MAX, SNIPPET_OVERLAP
from hmg.sim import gait
from hmg.sim.balance import STANCE_HALF_WIDTH, UPRIGHT_QUAT, Statics, other_foot
from hmg.sim.humanoid import Humanoid

BLEND_SECONDS = 1.0  # channels fade in with a raised cosine, so every clip starts standing
KEYFRAME_EVERY = 3  # IK every 0.09 s, poses linearly interpolated in between
SPINE = ("lowerback", "upperback", "thorax")
SPINE_ROLL = tuple(f"{j}rz" for j in SPINE)
STEPPING_ROLL_WEIGHT = 0.03  # pelvis roll, 10x looser than the other root rotations
# Stepping keeps the ankle's twist (footrz, whose axis is tilted 11 degrees from the vertical, so the
# IK flattens a sole with it) 0.25 rad inside its limit: left free, the IK puts it at 0.32 of 0.35 rad,
# where the position servo can exert only about 1 N m toward the limit while single support needs
# 5 N m more (its activation is clipped, no feedback is left that way and the body drifts over the
# swing side). A bound, not a pull to one angle: a foot set wide (a side step) needs the twist the
# other way, and pulled to 0.1 rad there the IK straightens the knees onto their limit, stalls 0.8 mm
# off flat and bends the spine until the pelvis and upper back collide; the knees therefore stay bent
# by 0.2 rad at least. make locomotion (5 behaviours x 8 noisy): with the pull, march 36/40, turn
# 36/40, walk 24/40, side step 0/40 (clean 0/5); with these bounds 36, 36, 22 and 5/40 (clean 5/5).
STEPPING_BOUNDS = {
    "lfootrz": (-np.inf, 0.1, 3.0),
    "rfootrz": (-0.1, np.inf, 3.0),
    "ltibiarx": (0.2, np.inf, 1.0),
    "rtibiarx": (0.2, np.inf, 1.0),
}
STEPPING_PREFERENCES = {"ltibiarx": (0.3, 0.03), "rtibiarx": (0.3, 0.03)}  # knees a little bent
TIMING = gait.Timing()
# Walking's weak phase is single support on the front foot (docs/decision-log.md, "Walking: where the
# step-to falls"): a shorter swing and slower shifts keep 32/40 noisy two-step walks up over the whole
# plan, the shipped timing 20/40.
FAMILY_TIMING = {"walk": gait.Timing(shift=3.0, swing=0.5)}
STEPS = (3, 5)  # steps per march, turn, walk: enough to fill most of a 15-s episode with stepping
NECK = ("lowerneck", "upperneck", "head")
GESTURES = ("wave", "arm_swing", "arms_raise", "reach", "head")  # arms and head only: the legs step


class InfeasibleBehaviour(RuntimeError):
    """The IK cannot keep both feet planted and the centre of mass on target."""


@dataclass(frozen=True)
class Channel:
    """joint(t) = base + bias + amp * sin(2π freq t + phase), blended in over the first second."""

    joint: str
    amp: float
    freq: float
    phase: float
    bias: float = 0.0


@dataclass(frozen=True)
class Behaviour:
    name: str
    family: str
    seed: int
    duration: float  # seconds
    channels: tuple[Channel, ...] = ()
    squat: tuple[float, float] = (0.0, 0.0)  # pelvis drop amplitude (m), frequency (Hz)
    com: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # x amp, y amp (m), freq, phase
    scale: float = 1.0  # shrunk by resampling when the clean rollout falls
    # Locomotion: footsteps (swing side, dx, dy, dyaw) from that foot's standing footprint, taken
    # in order with `timing(family)`; empty for in-place behaviours (both feet planted throughout).
    steps: tuple[tuple[str, float, float, float], ...] = ()

    @property
    def n_frames(self) -> int:
        return int(round(self.duration / CONTROL_TIMESTEP)) + 1

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @staticmethod
    def from_json(text: str) -> "Behaviour":
        d = json.loads(text)
        d["channels"] = tuple(Channel(**c) for c in d["channels"])
        d["squat"], d["com"] = tuple(d["squat"]), tuple(d["com"])
        d["steps"] = tuple((str(side), *map(float, rest)) for side, *rest in d.get("steps", ()))
        return Behaviour(**d)


def family_of(clip: str) -> str | None:
    """The family of an embedded clip id (`SYN_walk_003` -> walk); None for any other id."""
    match = re.fullmatch(r"SYN_(.+)_\d{3}", clip)
    return match.group(1) if match and match.group(1) in FAMILIES else None


def _mirror(joint: str) -> float:
    """Right-side ry/rz joints are mirrored (sign -1); rx is not."""
    return -1.0 if joint.startswith("r") and joint[-2:] in ("ry", "rz") else 1.0


def _arm_pair(rng, side_choice: bool) -> tuple[str, ...]:
    return ("l", "r") if not side_choice else (rng.choice(["l", "r"]),)


def _family_channels(family: str, rng: np.random.Generator, amp: float = 1.0) -> dict:
    """Channels and global targets of one family, amplitudes scaled by `amp`."""
    U = rng.uniform
    ch, out = [], {}
    ph = lambda: U(0, 2 * np.pi)  # noqa: E731
    if family == "stand":
        f = U(0.1, 0.4)
        ch += [Channel(f"{s}humerusrx", amp * U(0, 0.1), f, ph()) for s in "lr"]
    elif family == "wave":
        s = rng.choice(["l", "r"])
        sign, f = _mirror(f"{s}humerusrz"), U(0.8, 2.0)
        ch += [
            Channel(f"{s}humerusrz", 0.0, f, 0.0, bias=-sign * amp * U(1.2, 2.0)),
            Channel(f"{s}radiusrx", amp * U(0.3, 0.6), f, ph(), bias=amp * U(0.5, 1.2) - 0.3),
            Channel(f"{s}humerusry", sign * amp * U(0.1, 0.4), f, ph()),
        ]
    elif family == "arm_swing":
        a, f, p = amp * U(0.2, 0.6), U(0.5, 1.2), ph()
        ch += [Channel("lhumerusrx", a, f, p), Channel("rhumerusrx", a, f, p + np.pi)]
    elif family == "arms_raise":
        a, f, p = amp * U(0.3, 0.9), U(0.2, 0.6), ph()
        offset = 0.0 if rng.random() < 0.5 else np.pi
        ch += [Channel("lhumerusrz", a, f, p, bias=-a), Channel("rhumerusrz", -a, f, p + offset, bias=a)]
    elif family == "reach":
        f = U(0.2, 0.5)
        for s in _arm_pair(rng, rng.random() < 0.5):
            a, p = amp * U(0.3, 0.5), ph()
            ch += [Channel(f"{s}humerusrx", a, f, p, bias=-a), Channel(f"{s}radiusrx", amp * U(0.1, 0.3), f, p + np.pi)]
    elif family == "head":
        joints = [f"{n}r{a}" for n in NECK for a in "xyz"]
        for j in rng.choice(joints, size=5, replace=False):
            ch.append(Channel(str(j), amp * U(0.05, 0.35) / 3, U(0.2, 1.0), ph()))
    elif family == "twist":
        f, p = U(0.15, 0.6), ph()
        ch += [Channel(f"{j}ry", amp * U(0.05, 0.2), f, p) for j in SPINE]
    elif family == "side_bend":
        f, p = U(0.15, 0.5), ph()
        ch += [Channel(f"{j}rz", amp * U(0.02, 0.06), f, p) for j in SPINE]
    elif family == "fwd_bend":
        f, p = U(0.1, 0.3), ph()
        for j in SPINE:
            a = amp * U(0.03, 0.1)
            ch.append(Channel(f"{j}rx", a, f, p, bias=a))
    elif family == "squat":
        out["squat"] = (amp * U(0.03, 0.10), U(0.2, 0.45))
    elif family == "weight_shift":
        out["com"] = (0.0, amp * U(0.01, 0.025), U(0.15, 0.4), ph())  # 4 cm falls under noise
    elif family == "sway":
        out["com"] = (amp * U(0.005, 0.02), amp * U(0.0, 0.015), U(0.15, 0.4), ph())
    else:
        raise ValueError(f"unknown behaviour family {family!r}; expected one of {FAMILIES}")
    out["channels"] = tuple(ch)
    return out


def timing(family: str) -> gait.Timing:
    """The gait timing of a locomotion family."""
    return FAMILY_TIMING.get(family, TIMING)


def _footsteps(family: str, rng: np.random.Generator, amp: float) -> tuple:
    """Quasi-static steps (see `gait`), feet alternating: offsets of the swing foot from its standing
    footprint. March, turn and walk take 3-5 steps (`STEPS`), a side step two out-and-backs."""
    U, first = rng.uniform, str(rng.choice(["l", "r"]))
    sides = [first, other_foot(first)]
    n = int(rng.integers(STEPS[0], STEPS[1] + 1))
    if family in ("march", "march_gesture"):  # each foot lifts and lands where it stood
        return tuple((sides[i % 2], 0.0, 0.0, 0.0) for i in range(n))
    if family == "side_step":  # one foot steps out and back, then the other
        out = []
        for side in sides:
            dy = amp * U(0.05, 0.10) * (1.0 if side == "l" else -1.0)
            out += [(side, 0.0, dy, 0.0), (side, 0.0, 0.0, 0.0)]
        return tuple(out)
    if family == "turn":  # both feet rotate about the stance centre, the turn side first, a pair at a time
        angle = amp * U(0.075, 0.15) * (1.0 if first == "l" else -1.0)  # 0.15-0.3 rad fell half as often
        steps = []
        for i in range(n):
            side, yaw = sides[i % 2], angle * (i // 2 + 1)
            y = STANCE_HALF_WIDTH * (1.0 if side == "l" else -1.0)
            steps.append((side, -y * np.sin(yaw), y * (np.cos(yaw) - 1.0), yaw))
        return tuple(steps)
    # walk, forward or backward: one foot steps, the other closes up to it (a step-to gait), and so on
    length = amp * U(0.10, 0.15) * (1.0 if rng.random() < 0.5 else -1.0)
    return tuple((sides[i % 2], length * (i // 2 + 1), 0.0, 0.0) for i in range(n))


def sample_behaviour(family: str, index: int, seed: int, duration: float, scale: float = 1.0) -> Behaviour:
    """Behaviour number `index` of `family`, drawn from `seed` (same arguments, same behaviour).
    A locomotion behaviour lasts as long as its footsteps take (`timing(family)`), not `duration`."""
    rng = np.random.default_rng([seed, FAMILIES.index(family) if family in FAMILIES else 99, index])
    name = f"SYN_{family}_{index:03d}"
    if family in LOCOMOTION_FAMILIES:
        steps = _footsteps(family, rng, scale)
        seconds = np.ceil(timing(family).seconds(steps) / CONTROL_TIMESTEP) * CONTROL_TIMESTEP
        # A march with an upper-body gesture at the amplitude a combo's parts have.
        gesture = _family_channels(str(rng.choice(GESTURES)), rng, 0.6 * scale) if family == "march_gesture" else {}
        return Behaviour(name, family, seed, float(np.round(seconds, 2)), scale=scale, steps=steps, **gesture)
    if family == "combo":
        parts = rng.choice(
            [f for f in IN_PLACE_FAMILIES if f not in ("stand", "combo")], size=int(rng.integers(2, 4)), replace=False
        )
        merged: dict = {"channels": ()}
        for part in parts:
            spec = _family_channels(str(part), rng, 0.6 * scale)
            merged["channels"] += spec.pop("channels")
            merged.update(spec)
        # Two parts may drive the same joint: keep the first.
        seen, channels = set(), []
        for c in merged.pop("channels"):
            if c.joint not in seen:
                seen.add(c.joint)
                channels.append(c)
        return Behaviour(name, family, seed, duration, tuple(channels), scale=scale, **merged)
    return Behaviour(name, family, seed, duration, scale=scale, **_family_channels(family, rng, scale))


def shrink(behaviour: Behaviour, factor: float = 0.7) -> Behaviour:
    """The same behaviour with every amplitude (and bias) scaled by `factor`."""
    channels = tuple(replace(c, amp=c.amp * factor, bias=c.bias * factor) for c in behaviour.channels)
    squat = (behaviour.squat[0] * factor, behaviour.squat[1])
    com = (behaviour.com[0] * factor, behaviour.com[1] * factor, *behaviour.com[2:])
    steps = tuple((side, dx * factor, dy * factor, dyaw * factor) for side, dx, dy, dyaw in behaviour.steps)
    return replace(behaviour, channels=channels, squat=squat, com=com, steps=steps, scale=behaviour.scale * factor)


# -- from a behaviour to a physically balanced pose sequence ----------------------------------
def blend(t: np.ndarray) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(t / BLEND_SECONDS, 0.0, 1.0))


def targets(humanoid: Humanoid, standing_qpos: np.ndarray, behaviour: Behaviour):
    """Per-frame joint angles of the driven joints, pelvis height and CoM offset."""
    t = np.arange(behaviour.n_frames) * CONTROL_TIMESTEP
    w = blend(t)
    joints = np.tile(standing_qpos[humanoid.qpos_idx], (len(t), 1))
    for c in behaviour.channels:
        i = humanoid.joint_names.index(c.joint)
        joints[:, i] += w * (c.bias + c.amp * np.sin(2 * np.pi * c.freq * t + c.phase))
    lo, hi = humanoid.joint_range.T
    joints = np.clip(joints, lo + 1e-3, hi - 1e-3)
    dz, fz = behaviour.squat
    pelvis = standing_qpos[2] - w * dz * 0.5 * (1 - np.cos(2 * np.pi * fz * t))
    ax, ay, fc, pc = behaviour.com
    com = w[:, None] * np.stack([ax * np.sin(2 * np.pi * fc * t + pc), ay * np.sin(2 * np.pi * fc * t + pc)], axis=1)
    return joints, pelvis, com


def step_plan(standing, behaviour: Behaviour) -> gait.Plan | None:
    """The footstep plan of a locomotion behaviour (None for in-place ones)."""
    if not behaviour.steps:
        return None
    feet = standing.feet
    footholds = tuple(
        (side, feet[side].x + dx, feet[side].y + dy, feet[side].yaw + dyaw) for side, dx, dy, dyaw in behaviour.steps
    )
    # A resampled (shrunk) behaviour also lifts its feet less.
    base = timing(behaviour.family)
    return gait.plan(feet, footholds, replace(base, lift=base.lift * min(1.0, behaviour.scale)), behaviour.n_frames)


def _facing(heading: float) -> np.ndarray:
    """The upright root orientation turned by `heading` about the vertical."""
    turn, out = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, np.array([0.0, 0.0, 1.0]), heading)
    mujoco.mju_mulQuat(out, turn, UPRIGHT_QUAT)
    return out


def solve_stepping_pose(
    statics: Statics,
    qpos: np.ndarray,
    feet: dict,
    com_xy: np.ndarray,
    heading: float = 0.0,
    pelvis_z: float | None = None,
) -> tuple[np.ndarray, float]:
    """The stepping IK (`Statics.solve` with the spine's lateral bend and the pelvis roll free, the
    knees kept bent and the ankle twist bounded) for one frame: feet where `feet` say, the centre of
    mass at `com_xy`, the pelvis facing `heading` at height `pelvis_z` (free if None)."""
    return statics.solve(
        qpos,
        feet,
        com_xy,
        pelvis_z,
        upright=_facing(heading),
        free_joints=SPINE_ROLL,
        roll_weight=STEPPING_ROLL_WEIGHT,
        preferences=STEPPING_PREFERENCES,
        bounds=STEPPING_BOUNDS,
    )


def solve_poses(
    humanoid: Humanoid, statics: Statics, standing, behaviour: Behaviour, hold_pelvis_height: bool = False
) -> np.ndarray:
    """qpos per frame: IK at keyframes (warm-started), linear interpolation in between. Stepping
    frees the spine's lateral bend and the pelvis roll, which single support needs (the ankle has
    no roll joint). With `hold_pelvis_height` every stepping frame keeps the pelvis at the height
    that the first frame's stepping pose has (see `SteppingConfig.hold_pelvis_height`)."""
    joints, pelvis, com = targets(humanoid, standing.qpos, behaviour)
    statics.kinematics(standing.qpos)
    com0 = statics.com()[:2]
    plan = step_plan(standing, behaviour)
    n = behaviour.n_frames
    # Stepping solves every frame: between keyframes a swinging leg's interpolated pose sinks the
    # feet by up to 1 mm (2 kN in the contact model) and kinks the velocities.
    every = 1 if plan is not None else KEYFRAME_EVERY
    keys = sorted(set(range(0, n, every)) | {n - 1})
    q = standing.qpos.copy()
    pelvis_z = None
    if plan is not None and hold_pelvis_height:
        q[humanoid.qpos_idx] = joints[0]
        pelvis_z = float(
            solve_stepping_pose(statics, q, plan.footprints(0), plan.com[0] + com[0], plan.heading[0])[0][2]
        )
    key_poses = []
    for k in keys:
        q = q.copy()
        q[humanoid.qpos_idx] = joints[k]
        if plan is None:
            q, err = statics.solve(q, standing.feet, com0 + com[k], pelvis[k])
        else:
            q, err = solve_stepping_pose(
                statics, q, plan.footprints(k), plan.com[k] + com[k], plan.heading[k], pelvis_z
            )
        if err > 2e-3:
            raise InfeasibleBehaviour(f"{behaviour.name}: IK error {err * 1000:.1f} mm at frame {k}")
        key_poses.append(q)
    key_poses = np.array(key_poses)
    out = np.empty((n, humanoid.model.nq))
    for a, b, qa, qb in zip(keys[:-1], keys[1:], key_poses[:-1], key_poses[1:]):
        for k in range(a, b + 1):
            s = (k - a) / (b - a)
            out[k] = (1 - s) * qa + s * qb
            out[k, 3:7] /= np.linalg.norm(out[k, 3:7])
    return out


# -- clip files -------------------------------------------------------------------------------
def snippet_bounds(n_frames: int) -> list[tuple[int, int]]:
    """MoCapAct-style snippets (first, last frame inclusive) covering a clip of n_frames."""
    bounds, start = [], 0
    while True:
        end = min(start + SNIPPET_MAX, n_frames - 1)
        bounds.append((start, end))
        if end == n_frames - 1:
            return bounds
        start = end - SNIPPET_OVERLAP


def snippet_name(clip: str, start: int, end: int) -> str:
    return f"{clip}-{start}-{end}"


def mocap_features(humanoid: Humanoid, qpos: np.ndarray, qvel: np.ndarray) -> dict[str, np.ndarray]:
    """dm_control's walker features per frame (what a CMU-2020 mocap file stores), (N, dim) each."""
    physics, walker = humanoid.env.physics, humanoid.walker
    frames = []
    for q, v in zip(qpos, qvel):
        physics.data.qpos[:] = q
        physics.data.qvel[:] = v
        physics.forward()
        frames.append({k: np.ravel(x) for k, x in utils.get_features(physics, walker).items()})
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def write_mocap_file(
    path: str | os.PathLike, clips: dict[str, dict[str, np.ndarray]], attrs: dict[str, dict[str, str]] | None = None
) -> None:
    """dm_control's mocap trajectory HDF5 for the 2020 walker: one group per clip, datasets
    (dim, N) under `walkers/walker_0`. Written to a temporary name, then renamed."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for clip, feats in clips.items():
            g = f.create_group(clip)
            n = len(feats["position"])
            g.attrs["dt"] = CONTROL_TIMESTEP
            g.attrs["num_steps"] = n
            for k, v in (attrs or {}).get(clip, {}).items():
                g.attrs[k] = v
            w = g.create_group("walkers/walker_0")
            w.create_group("scaling")
            w.create_group("markers")
            g.create_group("props")
            for key, value in feats.items():
                w.create_dataset(key, data=np.asarray(value, dtype=np.float64).T)


def write_splits(directory: str | os.PathLike, train: list[str], val: list[str]) -> None:
    """MoCapAct's `clip_splits/` files: one clip id per line."""
    for name, clips in (("train_clips.txt", train), ("val_clips.txt", val)):
        write_text(Path(directory) / name, "\n".join(clips) + "\n")


def draw_catalogue(cfg) -> tuple[list[Behaviour], list[Behaviour]]:
    """The training and validation behaviours of a `DataConfig`: per family its `per_family` counts,
    each with its own duration drawn from `duration`."""
    rng = np.random.default_rng(cfg.seed)
    train, val = [], []
    for family in cfg.families:
        n_train, n_val = cfg.per_family(family)
        for i in range(n_train + n_val):
            duration = float(np.round(rng.uniform(*cfg.duration), 2))
            (train if i < n_train else val).append(sample_behaviour(family, i, cfg.seed, duration))
    return train, val
