"""Motion completion in MuJoCo: a one-second expert prompt, then the policy alone, until it falls or 15 s.

    python -m hmg.rollout --scale default --model runs/default/models/finetune-small-s0 --name HMG

MoCapAct's protocol (reference/mocapact.md §4): a start frame drawn in the clip (or the clip start), 32
prompt steps driven by the expert's clean action, then the policy. The policy's context is the last 32
observations (a FIFO, as MoCapAct's GPTPolicy; fewer for a model with a shorter block), its action the
predicted mean clipped to [-1, 1]. Two perturbations stress the policy after the prompt (both off in
the paper's protocol): Gaussian execution noise on every action, and a horizontal push on the pelvis
during the first policy step, its direction drawn per episode. The
reference advances one frame per step and freezes at its last usable frame; an episode ends when a
non-foot body touches the floor *and* the tracking error against the reference exceeds 0.3, or at 500
steps (15 s) counted with the prompt. Episodes step in lock-step with one batched GPT forward per
control step; batches are spread over processes. Episode i of a clip draws its start frame from
(seed, clip, i), so results do not depend on the number of processes.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from hmg.layout import CONTEXT, CONTROL_TIMESTEP

TERMINATION_ERROR = 0.3
REF_LOOKAHEAD = 5  # MoCapAct freezes the reference 5 frames before the clip end


@dataclass(frozen=True)
class RolloutConfig:
    episodes_per_clip: int = 4
    prompt_steps: int = CONTEXT
    max_steps: int = 500
    """Episode cap in control steps, prompt included (500 = 15 s)."""
    start: str = "random"
    """random (a frame drawn in the clip, MoCapAct's --noalways_init_at_clip_start) or clip_start."""
    dropout: bool = False
    """Dropout on at evaluation (MoCapAct's --nodeterministic)."""
    batch_size: int = 16
    """Episodes stepped in lock-step by one process."""
    noise: float = 0.0
    """Std of the Gaussian noise added to every executed action after the prompt (then clipped)."""
    push: float = 0.0
    """Impulse in N·s on the pelvis, horizontal, spread over the first policy step."""
    seed: int = 0
    workers: int = 2

    def __post_init__(self):
        if self.start not in ("random", "clip_start"):
            raise ValueError(f"start {self.start!r}: expected random or clip_start")
        if not 0 < self.prompt_steps < self.max_steps:
            raise ValueError(f"expected 0 < prompt_steps ({self.prompt_steps}) < max_steps ({self.max_steps})")
        if self.noise < 0 or self.push < 0:
            raise ValueError(f"noise ({self.noise}) and push ({self.push}) must be >= 0")


@dataclass(frozen=True, eq=False)
class Episode:
    clip: str
    index: int
    start: int
    replay: "Replay | None" = None
    """A recorded start-rollout whose actions drive the prompt (else the expert drives it)."""


@dataclass(frozen=True, eq=False)
class Replay:
    """The prompt of MoCapAct data without its clip experts (reference/mocapact.md §4.4): the state of
    a start-rollout's first observation row, then its recorded executed actions, open-loop. Only
    approximate: the state is rebuilt from float32 observations, and MuJoCo versions differ."""
    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    actions: np.ndarray  # (prompt steps, 56)


STATE_OBSERVABLES = ("position", "orientation", "joints_pos", "joints_vel", "sensors_velocimeter",
                     "sensors_gyro", "actuator_activation")


def replay_prompt(path: str | os.PathLike, snippet: str, episode: int, steps: int = CONTEXT) -> Replay:
    """The first `steps` recorded actions of an episode and the physics state of its first row, from
    the observables that determine it (root position and orientation, root velocities from the
    velocimeter and gyro at the root's origin, joint angles and velocities, actuator activations)."""
    import h5py  # noqa: PLC0415
    import mujoco  # noqa: PLC0415

    with h5py.File(path, "r") as f:
        names = f["observable_indices/walker"]
        missing = [n for n in STATE_OBSERVABLES if n not in names]
        if missing:
            raise ValueError(f"{path}: a replayed prompt needs observables {missing} (not stored)")
        row = f[f"{snippet}/{episode}/observations/proprioceptive"][0]
        actions = f[f"{snippet}/{episode}/actions"][:steps].astype(np.float64)
        o = {n: row[names[n][()]].astype(np.float64) for n in STATE_OBSERVABLES}
    if len(actions) < steps:
        raise ValueError(f"{path}: {snippet}/{episode} has {len(actions)} actions, fewer than the {steps} prompt steps")
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, o["orientation"])
    rotation = o["orientation"].reshape(3, 3)
    qpos = np.r_[o["position"], quat, o["joints_pos"]]
    qvel = np.r_[rotation @ o["sensors_velocimeter"], o["sensors_gyro"], o["joints_vel"]]
    return Replay(qpos, qvel, o["actuator_activation"], actions)


