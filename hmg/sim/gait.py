"""Footstep plans for quasi-static stepping: from a list of footholds to per-frame targets.

A step moves one foot to a new foothold while the other carries the body: first the centre of mass
shifts over the stance foot in double support, then the swing foot lifts, travels flat and lands.
After the last step the centre of mass returns between the feet. The plan gives, per 0.03 s frame,
both footprints (the swing foot's height included), the centre-of-mass target, the share of the
weight on the left foot (what the expert linearises about) and the heading the pelvis should face.
Footholds are absolute (x, y, yaw) in the standing frame, so a turn is a sequence of rotated
footholds and a walk one of advanced ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.sim.balance import Footprint, other_foot

COM_AHEAD = -0.04  # m: over a flat stance foot the pressure centre lies 4 cm behind the sole points' mean
COM_INWARD = 0.02  # m: of 32 noisy marches 24 (0.015), 27 (0.0175), 28 (0.02), 25 (0.025) survive


@dataclass(frozen=True)
class Timing:
    """Phase lengths (seconds) and the swing foot's lift (metres)."""

    start: float = 1.0  # standing before the first weight shift
    shift: float = 2.0  # centre of mass from one support to the next (1.0 and 1.5 fell sooner)
    swing: float = 0.8  # foot off the floor: lift, carry, lower
    lift: float = 0.03
    settle: float = 1.0  # standing after the last step

    def seconds(self, steps: tuple) -> float:
        """How long a plan of `steps` lasts (a foot that steps twice in a row puts its weight
        down in between: one more shift)."""
        shifts = len(steps) + 1 + _repeats(steps)
        return self.start + len(steps) * self.swing + shifts * self.shift + self.settle


def _repeats(steps) -> int:
    return sum(a[0] == b[0] for a, b in zip(steps[:-1], steps[1:]))


@dataclass
class Plan:
    """Per-frame targets, N frames."""

    feet: dict[str, np.ndarray]  # side -> (N, 4): sole centre x, y, yaw, sole height
    com: np.ndarray  # (N, 2)
    left_load: np.ndarray  # (N,): share of the weight on the left foot
    heading: np.ndarray  # (N,): pelvis yaw relative to the standing pose

    def footprints(self, k: int) -> dict[str, Footprint]:
        return {s: Footprint(*map(float, self.feet[s][k])) for s in "lr"}


def _smooth(s: np.ndarray) -> np.ndarray:
    """0 → 1 with zero slope at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _lift_profile(s: np.ndarray) -> np.ndarray:
    """Swing-foot height over the swing (0..1): up in the first 30 %, held, down in the last 30 %."""
    return _smooth(s / 0.3) * _smooth((1.0 - s) / 0.3)


def _stance_target(fp: np.ndarray, side: str) -> np.ndarray:
    """Where the CoM goes over a stance foot: its flat-foot pressure centre, moved toward the other
    foot by COM_INWARD (falls in single support go outward, over the sole's outer edge)."""
    inward = -1.0 if side == "l" else 1.0
    heading = np.array([np.cos(fp[2]), np.sin(fp[2])])
    return fp[:2] + COM_AHEAD * heading + inward * COM_INWARD * np.array([-heading[1], heading[0]])


def _load(com: np.ndarray, left: np.ndarray, right: np.ndarray) -> float:
    """Share on the left foot: where the CoM lies between the two stance targets."""
    a, b = _stance_target(right, "r"), _stance_target(left, "l")
    axis = b - a
    return float(np.clip((com - a) @ axis / (axis @ axis), 0.0, 1.0))


def plan(
    stand: dict[str, Footprint], steps: tuple[tuple[str, float, float, float], ...], timing: Timing, n_frames: int
) -> Plan:
    """Per-frame targets for `steps` = ((side, x, y, yaw), ...) from the standing footprints."""
    if not steps:
        raise ValueError("a footstep plan needs at least one step")
    if timing.seconds(steps) > (n_frames - 0.5) * CONTROL_TIMESTEP:
        raise ValueError(
            f"{len(steps)} steps need {timing.seconds(steps):.2f} s, the clip has "
            f"{(n_frames - 1) * CONTROL_TIMESTEP:.2f} s"
        )
    t = np.arange(n_frames) * CONTROL_TIMESTEP
    pose = {s: np.array([stand[s].x, stand[s].y, stand[s].yaw, 0.0]) for s in "lr"}
    yaw0 = 0.5 * (stand["l"].yaw + stand["r"].yaw)
    feet = {s: np.tile(pose[s], (n_frames, 1)) for s in "lr"}
    centre = 0.5 * (pose["l"][:2] + pose["r"][:2])
    com = np.tile(centre, (n_frames, 1))
    # Segments of (start time, end time, from CoM, to CoM), and swings of (start, end, side, from, to).
    shifts, swings = [], []
    now, at = timing.start, centre
    for i, (side, x, y, yaw) in enumerate(steps):
        stance = other_foot(side)
        if i and steps[i - 1][0] == side:  # the same foot again: put weight on it in between
            mid = 0.5 * (pose["l"][:2] + pose["r"][:2])
            shifts.append((now, now + timing.shift, at, mid))
            now, at = now + timing.shift, mid
        shifts.append((now, now + timing.shift, at, _stance_target(pose[stance], stance)))
        now += timing.shift
        target = np.array([x, y, yaw, 0.0])
        swings.append((now, now + timing.swing, side, pose[side].copy(), target))
        pose[side] = target
        at = _stance_target(pose[stance], stance)
        now += timing.swing
    shifts.append((now, now + timing.shift, at, 0.5 * (pose["l"][:2] + pose["r"][:2])))
    for t0, t1, a, b in shifts:
        inside = t >= t0
        s = _smooth((t[inside] - t0) / (t1 - t0))[:, None]
        com[inside] = a + s * (b - a)
    for t0, t1, side, a, b in swings:
        inside = t >= t0
        s = (t[inside] - t0) / (t1 - t0)
        # The foot travels while it is up (20-80 % of the swing) and comes straight down.
        feet[side][inside, :3] = a[:3] + _smooth((s - 0.2) / 0.6)[:, None] * (b[:3] - a[:3])
        during = inside & (t < t1)
        feet[side][during, 3] = timing.lift * _lift_profile((t[during] - t0) / (t1 - t0))
    left_load = np.array([_load(com[k], feet["l"][k], feet["r"][k]) for k in range(n_frames)])
    for t0, t1, side, _, _ in swings:  # in the air, the stance foot carries everything
        left_load[(t >= t0) & (t < t1)] = 0.0 if side == "l" else 1.0
    heading = 0.5 * (feet["l"][:, 2] + feet["r"][:, 2]) - yaw0
    return Plan(feet, com, left_load, heading)
