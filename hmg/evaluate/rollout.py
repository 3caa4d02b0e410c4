"""Motion completion in MuJoCo: a one-second expert prompt, then the policy alone, until it falls or 15 s.

    python -m hmg evaluate --scale default --model runs/default/models/finetune-small-s0 --name HMG

MoCapAct's protocol (docs/protocols.md): a start frame drawn in the clip (or the clip start), 32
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

import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import mujoco
import numpy as np
import torch
from tqdm.auto import tqdm

from hmg.config import DataConfig, RolloutConfig
from hmg.evaluate.experts import ClipExpert, find_expert, load_expert
from hmg.learn.checkpoint import model_from_checkpoint
from hmg.mocapact import observations as obs_sets
from hmg.mocapact.dataset import describe
from hmg.mocapact.h5 import DataError
from hmg.mocapact.layout import CONTEXT, CONTROL_TIMESTEP, REF_LOOKAHEAD, TERMINATION_ERROR
from hmg.paths import expert_reference, project_path
from hmg.processes import die_with_parent
from hmg.seeding import stream
from hmg.sim import tracking
from hmg.sim.balance import Statics
from hmg.sim.expert import build_standing
from hmg.sim.humanoid import STATE_OBSERVABLES, Humanoid, state_from_observables


@dataclass(frozen=True, eq=False)
class Episode:
    clip: str
    index: int
    start: int
    replay: "Replay | None" = None
    """A recorded start-rollout whose actions drive the prompt (else the expert drives it)."""
    clip_expert: str | None = None
    """A MoCapAct clip expert's directory: it drives the prompt from the mocap file's state at `start`."""


@dataclass(frozen=True, eq=False)
class Replay:
    """The prompt of MoCapAct data without its clip experts (docs/protocols.md): the state of
    a start-rollout's first observation row, then its recorded executed actions, open-loop. Only
    approximate: the state is rebuilt from float32 observations, and MuJoCo versions differ."""

    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    actions: np.ndarray  # (prompt steps, 56)


MOCAP_FEATURES = (
    "position",
    "quaternion",
    "joints",
    "velocity",
    "angular_velocity",
    "joints_velocity",
    "body_positions",
)


@dataclass(frozen=True, eq=False)
class MocapReference:
    """A clip's reference read from a dm_control mocap file (the CMU 2020 file, or a stand-in's
    mocap.h5): what termination compares with, in the tracked experts' terms (no expert, no behaviour)."""

    ref_joints: np.ndarray  # (N, 56), observable joint order
    ref_bodies: np.ndarray  # (N, 31, 3)
    qpos: np.ndarray  # (N, 7 + 56): the free joint, then the observable joints
    qvel: np.ndarray  # (N, 6 + 56)
    behaviour: None = None


def mocap_reference(h: Humanoid, path: str | os.PathLike, clip: str) -> MocapReference:
    """The frames of `clip` in a dm_control mocap file: joint angles (stored in the mocap joint order)
    and the 31 tracking bodies' positions, as dm_control's tracking task compares them."""
    with h5py.File(path, "r") as f:
        key = f"{clip}/walkers/walker_0"
        if key not in f:
            raise DataError(f"{path}: key '{key}' is missing, expected the clip's mocap trajectory")
        w = {k: f[f"{key}/{k}"][()].T for k in MOCAP_FEATURES}
    joints, bodies = w["joints"], w["body_positions"]
    n_bodies = len(h.tracking_bodies)
    if joints.shape[1] != len(h.qpos_idx) or bodies.shape[1] != 3 * n_bodies:
        raise DataError(
            f"{path}: key '{key}' holds joints {joints.shape[::-1]} and body_positions {bodies.shape[::-1]}, "
            f"expected (56, N) and ({3 * n_bodies}, N) of the 2020 CMU humanoid"
        )
    order = h.walker.mocap_to_observable_joint_order
    # The free joint's velocities are stored as dm_control's walker reads them: qvel as it is.
    qpos = np.c_[w["position"], w["quaternion"], joints[:, order]]
    qvel = np.c_[w["velocity"], w["angular_velocity"], w["joints_velocity"][:, order]]
    return MocapReference(joints[:, order], bodies.reshape(len(bodies), n_bodies, 3), qpos, qvel)