def plan_episodes(clips: dict[str, int], cfg: RolloutConfig) -> list[Episode]:
    """`clips` maps clip id -> frame count. Start frames as MoCapAct's RSI: uniform in
    [0, N - 1 - 5 - 31), so that a prompt and some policy steps fit before the reference ends."""
    out = []
    for clip, n_frames in clips.items():
        last_start = max(n_frames - 1 - REF_LOOKAHEAD - (CONTEXT - 1), 1)
        for i in range(cfg.episodes_per_clip):
            rng = np.random.default_rng([cfg.seed, zlib.crc32(clip.encode()), i])
            start = 0 if cfg.start == "clip_start" else int(rng.integers(0, last_start))
            out.append(Episode(clip, i, start))
    return out


class Policy:
    """A GPT with an action head as a batched controller over FIFO contexts of raw observations."""

    def __init__(self, checkpoint: str | os.PathLike, dropout: bool = False):
        from hmg.train import model_from_checkpoint  # noqa: PLC0415

        self.model = model_from_checkpoint(checkpoint)
        if self.model.head_kind != "action":
            raise ValueError(f"{checkpoint}: the model has an {self.model.head_kind} head; a policy needs an "
                             "action head (a fine-tuned or from-scratch run, not a pretraining run)")
        self.model.train(dropout)
        self.context = self.model.config.block_size
        """Observations the model sees: the last `context` of the episode."""

    @torch.no_grad()
    def act(self, contexts: np.ndarray) -> np.ndarray:
        """Actions for (B, t, 206) contexts (t <= context): the prediction at the last step, clipped."""
        out = self.model.forward_last(torch.from_numpy(contexts))
        return np.clip(out.numpy().astype(np.float64), -1.0, 1.0)


_worker: dict = {}


def start_worker(clips_dir: str, checkpoint: str | None, dropout: bool) -> Policy | None:
    """Set this process up for `run_batch`: the humanoid, the standing gain cached in `clips_dir`, a
    cache of tracked references and the policy (None: the expert), which it returns. The pool's
    initializer; a caller that runs batches in its own process calls it once."""
    from hmg.balance import Statics  # noqa: PLC0415
    from hmg.expert import build_standing  # noqa: PLC0415
    from hmg.humanoid import Humanoid  # noqa: PLC0415

    torch.set_num_threads(1)
    h = Humanoid()
    _worker.update(h=h, statics=Statics(h), standing=build_standing(h, cache_dir=clips_dir),
                   clips_dir=Path(clips_dir), tracked={},
                   policy=Policy(checkpoint, dropout) if checkpoint else None)
    return _worker["policy"]


