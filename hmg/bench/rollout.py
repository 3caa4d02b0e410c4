"""Batched motion completion against raw physics and against one episode at a time in dm_control's
composer environment with batch-1 GPT forwards (MoCapAct's way)."""

from __future__ import annotations

import time

import mujoco
import numpy as np

from hmg.config import RolloutConfig
from hmg.evaluate import rollout
from hmg.mocapact.layout import CONTEXT, GPT_OBSERVABLES
from hmg.sim.humanoid import SUBSTEPS


def bench_rollout(checkpoint, clips_dir, clips: dict[str, int], steps: int = 200, batch: int = 16) -> dict:
    """Batched motion completion (one process) against raw mj_step x 6 on the same model, and against
    MoCapAct's way: one episode at a time in dm_control's composer environment, batch-1 GPT forwards."""
    cfg = RolloutConfig(
        episodes_per_clip=max(1, -(-batch // len(clips))),
        max_steps=steps,
        batch_size=batch,
        start="clip_start",
        workers=1,
    )
    policy = rollout.start_worker(str(clips_dir), str(checkpoint), False)
    episodes = rollout.plan_episodes(clips, cfg)[:batch]
    rollout.run_batch((episodes[:2], cfg, 0))  # warm the reference cache
    t0 = time.perf_counter()
    records = rollout.run_batch((episodes, cfg, 0))
    batched = sum(r["length"] for r in records) / (time.perf_counter() - t0)

    tracked = rollout.tracked_clip(episodes[0].clip)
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
            obs = (
                h.gpt_observation(env.physics.data.ptr)
                if timestep is None
                else np.concatenate([np.ravel(timestep.observation[key]) for key in keys]).astype(np.float32)
            )
            context = (context + [obs])[-CONTEXT:]
            action = policy.act(np.array(context, dtype=np.float32)[None])[0]
            timestep = env.step(action)
            n_env += 1
    composer = n_env / (time.perf_counter() - t0)
    return {
        "batched_control_steps_per_s": round(batched, 1),
        "raw_mj_step_x6_per_s": round(raw, 1),
        "share_of_raw_physics": round(batched / raw, 3),
        "composer_one_episode_per_s": round(composer, 1),
        "speedup_vs_composer": round(batched / composer, 2),
        "batch": batch,
        "parameters": policy.model.n_params(),
    }