def replay_prompt(path: str | os.PathLike, snippet: str, episode: int, steps: int | None = CONTEXT) -> Replay:
    """The first `steps` recorded actions of an episode (None: all of them) and the physics state of its
    first row (`hmg.sim.humanoid.state_from_observables`)."""
    with h5py.File(path, "r") as f:
        names = f["observable_indices/walker"]
        missing = [n for n in STATE_OBSERVABLES if n not in names]
        if missing:
            raise ValueError(f"{path}: a replayed prompt needs observables {missing} (not stored)")
        row = f[f"{snippet}/{episode}/observations/proprioceptive"][0]
        actions = f[f"{snippet}/{episode}/actions"][:steps].astype(np.float64)
        o = {n: row[names[n][()]] for n in STATE_OBSERVABLES}
    if steps is not None and len(actions) < steps:
        raise ValueError(f"{path}: {snippet}/{episode} has {len(actions)} actions, fewer than the {steps} prompt steps")
    return Replay(*state_from_observables(o), actions)


def plan_episodes(clips: dict[str, int], cfg: RolloutConfig) -> list[Episode]:
    """`clips` maps clip id -> frame count. Start frames as MoCapAct's RSI: uniform in
    [0, N - 1 - 5 - 31), so that a prompt and some policy steps fit before the reference ends."""
    out = []
    for clip, n_frames in clips.items():
        last_start = max(n_frames - 1 - REF_LOOKAHEAD - (CONTEXT - 1), 1)
        for i in range(cfg.episodes_per_clip):
            rng = stream(cfg.seed, clip, i)
            start = 0 if cfg.start == "clip_start" else int(rng.integers(0, last_start))
            out.append(Episode(clip, i, start))
    return out


class Policy:
    """A GPT with an action head as a batched controller over FIFO contexts of raw observations."""

    def __init__(
        self,
        checkpoint: str | os.PathLike,
        dropout: bool = False,
        device: str | torch.device = "cpu",
        context: int | None = None,
    ):
        self.device = torch.device(device)
        """Where the forward runs; contexts and actions stay numpy arrays on the host."""
        self.model = model_from_checkpoint(checkpoint).to(self.device)
        if self.model.head_kind != "action":
            raise ValueError(
                f"{checkpoint}: the model has an {self.model.head_kind} head; a policy needs an "
                "action head (a fine-tuned or from-scratch run, not a pretraining run)"
            )
        block = self.model.config.block_size
        if context is not None and not 1 <= context <= block:
            raise ValueError(f"{checkpoint}: context {context}, expected 1 to the model's block size {block}")
        self.model.train(dropout)
        self.context = block if context is None else context
        """Observations the model sees: the last `context` of the episode (fewer than its block size: the
        history cut without training)."""
        self.columns = obs_sets.columns(self.model.config.observations)
        """The model's observation set within the GPT's 206-dim observation that the humanoid gives."""

    def context_of(self, history: list[np.ndarray]) -> np.ndarray:
        """What the model sees at the current step: the episode's last `context` observations, oldest first."""
        return np.asarray(history[-self.context :], dtype=np.float32)

    @torch.no_grad()
    def act(self, contexts: np.ndarray) -> np.ndarray:
        """Actions for (B, t, 206) contexts (t <= context): the prediction at the last step, clipped. The
        model reads its observation set's columns."""
        if len(self.columns) != contexts.shape[-1]:
            contexts = contexts[..., self.columns]
        out = self.model.forward_last(torch.from_numpy(np.ascontiguousarray(contexts)).to(self.device))
        return np.clip(out.cpu().numpy().astype(np.float64), -1.0, 1.0)