def tracked_clip(clip: str, required: bool = True):
    """This worker's tracked expert of `clip`, its reference loaded once (None if it has none and
    it is not `required`)."""
    from hmg import clips as C  # noqa: PLC0415
    from hmg.collect import track  # noqa: PLC0415
    from hmg.expert import Reference  # noqa: PLC0415

    cache = _worker["tracked"]
    if clip not in cache:
        path = _worker["clips_dir"] / f"{clip}.expert.npz"
        if not path.exists():
            if not required:
                return None
            raise FileNotFoundError(f"{path}: clip {clip!r} has no expert reference in {_worker['clips_dir']}")
        z = np.load(path)
        behaviour = C.Behaviour.from_json(str(z["behaviour"]))
        cache[clip] = track(_worker["h"], _worker["statics"], _worker["standing"], behaviour, Reference.load(z))
    return cache[clip]


def run_batch(job: tuple[list[Episode], RolloutConfig, int]) -> list[dict]:
    """Step a batch of episodes in lock-step; returns one record per episode."""
    episodes, cfg, batch_id = job
    h, policy = _worker["h"], _worker["policy"]
    if cfg.dropout:
        torch.manual_seed(cfg.seed * 7919 + batch_id)
    tracked = [tracked_clip(e.clip, required=e.replay is None or policy is None) for e in episodes]
    datas = [h.new_data() for _ in episodes]
    for e, t, d in zip(episodes, tracked, datas):
        if e.replay is None:
            t.expert.reset(d, e.start)
        else:
            qpos, qvel = np.zeros(h.model.nq), np.zeros(h.model.nv)
            qpos[:7], qpos[h.qpos_idx] = e.replay.qpos[:7], e.replay.qpos[7:]
            qvel[:6], qvel[h.dof_idx] = e.replay.qvel[:6], e.replay.qvel[6:]
            h.set_state(d, qpos, qvel, e.replay.act)
    n = len(episodes)
    # Perturbations draw from their own per-episode stream, so they do not depend on the batching.
    perturb = [np.random.default_rng([cfg.seed, zlib.crc32(e.clip.encode()), e.index, 1]) for e in episodes]
    pushes = [cfg.push / (CONTROL_TIMESTEP) * np.r_[np.cos(a), np.sin(a)]
              for a in (rng.uniform(0, 2 * np.pi) for rng in perturb)]
    obs = [[h.gpt_observation(d)] for d in datas]
    qpos = [[d.qpos.copy()] for d in datas]
    length = np.zeros(n, dtype=np.int64)
    fell = np.zeros(n, dtype=bool)
    active = np.ones(n, dtype=bool)
    for step in range(cfg.max_steps):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        if step < cfg.prompt_steps or policy is None:  # no policy: the expert continues (the Real row)
            actions = [episodes[i].replay.actions[step] if step < cfg.prompt_steps and episodes[i].replay
                       else tracked[i].expert.label(datas[i], episodes[i].start + step) for i in idx]
        else:
            contexts = np.stack([np.asarray(obs[i][-policy.context:], dtype=np.float32) for i in idx])
            actions = policy.act(contexts)
        for i, a in zip(idx, actions):
            d, t = datas[i], tracked[i]
            if step >= cfg.prompt_steps and cfg.noise:
                a = np.clip(a + cfg.noise * perturb[i].standard_normal(len(a)), -1.0, 1.0)
            pushed = step == cfg.prompt_steps and cfg.push > 0
            if pushed:
                d.xfrc_applied[h.root_body, :2] = pushes[i]
            h.step(d, a)
            if pushed:
                d.xfrc_applied[h.root_body] = 0.0
            obs[i].append(h.gpt_observation(d))
            qpos[i].append(d.qpos.copy())
            length[i] = step + 1
            if not h.non_foot_ground_contact(d):
                continue
            if t is None:  # no reference (real MoCapAct data without its mocap file): a fall ends it
                fell[i], active[i] = True, False
                continue
            frame = min(episodes[i].start + step + 1, len(t.ref_joints) - 1 - REF_LOOKAHEAD)
            if h.termination_error(d, t.ref_joints[frame], t.ref_bodies[frame]) > TERMINATION_ERROR:
                fell[i], active[i] = True, False
    records = []
    for i, (e, t) in enumerate(zip(episodes, tracked)):
        if t is None:
            reference = np.full((length[i] + 1, len(h.qpos_idx)), np.nan)
        else:
            frames = np.minimum(e.start + np.arange(length[i] + 1), len(t.ref_joints) - 1 - REF_LOOKAHEAD)
            reference = t.ref_joints[frames]
        records.append({"clip": e.clip, "family": t.behaviour.family if t else "", "episode": e.index,
                        "start": e.start, "prompt": "replay" if e.replay else "expert",
                        "length": int(length[i]), "fell": bool(fell[i]), "capped": bool(length[i] == cfg.max_steps),
                        "observations": np.array(obs[i], dtype=np.float32),
                        "qpos": np.array(qpos[i], dtype=np.float32),
                        "joints": np.array(qpos[i], dtype=np.float32)[:, h.qpos_idx],
                        "reference_joints": reference.astype(np.float32)})
    return records


