"""`make bench`: collection speed against raw physics, and window reading from the cache against HDF5.

    python -m hmg.bench [--data DIR] [--seconds S]

Collection: control steps per second on one core for the full collection step (expert label, noisy
action, 6 physics steps, the stored observation row, the tracking error), against raw `mj_step` on
the same model from the same state, measured in the same run. Target: >= 50 % of the raw rate.
Stepping expert: CPU seconds to build a side step's expert, and one gain knot's Riccati solve by
doubling against scipy's QZ on the same maps. Target: <= 60 s per behaviour.
Reading: see `hmg.bench_data`. Target: >= 20 x.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from hmg import clips as C
from hmg.balance import Statics
from hmg.collect import run_episode, track
from hmg.expert import LQRConfig, build_standing, knot_support, linearise, shipped_stepping_expert, solve_riccati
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


def bench_stepping_expert(family: str = "side_step", knots: int = 8) -> dict:
    """CPU seconds to build one stepping behaviour's expert (`collect.track`), and the Riccati solve
    on `knots` of its gain knots by doubling and by QZ."""
    from scipy.linalg import solve_discrete_are  # noqa: PLC0415

    h = Humanoid()
    statics = Statics(h)
    standing = build_standing(h)
    behaviour = C.sample_behaviour(family, 0, seed=0, duration=10.0)
    t0 = time.process_time()
    reference = track(h, statics, standing, behaviour).expert.ref
    build_s = time.process_time() - t0
    stepping, left_load = shipped_stepping_expert(family), C.step_plan(standing, behaviour).left_load
    solve = {"doubling": solve_riccati, "qz": lambda a, b, q, r, s: solve_discrete_are(a, b, q, r, s=s)}
    seconds = dict.fromkeys(solve, 0.0)
    g = np.sqrt(LQRConfig().discount)
    for k in reference.knots[::max(1, len(reference.knots) // knots)][:knots]:
        load, floating = knot_support(float(left_load[k]), stepping)
        A, B, Q, R, N = linearise(h, statics, reference.qpos[k], reference.act[k], LQRConfig(), load=load,
                                  ctrl=reference.ctrl[k], floating=floating, stepping=stepping)
        for name, f in solve.items():
            t0 = time.process_time()
            f(g * A, g * B, Q, R, N)
            seconds[name] += time.process_time() - t0
    return {"behaviour": behaviour.name, "frames": behaviour.n_frames, "gain_knots": len(reference.knots),
            "build_cpu_s": round(build_s, 2), "riccati_doubling_ms": round(1000 * seconds["doubling"] / knots, 1),
            "riccati_qz_ms": round(1000 * seconds["qz"] / knots, 1)}


def bench_rollout(checkpoint, clips_dir, clips: dict[str, int], steps: int = 200, batch: int = 16) -> dict:
    """Batched motion completion (one process) against raw mj_step x 6 on the same model, and against
    MoCapAct's way: one episode at a time in dm_control's composer environment, batch-1 GPT forwards."""
    from hmg import rollout as R  # noqa: PLC0415
    from hmg.layout import CONTEXT, GPT_OBSERVABLES  # noqa: PLC0415

    cfg = R.RolloutConfig(episodes_per_clip=max(1, -(-batch // len(clips))), max_steps=steps, batch_size=batch,
                          start="clip_start", workers=1)
    policy = R.start_worker(str(clips_dir), str(checkpoint), False)
    episodes = R.plan_episodes(clips, cfg)[:batch]
    R.run_batch((episodes[:2], cfg, 0))  # warm the reference cache
    t0 = time.perf_counter()
    records = R.run_batch((episodes, cfg, 0))
    batched = sum(r["length"] for r in records) / (time.perf_counter() - t0)

    tracked = R.tracked_clip(episodes[0].clip)
    h = tracked.expert.h
    data = h.new_data()
    n_raw, t0 = 0, time.perf_counter()
    while n_raw < 2000:
        tracked.expert.reset(data, 0)
        for k in range(steps):
            data.ctrl[:] = tracked.expert.ref.ctrl[min(k, len(tracked.expert.ref.ctrl) - 1)]
            mujoco.mj_step(h.model, data, SUBSTEPS)
        n_raw += steps
    raw = n_raw / (time.perf_counter() - t0)

    env = h.env
    keys = ["walker/" + n for n, _ in GPT_OBSERVABLES]
    n_env, t0 = 0, time.perf_counter()
    while n_env < 1000:
        env.reset()
        with env.physics.reset_context():
            tracked.expert.reset(env.physics.data.ptr, 0)
        context = []
        timestep = None
        for k in range(steps):
            obs = h.gpt_observation(env.physics.data.ptr) if timestep is None else \
                np.concatenate([np.ravel(timestep.observation[key]) for key in keys]).astype(np.float32)
            context = (context + [obs])[-CONTEXT:]
            action = policy.act(np.array(context, dtype=np.float32)[None])[0]
            timestep = env.step(action)
            n_env += 1
    composer = n_env / (time.perf_counter() - t0)
    return {"batched_control_steps_per_s": round(batched, 1), "raw_mj_step_x6_per_s": round(raw, 1),
            "share_of_raw_physics": round(batched / raw, 3), "composer_one_episode_per_s": round(composer, 1),
            "speedup_vs_composer": round(batched / composer, 2), "batch": batch,
            "parameters": policy.model.n_params()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="a MoCapAct-layout directory (default: runs/smoke/data/large)")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--policy", default=None, help="a run directory with an action head, for the rollout benchmark")
    args = p.parse_args(argv)
    from hmg.bench_data import bench_reading  # noqa: PLC0415
    from hmg.data import clip_frames  # noqa: PLC0415

    result = {"collection": bench_collection(args.seconds), "stepping_expert": bench_stepping_expert()}
    data = Path(args.data) if args.data else RunPaths.for_scale("smoke").dataset("large")
    result["reading"] = bench_reading(data)
    if args.policy:
        result["rollout"] = bench_rollout(args.policy, data.parent.parent / "clips", clip_frames(data))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