_worker: dict = {}


def start_worker(
    clips_dir: str, checkpoint: str | None, dropout: bool, mocap_file: str | None = None, context: int | None = None
) -> Policy | None:
    """Set this process up for `run_batch`: the humanoid, the standing gain cached in `clips_dir`, a
    cache of tracked references (a clip without one takes its reference from `mocap_file`, if given)
    and the policy (None: the expert), which it returns. The pool's initializer; a caller that runs
    batches in its own process calls it once."""
    torch.set_num_threads(1)
    h = Humanoid()
    _worker.update(
        h=h,
        statics=Statics(h),
        standing=build_standing(h, cache_dir=clips_dir),
        clips_dir=Path(clips_dir),
        mocap_file=mocap_file,
        tracked={},
        clip_experts={},
        policy=Policy(checkpoint, dropout, context=context) if checkpoint else None,
    )
    return _worker["policy"]


def tracked_clip(clip: str, required: bool = True):
    """This worker's tracked expert of `clip`, its reference loaded once; without one, the clip's
    reference in the worker's mocap file (a `MocapReference`), else None if it is not `required`."""
    cache = _worker["tracked"]
    if clip not in cache:
        path = expert_reference(_worker["clips_dir"], clip)
        if not path.exists():
            if _worker["mocap_file"] and not required:
                cache[clip] = mocap_reference(_worker["h"], _worker["mocap_file"], clip)
                return cache[clip]
            if not required:
                return None
            raise FileNotFoundError(f"{path}: clip {clip!r} has no expert reference in {_worker['clips_dir']}")
        cache[clip] = tracking.load(_worker["h"], _worker["statics"], _worker["standing"], path)
    return cache[clip]


def clip_expert(directory: str) -> ClipExpert:
    """This worker's MoCapAct clip expert in `directory`, loaded once."""
    cache = _worker["clip_experts"]
    if directory not in cache:
        cache[directory] = load_expert(directory)
    return cache[directory]


def run_batch(job: tuple[list[Episode], RolloutConfig, int]) -> list[dict]:
    """Step a batch of episodes in lock-step; returns one record per episode."""
    episodes, cfg, batch_id = job
    h, policy = _worker["h"], _worker["policy"]
    if cfg.dropout:
        torch.manual_seed(cfg.seed * 7919 + batch_id)
    tracked = [tracked_clip(e.clip, required=e.replay is None and e.clip_expert is None) for e in episodes]
    experts = [e.clip_expert and clip_expert(e.clip_expert) for e in episodes]
    # Without a policy the expert continues; a clip without one of ours replays its recording to the end.
    replayed = [e.replay is not None and getattr(t, "expert", None) is None for e, t in zip(episodes, tracked)]
    datas = [_start(h, e, t) for e, t in zip(episodes, tracked)]
    n = len(episodes)
    # Perturbations draw from their own per-episode stream, so they do not depend on the batching.
    perturb = [stream(cfg.seed, e.clip, e.index, 1) for e in episodes]
    pushes = [
        cfg.push / (CONTROL_TIMESTEP) * np.r_[np.cos(a), np.sin(a)]
        for a in (rng.uniform(0, 2 * np.pi) for rng in perturb)
    ]
    obs = [[h.gpt_observation(d)] for d in datas]
    qpos = [[d.qpos.copy()] for d in datas]
    length = np.zeros(n, dtype=np.int64)
    fell = np.zeros(n, dtype=bool)
    active = np.ones(n, dtype=bool)
    for step in range(cfg.max_steps):
        if policy is None:  # a replayed expert ends where its recording ends
            active &= [not r or step < len(e.replay.actions) for e, r in zip(episodes, replayed)]
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        if step < cfg.prompt_steps or policy is None:  # no policy: the expert continues (the Real row)
            actions = [
                episodes[i].replay.actions[step]
                if episodes[i].replay and (step < cfg.prompt_steps or replayed[i])
                else experts[i].act(obs[i][-1][None], experts[i].time_in_clip(episodes[i].start, step))[0]
                if experts[i]
                else tracked[i].expert.label(datas[i], episodes[i].start + step)
                for i in idx
            ]
        else:
            contexts = np.stack([policy.context_of(obs[i]) for i in idx])
            actions = policy.act(contexts)
        for i, a in zip(idx, actions):
            d = datas[i]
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
            if _terminated(h, d, tracked[i], episodes[i].start + step + 1):
                fell[i], active[i] = True, False
    return [
        _record(h, e, t, obs[i], qpos[i], int(length[i]), bool(fell[i]), cfg)
        for i, (e, t) in enumerate(zip(episodes, tracked))
    ]


