"""How far a small difference travels: the expert's rollout from a clip's first reference state, beside the same
rollout from a state whose first joint angle is nudged (by one unit in the last place, or by 1e-6 rad, the size
of the differences that another BLAS kernel leaves in an IK reference), with the same execution noise.
The time at which the two first differ by 1e-9, 1e-6, 1e-3 and 0.1 rad, and whether and when each falls, say
whether two machines that round one operation differently end with other rollouts."""

from __future__ import annotations

import mujoco
import numpy as np
import pandas as pd

from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.paths import RunPaths, expert_reference
from hmg.seeding import stream
from hmg.sim import tracking
from hmg.sim.balance import Statics
from hmg.sim.expert import build_standing, fallen
from hmg.sim.humanoid import Humanoid

THRESHOLDS = (1e-9, 1e-6, 1e-3, 1e-1)  # rad, the largest joint-angle difference
NUDGES = ("1 ULP", 1e-6)


def divergence(h: Humanoid, tracked, seconds: float, noise: float, seed: int, nudge: str | float = "1 ULP") -> dict:
    """The two rollouts of `tracked` (the second with its first hinge joint nudged) in lock-step."""
    ex, n = tracked.expert, int(round(seconds / CONTROL_TIMESTEP))
    pair = [h.new_data(), h.new_data()]
    for d in pair:
        ex.reset(d, 0)
    joint = 7  # the first hinge joint after the free root's 7 coordinates
    q = pair[1].qpos[joint]
    pair[1].qpos[joint] = np.nextafter(q, np.inf) if nudge == "1 ULP" else q + nudge
    mujoco.mj_forward(h.model, pair[1])
    rng = stream(seed, tracked.behaviour.name, 99)
    first = dict.fromkeys(THRESHOLDS, np.nan)
    fell = [np.nan, np.nan]
    for t in range(n):
        kick = noise * rng.standard_normal(h.model.nu)
        for i, d in enumerate(pair):
            if np.isnan(fell[i]):
                h.step(d, np.clip(ex.label(d, t) + kick, -1.0, 1.0))
                if fallen(h, d):
                    fell[i] = (t + 1) * CONTROL_TIMESTEP
        gap = float(np.abs(pair[0].qpos[7:] - pair[1].qpos[7:]).max())
        for x in THRESHOLDS:
            if np.isnan(first[x]) and gap > x:
                first[x] = (t + 1) * CONTROL_TIMESTEP
        if not np.isnan(fell).any():
            break
    row = {"clip": tracked.behaviour.name, "family": tracked.behaviour.family, "noise": noise, "nudge": str(nudge)}
    row |= {f"> {x:g} rad (s)": first[x] for x in THRESHOLDS}
    return row | {"clean falls (s)": fell[0], "nudged falls (s)": fell[1]}


def divergence_table(paths: RunPaths, clips: list[str], seconds: float, noises: tuple[float, ...], seed: int):
    """One row per clip and noise level, from the expert references of a collected scale."""
    h = Humanoid()
    statics = Statics(h)
    standing = build_standing(h, cache_dir=paths.clips)
    rows = []
    for clip in clips:
        path = expert_reference(paths.clips, clip)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no expert reference of {clip}, expected a collected scale (make data)")
        tracked = tracking.load(h, statics, standing, path)
        rows += [divergence(h, tracked, seconds, noise, seed, nudge) for noise in noises for nudge in NUDGES]
    return pd.DataFrame(rows)
