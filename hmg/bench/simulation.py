"""Simulation benchmarks: collection speed against raw physics, and the stepping expert's build.

Collection: control steps per second on one core for the full collection step (expert label, noisy
action, 6 physics steps, the stored observation row, the tracking error), against raw `mj_step` on
the same model from the same state, measured in the same run. Target: >= 50 % of the raw rate.
Stepping expert: CPU seconds to build a side step's expert, and one gain knot's Riccati solve by
doubling against scipy's QZ on the same maps. Target: <= 60 s per behaviour.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np
from scipy.linalg import solve_discrete_are

from hmg.sim import clips
from hmg.sim.balance import Statics
from hmg.sim.expert import LQRConfig, build_standing, knot_support, linearise, shipped_stepping_expert, solve_riccati
from hmg.sim.humanoid import SUBSTEPS, Humanoid
from hmg.sim.tracking import run_episode, track


def bench_collection(seconds: float = 10.0) -> dict:
    h = Humanoid()
    statics = Statics(h)
    standing = build_standing(h)
    tracked = track(h, statics, standing, clips.sample_behaviour("wave", 0, seed=0, duration=10.0))
    n = tracked.behaviour.n_frames - 1
    data = h.new_data()

    def collection_rate():
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            ep = run_episode(h, tracked, 0, n, 0.1, np.random.default_rng(steps), data)
            steps += len(ep["actions"])
        return steps / (time.perf_counter() - t0)

    def raw_rate():
        steps, t0 = 0, time.perf_counter()
        ctrl = tracked.expert.ref.ctrl
        while time.perf_counter() - t0 < seconds:
            tracked.expert.reset(data, 0)
            for k in range(n):
                data.ctrl[:] = ctrl[k]
                mujoco.mj_step(h.model, data, SUBSTEPS)
            steps += n
        return steps / (time.perf_counter() - t0)

    collect_sps, raw_sps = collection_rate(), raw_rate()
    return {
        "collection_control_steps_per_s": round(collect_sps, 1),
        "raw_mj_step_control_steps_per_s": round(raw_sps, 1),
        "raw_physics_steps_per_s": round(raw_sps * SUBSTEPS, 1),
        "collection_share_of_raw": round(collect_sps / raw_sps, 3),
    }


def bench_stepping_expert(family: str = "side_step", knots: int = 8) -> dict:
    """CPU seconds to build one stepping behaviour's expert (`collect.track`), and the Riccati solve
    on `knots` of its gain knots by doubling and by QZ."""
    h = Humanoid()
    statics = Statics(h)
    standing = build_standing(h)
    behaviour = clips.sample_behaviour(family, 0, seed=0, duration=10.0)
    t0 = time.process_time()
    reference = track(h, statics, standing, behaviour).expert.ref
    build_s = time.process_time() - t0
    stepping, left_load = shipped_stepping_expert(family), clips.step_plan(standing, behaviour).left_load
    solve = {"doubling": solve_riccati, "qz": lambda a, b, q, r, s: solve_discrete_are(a, b, q, r, s=s)}
    seconds = dict.fromkeys(solve, 0.0)
    g = np.sqrt(LQRConfig().discount)
    for k in reference.knots[:: max(1, len(reference.knots) // knots)][:knots]:
        load, floating = knot_support(float(left_load[k]), stepping)
        A, B, Q, R, N = linearise(
            h,
            statics,
            reference.qpos[k],
            reference.act[k],
            LQRConfig(),
            load=load,
            ctrl=reference.ctrl[k],
            floating=floating,
            stepping=stepping,
        )
        for name, f in solve.items():
            t0 = time.process_time()
            f(g * A, g * B, Q, R, N)
            seconds[name] += time.process_time() - t0
    return {
        "behaviour": behaviour.name,
        "frames": behaviour.n_frames,
        "gain_knots": len(reference.knots),
        "build_cpu_s": round(build_s, 2),
        "riccati_doubling_ms": round(1000 * seconds["doubling"] / knots, 1),
        "riccati_qz_ms": round(1000 * seconds["qz"] / knots, 1),
    }