def _start(h: Humanoid, episode: Episode, tracked) -> mujoco.MjData:
    """The physics state an episode starts from: the reference's at its start frame, or a replay's."""
    d = h.new_data()
    if episode.clip_expert is not None:  # MoCapAct's start: the mocap frame, activations at rest
        h.set_state(d, h.model_qpos(tracked.qpos[episode.start]), h.model_qvel(tracked.qvel[episode.start]))
    elif episode.replay is None:
        tracked.expert.reset(d, episode.start)
    else:
        r = episode.replay
        h.set_state(d, h.model_qpos(r.qpos), h.model_qvel(r.qvel), r.act)
    return d


def _reference_frame(tracked, frame: int) -> int:
    """The reference frame compared at `frame`: it freezes REF_LOOKAHEAD frames before the clip's end."""
    return min(frame, len(tracked.ref_joints) - 1 - REF_LOOKAHEAD)


def _terminated(h: Humanoid, d: mujoco.MjData, tracked, frame: int) -> bool:
    """MoCapAct's termination: a non-foot body on the floor and the tracking error above its threshold
    (without a reference, as for real MoCapAct data without its mocap file, the contact alone)."""
    if not h.non_foot_ground_contact(d):
        return False
    if tracked is None:
        return True
    f = _reference_frame(tracked, frame)
    return h.termination_error(d, tracked.ref_joints[f], tracked.ref_bodies[f]) > TERMINATION_ERROR


def _record(
    h: Humanoid, e: Episode, tracked, obs: list, qpos: list, length: int, fell: bool, cfg: RolloutConfig
) -> dict:
    if tracked is None:
        reference = np.full((length + 1, len(h.qpos_idx)), np.nan)
    else:
        reference = tracked.ref_joints[[_reference_frame(tracked, e.start + k) for k in range(length + 1)]]
    qpos = np.array(qpos, dtype=np.float32)
    return {
        "clip": e.clip,
        "family": tracked.behaviour.family if tracked is not None and tracked.behaviour else "",
        "ends_on": "contact" if tracked is None else "contact and error",
        "episode": e.index,
        "start": e.start,
        "prompt": "replay" if e.replay else "expert",
        "length": length,
        "fell": fell,
        "capped": length == cfg.max_steps,
        "observations": np.array(obs, dtype=np.float32),
        "qpos": qpos,
        "joints": qpos[:, h.qpos_idx],
        "reference_joints": reference.astype(np.float32),
    }


def plan_clip_experts(
    data_dir: str | os.PathLike, clips: list[str], cfg: RolloutConfig, experts_dir: str | os.PathLike
) -> list[Episode]:
    """MoCapAct's motion completion with its clip experts: per snippet, episodes_per_clip start frames
    drawn uniformly in [start, end − 5 − 31) from (seed, clip, snippet, i) (or the snippet's start), each
    prompted by the expert whose snippet covers it; the start state is the mocap file's frame."""
    out = []
    for info in describe(data_dir, clips, check_episodes=False):
        for s in info.snippets:
            expert = str(find_expert(experts_dir, info.clip_id, s.start, s.end))
            last = max(s.end - REF_LOOKAHEAD - (CONTEXT - 1), s.start + 1)
            for i in range(cfg.episodes_per_clip):
                rng = stream(cfg.seed, info.clip_id, s.start, i)
                start = s.start if cfg.start == "clip_start" else int(rng.integers(s.start, last))
                out.append(Episode(info.clip_id, len(out), start, clip_expert=expert))
    return out


