"""A stand-in of the MoCapAct release: the embedded rollouts rewritten in the released layout.

    python -m hmg standin --scale smoke        # runs/smoke/data/{small,large} -> runs/smoke/standin/

The release records every float observable of dm_control's tracking task, 2868 columns
(`MOCAPACT_OBSERVABLES`), while the embedded sets store 237. Every extra column is computed truthfully,
row by row, by dm_control's own `MultiClipMocapTracking` task on our clips' mocap file: the physics state
of the row is rebuilt from its observables (`state_from_observables`), the task's clock is set to the
row's reference frame, and the task's observables are read, the reference ones (5 frames ahead) and the
control-timestep velocities (against the previous row) included, as MoCapAct recorded them. The columns
the embedded set stored are kept as recorded. `rewards` are the task's 'comic' reward of each step, so the
per-snippet returns exist; `values` and `advantages` are omitted: our experts have no critic.

The stand-in directory has MoCapAct's layout (`<clip>.hdf5`, `dataset_metrics.npz`, `clip_splits/`) and,
beside `small/` and `large/`, `mocap.h5`: the clips in the format of dm_control's CMU 2020 mocap file,
which the evaluation uses as the reference for termination as it would use the real one.
`copies` and `repeat` make larger stand-ins for the streaming measurements: each clip file again under the
ids `<clip>_copy<k>`, and each snippet's rollouts repeated (still recorded rollouts, only not distinct).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import shutil
from pathlib import Path

import h5py
import numpy as np
from dm_control import composer
from dm_control.locomotion.arenas import floors
from dm_control.locomotion.tasks.reference_pose import tracking, types, utils
from dm_control.locomotion.walkers import cmu_humanoid
from tqdm.auto import tqdm

from hmg.io import atomic_path, reclaim_temporaries, write_text
from hmg.mocapact import h5
from hmg.mocapact.dataset import clip_files, read_split
from hmg.mocapact.layout import CONTROL_TIMESTEP, MOCAPACT_OBSERVABLES, PREFIX, REF_LOOKAHEAD, observable_indices
from hmg.processes import die_with_parent
from hmg.sim.clips import write_splits
from hmg.sim.humanoid import STATE_OBSERVABLES, expand_state, state_from_observables

log = logging.getLogger(__name__)
SETS = ("small", "large")
SPLITS = ("train", "val")
MOCAP_FILE = "mocap.h5"
START_MATCH = 1e-4  # rad: an episode's first row is its reference frame's pose up to float32


class Recorder:
    """dm_control's tracking task on one clip of a mocap file, driven row by row from recorded states."""

    def __init__(self, mocap_file: Path, clip: str):
        self.task = tracking.MultiClipMocapTracking(
            walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
            arena=floors.Floor(size=(8.0, 8.0)),
            ref_path=str(mocap_file),
            ref_steps=tuple(range(1, REF_LOOKAHEAD + 1)),
            dataset=types.ClipCollection(ids=(clip,)),
            min_steps=1,
            reward_type="comic",
            always_init_at_clip_start=True,
        )
        walker = self.task._walker
        for name, obs in walker.observables.as_dict().items():  # every proprioceptive observable, as recorded
            obs.enabled = not any(s in name for s in ("prev_action", "camera"))
        self.env = composer.Environment(self.task, random_state=0, strip_singleton_obs_buffer_dim=True)
        self.env.reset()
        self.physics, self.walker = self.env.physics, walker
        every = walker.observables.as_dict(fully_qualified=False)
        self.observables = {name: every[name] for name, _ in MOCAPACT_OBSERVABLES}
        features = self.task._clip_reference_features
        self.reference_joints = features["joints"][:, walker.mocap_to_observable_joint_order]
        joints = self.physics.bind(walker.observable_joints)
        self.qpos_idx, self.dof_idx = np.asarray(joints.qposadr), np.asarray(joints.dofadr)

    def start_frame(self, joints_pos: np.ndarray, first: int, last: int) -> int:
        """The reference frame an episode started from: the one whose pose its first row holds."""
        error = np.abs(self.reference_joints[first : last + 1] - joints_pos).max(axis=1)
        frame = int(np.argmin(error))
        if error[frame] > START_MATCH:
            raise ValueError(f"no frame in [{first}, {last}] matches the episode's first pose (error {error[frame]})")
        return first + frame

    def _set(self, row: dict[str, np.ndarray], t: int) -> None:
        qpos, qvel, act = state_from_observables(row)
        d = self.physics.data
        d.qpos[:] = expand_state(qpos, 7, self.qpos_idx, len(d.qpos))
        d.qvel[:] = expand_state(qvel, 6, self.dof_idx, len(d.qvel))
        d.act[:] = act
        d.time = t * CONTROL_TIMESTEP
        self.physics.forward()

    def episode(self, rows: list[dict[str, np.ndarray]], start: int) -> tuple[np.ndarray, np.ndarray]:
        """All 2868 columns of each row (the task's observables), and the reward of each step."""
        task, physics = self.task, self.physics
        task._current_start_time = start * CONTROL_TIMESTEP
        out, rewards, previous = [], [], None
        for t, row in enumerate(rows):
            self._set(row, t)
            task._time_step = start + t
            task._walker_features = utils.get_features(physics, self.walker)
            task._walker_features_prev = previous if previous is not None else task._walker_features.copy()
            task._walker_joints = np.array(physics.bind(self.walker.mocap_joints).qpos)
            task._current_reference_features = {
                k: v[start + t].copy() for k, v in task._clip_reference_features.items()
            }
            task._compute_termination_error()
            task._reference_observations.update(task.get_all_reference_observations(physics))
            if t > 0:
                rewards.append(task.get_reward(physics))
            previous = task._walker_features
            out.append(
                np.concatenate(
                    [np.ravel(self.observables[n].observation_callable(physics)()) for n, _ in MOCAPACT_OBSERVABLES]
                )
            )
        return np.array(out, dtype=np.float32), np.array(rewards, dtype=np.float32)