def plan_replays(data_dir: str | os.PathLike, clips: list[str], cfg: RolloutConfig) -> list[Episode]:
    """Replayed prompts: per snippet, its first start-rollouts (at most episodes_per_clip)."""
    from hmg.data import describe  # noqa: PLC0415

    out = []
    for info in describe(data_dir, clips, check_episodes=False):
        for s in info.snippets:
            for i in range(min(s.n_start, cfg.episodes_per_clip)):
                if s.lengths[i] >= cfg.prompt_steps:
                    out.append(Episode(info.clip_id, len(out), s.start, replay_prompt(info.path, s.name, i, cfg.prompt_steps)))
    return out


def evaluate(checkpoint: str | os.PathLike | None, clips: dict[str, int], clips_dir: str | os.PathLike,
             cfg: RolloutConfig, progress: bool = True, episodes: list[Episode] | None = None,
             desc: str = "episodes") -> list[dict]:
    """Motion-completion records for every planned episode (checkpoint None: the expert itself).
    `episodes` overrides the plan (e.g. replayed prompts from `plan_replays`)."""
    if checkpoint is not None:
        Policy(checkpoint)  # fail here, with a clear message, not inside a worker
    if episodes is None:
        missing = [c for c in clips if not (Path(clips_dir) / f"{c}.expert.npz").exists()]
        if missing:
            raise FileNotFoundError(f"{clips_dir}: no expert reference for clips {missing}")
        episodes = plan_episodes(clips, cfg)
    # Batches of at most batch_size, as even as the workers allow (results do not depend on batching).
    size = max(1, min(cfg.batch_size, -(-len(episodes) // max(1, cfg.workers))))
    jobs = [(episodes[i:i + size], cfg, b) for b, i in enumerate(range(0, len(episodes), size))]
    init = (str(clips_dir), None if checkpoint is None else str(checkpoint), cfg.dropout)
    with mp.get_context("fork").Pool(max(1, cfg.workers), initializer=start_worker, initargs=init) as pool:
        batches = list(tqdm(pool.imap(run_batch, jobs), total=len(jobs), desc=desc, unit="batch",
                            disable=not progress))
    return [r for batch in batches for r in batch]


# -- records on disk ----------------------------------------------------------------------------------
RAGGED = ("observations", "qpos", "joints", "reference_joints")


def save_records(records: list[dict], path: str | os.PathLike, meta: dict, config: dict | None = None) -> Path:
    """One NPZ (ragged arrays concatenated, with offsets) plus a CSV summary beside it, atomically."""
    import pandas as pd  # noqa: PLC0415

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = np.array([len(r["joints"]) for r in records], dtype=np.int64)
    arrays = {k: np.concatenate([r[k] for r in records]) for k in RAGGED if k in records[0]}
    table = pd.DataFrame([{k: v for k, v in r.items() if k not in RAGGED} for r in records])
    for k, v in meta.items():
        table.insert(0, k, v)
    table["seconds"] = table["length"] * CONTROL_TIMESTEP
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")  # per process: make -j may write the same record
    np.savez(tmp, offsets=np.r_[0, np.cumsum(rows)], meta=json.dumps({**meta, "config": config}),
             table=table.to_json(), **arrays)
    os.replace(tmp, path)
    csv = path.with_suffix(".csv")
    tmp_csv = csv.with_name(f"{csv.name}.{os.getpid()}.tmp")
    table.to_csv(tmp_csv, index=False)
    os.replace(tmp_csv, csv)
    return path


def load_meta(path: str | os.PathLike) -> dict:
    with np.load(path) as z:
        return json.loads(str(z["meta"]))


def load_records(path: str | os.PathLike) -> tuple[list[dict], dict]:
    import pandas as pd  # noqa: PLC0415
    from io import StringIO  # noqa: PLC0415

    with np.load(path) as z:
        offsets, meta = z["offsets"], json.loads(str(z["meta"]))
        table = pd.read_json(StringIO(str(z["table"])))
        arrays = {k: z[k] for k in RAGGED if k in z}
    records = []
    for i, row in enumerate(table.to_dict("records")):
        a, b = offsets[i], offsets[i + 1]
        records.append({**row, **{k: v[a:b] for k, v in arrays.items()}})
    return records, meta


def main(argv: list[str] | None = None) -> int:
    from hmg.config import build_config, load_params  # noqa: PLC0415
    from hmg.data import clip_frames, read_split  # noqa: PLC0415
    from hmg.paths import RunPaths  # noqa: PLC0415

    p = argparse.ArgumentParser(prog="python -m hmg.rollout", description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="smoke")
    p.add_argument("--runs", default=None)
    p.add_argument("--model", default=None, help="a run directory or checkpoint with an action head; "
                                                  "omitted: the expert continues after the prompt (Real)")
    p.add_argument("--name", default=None, help="model name in the records (default: the run directory)")
    p.add_argument("--split", default="val", choices=("train", "val"))
    p.add_argument("--out", default=None)
    p.add_argument("--quiet", action="store_true")
    for field in ("episodes_per_clip", "max_steps", "batch_size", "seed", "workers"):
        p.add_argument(f"--{field.replace('_', '-')}", dest=field, type=int, default=None)
    for field in ("noise", "push"):
        p.add_argument(f"--{field}", type=float, default=None)
    p.add_argument("--start", default=None, choices=("random", "clip_start"))
    p.add_argument("--prompt", default="expert", choices=("expert", "replay"),
                   help="expert: the clip's expert drives the prompt; replay: a start-rollout's recorded "
                        "actions from its first state (for MoCapAct data, whose experts are not here)")
    p.add_argument("--dropout", action="store_true", default=None)
    args = p.parse_args(argv)
    try:
        params = load_params(args.scale)
        cli = {k: v for k, v in vars(args).items() if k in RolloutConfig.__dataclass_fields__ and v is not None}
        cfg = build_config(RolloutConfig, {**params.rollout, **cli}, f"{params.path} rollout")
        paths = RunPaths.for_scale(params.scale, args.runs)
        data_dir = paths.dataset("large")
        names = read_split(data_dir, args.split)
        lengths = clip_frames(data_dir, names)
        name = args.name or (Path(args.model).name if args.model else "expert")
        replays = plan_replays(data_dir, names, cfg) if args.prompt == "replay" else None
        records = evaluate(args.model, lengths, paths.clips, cfg, progress=not args.quiet, episodes=replays)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else paths.evaluation / f"{name}-s{cfg.seed}-{args.split}.npz"
    save_records(records, out, {"model": name, "split": args.split, "seed": cfg.seed}, config=asdict(cfg))
    lengths_s = np.array([r["length"] for r in records]) * CONTROL_TIMESTEP
    print(json.dumps({"out": str(out), "episodes": len(records), "mean_length_s": float(lengths_s.mean()),
                      "fell": int(sum(r["fell"] for r in records))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