def plan_release(
    data_dir: str | os.PathLike, clips: list[str], cfg: RolloutConfig, data: DataConfig, whole: bool = False
) -> dict:
    """`evaluate`'s plan on linked MoCapAct data (or a stand-in), which has no expert references of ours:
    MoCapAct's clip experts as prompts where `data.experts_dir` is given (they continue without a
    policy), else replayed start-rollouts (`whole`: the recording to its end without a policy), and
    `data.mocap_file` as the termination reference."""
    if data.experts_dir:
        if not data.mocap_file:
            raise ValueError("data.experts_dir: the clip experts start from the mocap file's frames: give mocap_file")
        episodes = plan_clip_experts(data_dir, clips, cfg, project_path(data.experts_dir))
    else:
        episodes = plan_replays(data_dir, clips, cfg, whole)
    return {"episodes": episodes, "mocap_file": data.mocap_file and project_path(data.mocap_file)}


def plan_replays(
    data_dir: str | os.PathLike, clips: list[str], cfg: RolloutConfig, whole: bool = False
) -> list[Episode]:
    """Replayed prompts: per snippet, its first start-rollouts (at most episodes_per_clip). `whole`: each
    replay holds the recording's every action, so that without a policy the recorded expert rollout is
    replayed open-loop to its end (the Real row of MoCapAct data without its clip experts)."""
    out = []
    for info in describe(data_dir, clips, check_episodes=False):
        for s in info.snippets:
            for i in range(min(s.n_start, cfg.episodes_per_clip)):
                if s.lengths[i] >= cfg.prompt_steps:
                    replay = replay_prompt(info.path, s.name, i, None if whole else cfg.prompt_steps)
                    out.append(Episode(info.clip_id, len(out), s.start, replay))
    return out


def evaluate(
    checkpoint: str | os.PathLike | None,
    clips: dict[str, int],
    clips_dir: str | os.PathLike,
    cfg: RolloutConfig,
    progress: bool = True,
    episodes: list[Episode] | None = None,
    desc: str = "episodes",
    mocap_file: str | os.PathLike | None = None,
    context: int | None = None,
) -> list[dict]:
    """Motion-completion records for every planned episode (checkpoint None: the expert itself).
    `episodes` overrides the plan (e.g. replayed prompts from `plan_replays`); `mocap_file` gives the
    termination reference of clips without an expert reference (MoCapAct data: dm_control's CMU 2020
    file), without which such an episode ends on a non-foot contact alone (`ends_on` in each record);
    `context` cuts the policy's history to its last observations (None: the model's block size)."""
    if checkpoint is not None:
        Policy(checkpoint, context=context)  # fail here, with a clear message, not inside a worker
    if episodes is None:
        missing = [c for c in clips if not expert_reference(clips_dir, c).exists()]
        if missing:
            raise FileNotFoundError(f"{clips_dir}: no expert reference for clips {missing}")
        episodes = plan_episodes(clips, cfg)
    # Batches of batch_size whatever the worker count: a batch's numbers then do not depend on how many run at once.
    size = cfg.batch_size
    jobs = [(episodes[i : i + size], cfg, b) for b, i in enumerate(range(0, len(episodes), size))]
    init = (
        str(clips_dir),
        None if checkpoint is None else str(checkpoint),
        cfg.dropout,
        mocap_file and str(mocap_file),
        context,
    )
    with mp.get_context("fork").Pool(max(1, cfg.workers), **die_with_parent(start_worker, init)) as pool:
        batches = list(tqdm(pool.imap(run_batch, jobs), total=len(jobs), desc=desc, unit="batch", disable=not progress))
    return [r for batch in batches for r in batch]