def _clip_episodes(source: Path, mocap_file: Path, repeat: int) -> tuple[dict, int, int]:
    """The clip file's snippets, every episode in the release's 2868 columns."""
    recorder = Recorder(mocap_file, source.stem)
    snippets = {}
    with h5.open_clip(source) as f:
        n_start, n_rsi = h5.rollout_counts(f, source)
        names = {n: f[f"observable_indices/walker/{n}"][()] for n in f["observable_indices/walker"]}
        columns = np.concatenate([observable_indices(MOCAPACT_OBSERVABLES)[PREFIX + n] for n in names])
        kept = np.concatenate(list(names.values()))
        for name in h5.snippet_names(f, source):
            first, end = h5.parse_snippet(name, source.stem)
            episodes = []
            for i, T in enumerate(h5.episode_lengths(f, source, name, n_start, n_rsi)):
                g = f[f"{name}/{i}"]
                recorded = g["observations/proprioceptive"][()]
                rows = [{n: r[names[n]] for n in STATE_OBSERVABLES} for r in recorded]
                start = recorder.start_frame(rows[0]["joints_pos"], first, end)
                obs, rewards = recorder.episode(rows, start)
                obs[:, columns] = recorded[:, kept]  # what the embedded set recorded stays as recorded
                episodes.append(
                    {
                        "proprioceptive": obs,
                        "actions": g["actions"][()],
                        "mean_actions": g["mean_actions"][()],
                        "rewards": rewards,
                        "early_termination": bool(f[f"{name}/early_termination"][i]),
                        **_norm_length(f, name, i, n_start),
                    }
                )
            # Repeats keep the order start-rollouts, then random-start ones.
            snippets[name] = episodes[:n_start] * repeat + episodes[n_start:] * repeat
    return snippets, n_start * repeat, n_rsi * repeat


def _norm_length(f: h5py.File, snippet: str, i: int, n_start: int) -> dict:
    group, j = ("start_metrics", i) if i < n_start else ("rsi_metrics", i - n_start)
    key = f"{snippet}/{group}/norm_episode_lengths"
    return {"norm_episode_length": float(f[key][j])} if key in f else {}


def copy_name(clip: str, k: int) -> str:
    """The id of a clip's k-th copy (the 0th is the clip itself)."""
    return clip if k == 0 else f"{clip}_copy{k}"


def _write_clip(job: tuple[Path, Path, Path, int, int]) -> int:
    source, out_dir, mocap_file, copies, repeat = job
    snippets, n_start, n_rsi = _clip_episodes(source, mocap_file, repeat)
    for k in range(copies):
        clip = copy_name(source.stem, k)
        renamed = {clip + name[len(source.stem) :]: eps for name, eps in snippets.items()}
        h5.write_clip_file(out_dir / f"{clip}.hdf5", renamed, MOCAPACT_OBSERVABLES, n_start, n_rsi)
    return copies


def write_standin(
    data_dir: Path, clips_dir: Path, out: Path, copies: int = 1, repeat: int = 1, workers: int = 1, progress=True
) -> Path:
    """Write `out/{small,large}` and `out/mocap.h5` from an embedded scale's data and clips; clip files
    that exist are kept, so a killed run resumes. Returns `out`."""
    if copies < 1 or repeat < 1:
        raise ValueError(f"copies {copies} and repeat {repeat}: expected >= 1")
    mocap_file = clips_dir / MOCAP_FILE
    if not mocap_file.is_file():
        raise FileNotFoundError(f"{mocap_file}: no mocap file of the clips, expected the embedded collection's")
    source = data_dir.parent / "DATA_FINGERPRINT"
    source_key = source.read_text() if source.exists() else ""
    stamp = out / "SOURCE_FINGERPRINT"
    if stamp.exists() and stamp.read_text() != source_key:  # the embedded data was rebuilt: start afresh
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    reclaim_temporaries(out, recursive=True)
    write_text(stamp, source_key)
    jobs = []
    for s in SETS:
        (out / s).mkdir(parents=True, exist_ok=True)
        for source in clip_files(data_dir / s):
            if not (out / s / f"{copy_name(source.stem, copies - 1)}.hdf5").is_file():
                jobs.append((source, out / s, mocap_file, copies, repeat))
    with mp.get_context("fork").Pool(max(1, workers), **die_with_parent()) as pool:
        for _ in tqdm(pool.imap_unordered(_write_clip, jobs), total=len(jobs), desc="stand-in", disable=not progress):
            pass
    for s in SETS:
        train, val = (
            [copy_name(c, k) for c in read_split(data_dir / s, split) for k in range(copies)] for split in SPLITS
        )
        write_splits(out / s / "clip_splits", train, val)
        h5.write_dataset_metrics(out / s)
    with atomic_path(out / MOCAP_FILE) as tmp:
        shutil.copyfile(mocap_file, tmp)
    return out
