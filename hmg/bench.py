"""`make bench`: collection speed against raw physics, and window reading from the cache against HDF5.

    python -m hmg.bench [--data DIR] [--seconds S]

Collection: control steps per second on one core for the full collection step (expert label, noisy
action, 6 physics steps, the stored observation row, the tracking error), against raw `mj_step` on
the same model from the same state, measured in the same run. Target: >= 50 % of the raw rate.
Reading: see `hmg.bench_data`. Target: >= 20 x.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import mujoco
import numpy as np

from hmg import clips as C
from hmg.balance import Statics
from hmg.collect import run_episode, track
from hmg.expert import build_standing
from hmg.humanoid import SUBSTEPS, Humanoid
from hmg.paths import RunPaths


def bench_collection(seconds: float = 10.0) -> dict:
    h = Humanoid()
    statics = Statics(h)
    standing = build_standing(h)
    tracked = track(h, statics, standing, C.sample_behaviour("wave", 0, seed=0, duration=10.0))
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
    return {"collection_control_steps_per_s": round(collect_sps, 1),
            "raw_mj_step_control_steps_per_s": round(raw_sps, 1),
            "raw_physics_steps_per_s": round(raw_sps * SUBSTEPS, 1),
            "collection_share_of_raw": round(collect_sps / raw_sps, 3)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="a MoCapAct-layout directory (default: runs/smoke/data/large)")
    p.add_argument("--seconds", type=float, default=10.0)
    args = p.parse_args(argv)
    from hmg.bench_data import bench_reading  # noqa: PLC0415

    result = {"collection": bench_collection(args.seconds)}
    data = args.data or RunPaths.for_scale("smoke").dataset("large")
    result["reading"] = bench_reading(data)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
