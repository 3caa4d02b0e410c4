"""Expert rollouts into MoCapAct's layout: the embedded Small and Large datasets.

For each behaviour (one clip): build the expert's reference (IK, inverse dynamics) and the dm_control
mocap clip; resample it smaller if its clean rollout falls; then roll the expert out with executed
action clip(label + N(0, σ²)) and the clean label stored as `mean_actions`, S start-rollouts then R
random-start (RSI) rollouts per snippet, as MoCapAct did with its clip experts. Episodes end at the
snippet end or when dm_control's tracking error exceeds 0.3 (`early_termination`).

Work is spread over processes by clip; every random draw is seeded by (seed, clip, set, snippet,
episode), so the files do not depend on the number of processes. A clip whose files exist is skipped,
so a killed collection resumes where it stopped; every file is written under a temporary name first.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import sys
import time
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import h5py
import mujoco
import numpy as np
from tqdm.auto import tqdm

from hmg import clips as C
from hmg.balance import Statics
from hmg.config import FAMILIES, LOCOMOTION_FAMILIES, DataConfig, load_params
from hmg.expert import (STEPPING_EXPERTS, Reference, Standing, SteppingConfig, TrackingExpert, build_standing,
                        fallen, feedforward, gain_schedule, shipped_stepping_expert)
from hmg.h5layout import DataError, write_clip_file, write_dataset_metrics
from hmg.humanoid import Humanoid
from hmg.layout import CONTROL_TIMESTEP, EMBEDDED_OBSERVABLES
from hmg.paths import RunPaths

log = logging.getLogger("hmg.collect")
TERMINATION_ERROR = 0.3
REF_LOOKAHEAD = 5        # MoCapAct episodes stop 5 frames before the snippet end (future reference)
RSI_MIN_STEPS = 30
QUALITY_SECONDS = 10.0
MAX_RESAMPLES = 4
GAIN_EVERY = 6           # stepping: one LQR gain per 0.18 s of reference, interpolated between
SETS = ("small", "large")
GENERATING_MODULES = ("layout", "humanoid", "balance", "gait", "clips", "expert", "collect", "h5layout")


@dataclass
class Tracked:
    """A behaviour ready to be tracked: its expert and the reference that the error is measured on."""
    behaviour: C.Behaviour
    expert: TrackingExpert
    ref_joints: np.ndarray   # (N, 56)
    ref_bodies: np.ndarray   # (N, 31, 3)
    resamples: int


def _rng(seed: int, clip: str, *ids: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(clip.encode()), *ids])


def run_episode(h: Humanoid, tracked: Tracked, start: int, n_steps: int, noise: float,
                rng: np.random.Generator, data=None, stop_on_error: bool = True) -> dict:
    """One expert rollout from the reference state at frame `start`; arrays as the layout stores them."""
    data = h.new_data() if data is None else data
    ex = tracked.expert
    ex.reset(data, start)
    obs, actions, labels = [h.proprioceptive(data)], [], []
    early, survived = False, n_steps
    last = len(tracked.ref_joints) - 1
    for t in range(n_steps):
        k = start + t
        label = ex.label(data, k)
        action = np.clip(label + noise * rng.standard_normal(label.shape), -1.0, 1.0)
        h.step(data, action)
        obs.append(h.proprioceptive(data))
        actions.append(action)
        labels.append(label)
        f = min(k + 1, last)
        if stop_on_error and h.termination_error(data, tracked.ref_joints[f], tracked.ref_bodies[f]) > TERMINATION_ERROR:
            early = True
            break
        if not stop_on_error and fallen(h, data):
            survived = t + 1
            break
    return {"proprioceptive": np.array(obs, dtype=np.float32),
            "actions": np.array(actions, dtype=np.float32),
            "mean_actions": np.array(labels, dtype=np.float32),
            "early_termination": early,
            "norm_episode_length": float(len(actions) / n_steps),
            "survived_steps": survived}


def track(h: Humanoid, statics: Statics, standing: Standing, behaviour: C.Behaviour,
          reference: Reference | None = None, stepping: SteppingConfig | None = None) -> Tracked:
    """The behaviour's expert, from `reference` or built; a stepping one with `stepping` (default:
    the expert its family ships with, `SHIPPED_STEPPING_EXPERT`)."""
    if reference is None:
        plan = C.step_plan(standing, behaviour)
        if plan is not None and stepping is None:
            stepping = shipped_stepping_expert(behaviour.family)
        poses = C.solve_poses(h, statics, standing, behaviour,
                              hold_pelvis_height=plan is not None and stepping.hold_pelvis_height)
        reference = feedforward(h, statics, poses, CONTROL_TIMESTEP, stepping=plan is not None)
        if plan is not None:  # stepping: gains along the reference instead of the standing one
            reference = gain_schedule(h, statics, reference, plan.left_load, GAIN_EVERY, stepping=stepping)
    joints, bodies = [], []
    for q in reference.qpos:
        statics.kinematics(q)
        joints.append(q[h.qpos_idx])
        bodies.append(statics.d.xpos[h.tracking_bodies].copy())
    return Tracked(behaviour, TrackingExpert(h, standing, reference), np.array(joints), np.array(bodies), 0)


def clean_rollout_survives(h: Humanoid, tracked: Tracked) -> bool:
    n = tracked.behaviour.n_frames - 1
    ep = run_episode(h, tracked, 0, n, 0.0, np.random.default_rng(0), stop_on_error=False)
    return ep["survived_steps"] == n


def prepare(h: Humanoid, statics: Statics, standing: Standing, behaviour: C.Behaviour,
            clips_dir: Path) -> Tracked:
    """The tracked behaviour, from its saved reference if there is one, else built and saved with its
    dm_control mocap clip. A behaviour whose clean rollout falls is shrunk by 0.7 and rebuilt."""
    saved = clips_dir / f"{behaviour.name}.expert.npz"
    if saved.exists():
        z = np.load(saved)
        tracked = track(h, statics, standing, C.Behaviour.from_json(str(z["behaviour"])), Reference.load(z))
        tracked.resamples = int(z["resamples"])
        return tracked
    resamples = 0
    while True:
        try:
            tracked = track(h, statics, standing, behaviour)
            why = None if clean_rollout_survives(h, tracked) else "clean expert rollout falls"
        except C.InfeasibleBehaviour as e:
            why = str(e)
        if why is None:
            break
        if resamples == MAX_RESAMPLES:
            raise C.InfeasibleBehaviour(f"{behaviour.name}: still infeasible after {resamples} resamples ({why})")
        resamples += 1
        log.warning("%s: %s; resampling at %.2f x amplitude", behaviour.name, why, behaviour.scale * 0.7)
        behaviour = C.shrink(behaviour)
    tracked.resamples = resamples
    ref = tracked.expert.ref
    C.write_mocap_file(clips_dir / f"{behaviour.name}.h5", {behaviour.name: C.mocap_features(h, ref.qpos, ref.qvel)},
                       attrs={behaviour.name: {"behaviour": behaviour.to_json()}})
    tmp = clips_dir / f"{behaviour.name}.expert.tmp.npz"
    np.savez(tmp, **ref.arrays(), behaviour=behaviour.to_json(), resamples=resamples)
    os.replace(tmp, saved)
    return tracked


def collect_set(h: Humanoid, tracked: Tracked, n_rollouts: int, noise: float, seed: int, set_id: int) -> dict:
    """Snippet name → S start-rollouts then R RSI-rollouts (S = R = n_rollouts)."""
    name, data = tracked.behaviour.name, h.new_data()
    snippets = {}
    for si, (s, e) in enumerate(C.snippet_bounds(tracked.behaviour.n_frames)):
        min_steps = max(min(RSI_MIN_STEPS, e - s - REF_LOOKAHEAD) - 1, 0)
        episodes = []
        for i in range(2 * n_rollouts):
            rng = _rng(seed, name, set_id, si, i)
            start = s if i < n_rollouts else int(rng.integers(s, max(e - REF_LOOKAHEAD - min_steps, s + 1)))
            ep = run_episode(h, tracked, start, max(e - REF_LOOKAHEAD - start, 1), noise, rng, data)
            ep.pop("survived_steps")
            episodes.append(ep)
        snippets[C.snippet_name(name, s, e)] = episodes
    return snippets


def quality(h: Humanoid, tracked: Tracked, n_noisy: int, noise: float, seed: int) -> dict:
    """Clean and noisy 10-s rollouts from the clip start (the reference holds its last frame after
    the clip ends); how much of the label is feedback, i.e. depends on the state."""
    n = int(round(QUALITY_SECONDS / CONTROL_TIMESTEP))
    data = h.new_data()
    clean = run_episode(h, tracked, 0, n, 0.0, np.random.default_rng(0), data, stop_on_error=False)
    noisy = [run_episode(h, tracked, 0, n, noise, _rng(seed, tracked.behaviour.name, 9, i), data, stop_on_error=False)
             for i in range(n_noisy)]
    ff = tracked.expert.ref.ctrl
    feedback = np.concatenate([np.abs(ep["mean_actions"] - ff[np.minimum(np.arange(len(ep["mean_actions"])), len(ff) - 1)]).ravel()
                               for ep in noisy])
    common = min(len(ep["mean_actions"]) for ep in noisy)
    spread = np.std(np.stack([ep["mean_actions"][:common] for ep in noisy]), axis=0).mean() if n_noisy > 1 else np.nan
    return {"clip": tracked.behaviour.name, "family": tracked.behaviour.family,
            "resamples": tracked.resamples, "scale": tracked.behaviour.scale,
            "clean_survived": clean["survived_steps"] == n,
            "noisy_survived": sum(ep["survived_steps"] == n for ep in noisy), "noisy_rollouts": n_noisy,
            "noisy_mean_survival_s": float(np.mean([ep["survived_steps"] for ep in noisy]) * CONTROL_TIMESTEP),
            "feedback_mean_abs": float(feedback.mean()),
            "feedforward_variation": float(np.abs(ff - ff[0]).mean()),
            "leg_spine_feedforward_at_limit": float((np.abs(tracked.expert.ref.act[:, h.leg_or_spine_actuators]) >= 1.0).mean()),
            "label_spread_across_rollouts": float(spread)}


# -- processes over clips -----------------------------------------------------------------------
_worker: dict = {}


def _pool(workers: int, clips_dir: Path):
    """Worker processes sharing the standing equilibrium (cached in `clips_dir`), started fresh
    with single-threaded BLAS: the stepping expert's Riccati solves run 3x slower when two
    processes' BLAS threads share two cores. The variables are set only while the workers start
    (they read them at import), not for the rest of this process."""
    clips_dir.mkdir(parents=True, exist_ok=True)
    standing = build_standing(Humanoid(), cache_dir=clips_dir)
    unset = [var for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS") if var not in os.environ]
    os.environ.update(dict.fromkeys(unset, "1"))
    try:
        return mp.get_context("spawn").Pool(max(1, workers), initializer=_init_worker, initargs=(standing,))
    finally:
        for var in unset:
            del os.environ[var]


def _init_worker(standing: Standing) -> None:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    h = Humanoid()
    _worker.update(h=h, statics=Statics(h), standing=standing)


def _clip_job(job: tuple[C.Behaviour, DataConfig, RunPaths]) -> dict:
    behaviour, cfg, paths = job
    h, statics, standing = _worker["h"], _worker["statics"], _worker["standing"]
    tracked = prepare(h, statics, standing, behaviour, paths.clips)
    name = tracked.behaviour.name
    for set_id, (set_name, n) in enumerate(zip(SETS, (cfg.small_rollouts, cfg.large_rollouts))):
        out = paths.dataset(set_name) / f"{name}.hdf5"
        if not out.exists():
            snippets = collect_set(h, tracked, n, cfg.noise, cfg.seed, set_id)
            write_clip_file(out, snippets, EMBEDDED_OBSERVABLES, n, n)
    row_file = paths.clips / f"{name}.quality.json"
    if row_file.exists():
        return json.loads(row_file.read_text())
    n_noisy = cfg.locomotion_quality_rollouts if tracked.behaviour.steps else cfg.quality_rollouts
    row = quality(h, tracked, n_noisy, cfg.noise, cfg.seed)
    tmp = row_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(row))
    os.replace(tmp, row_file)
    return row


def _candidate_job(job: tuple[C.Behaviour, DataConfig, SteppingConfig | None]) -> dict:
    behaviour, cfg, stepping = job
    h, statics, standing = _worker["h"], _worker["statics"], _worker["standing"]
    start = time.process_time()
    tracked = track(h, statics, standing, behaviour, stepping=stepping)
    built = time.process_time()
    row = quality(h, tracked, cfg.quality_rollouts, cfg.noise, cfg.seed)
    return {**row, "build_cpu_s": built - start,
            "rollout_cpu_s_per_10s": (time.process_time() - built) / (1 + cfg.quality_rollouts)}


def measure_candidates(cfg: DataConfig, families: tuple[str, ...], paths: RunPaths, expert: str = "shipped",
                       progress: bool = True) -> list[dict]:
    """Expert quality of families that a dataset does not (yet) ship: each behaviour's expert built
    as collection would (without resampling; stepping with the family's shipped expert, or with
    `STEPPING_EXPERTS[expert]` for every family) and measured as in the expert-quality table, with its
    CPU cost. Nothing is written to the datasets."""
    per_family = cfg.train_per_family + cfg.val_per_family
    stepping = None if expert == "shipped" else STEPPING_EXPERTS[expert]
    jobs = [(C.sample_behaviour(f, i, cfg.seed, cfg.duration[1]), cfg, stepping)
            for f in families for i in range(per_family)]
    with _pool(cfg.workers, paths.clips) as pool:
        return list(tqdm(pool.imap(_candidate_job, jobs), total=len(jobs), desc="candidates", disable=not progress))


def fingerprint(cfg: DataConfig) -> str:
    """What the dataset depends on: its parameters (not the process count) and the generating code."""
    settings = {k: v for k, v in asdict(cfg).items() if k != "workers"}
    h = hashlib.sha1(json.dumps([settings, mujoco.__version__], sort_keys=True).encode())
    for module in GENERATING_MODULES:
        h.update((Path(__file__).parent / f"{module}.py").read_bytes())
    return h.hexdigest()[:16]


def _stamp(paths: RunPaths, key: str, also: tuple[Path, ...] = ()) -> None:
    """Record the data's fingerprint. If it differs from the recorded one, first discard `also` and
    what was trained or evaluated on the old data (a finished training run is otherwise reused as is)."""
    stamp = paths.root / "DATA_FINGERPRINT"
    if stamp.exists() and stamp.read_text().strip() != key:
        stale = paths.made_from_data()
        log.warning("%s: parameters, code or linked files changed since the data was made; discarding "
                    "the old data and what was made from it (%s)", paths.root,
                    ", ".join(d.name for d in (*also, *stale)))
        for d in (*also, *stale):
            shutil.rmtree(d, ignore_errors=True)
    paths.root.mkdir(parents=True, exist_ok=True)
    _write_if_changed(stamp, key)


def _start_or_resume(cfg: DataConfig, paths: RunPaths) -> None:
    """Resume a collection of the same fingerprint; rebuild one made with other settings or code."""
    _stamp(paths, fingerprint(cfg), also=(paths.clips, paths.data))
    for d in (paths.clips, *(paths.dataset(s) for s in SETS)):
        d.mkdir(parents=True, exist_ok=True)


def _write_if_changed(path: Path, text: str) -> None:
    """Keep the file's time when its content stays: Make rebuilds the models only for new data."""
    if not path.exists() or path.read_text().strip() != text:
        path.write_text(text + "\n")


def collect(cfg: DataConfig, paths: RunPaths, progress: bool = True) -> list[dict]:
    """Build the embedded Small and Large sets; returns one expert-quality row per clip."""
    train, val = C.Catalogue(cfg.families, cfg.train_per_family, cfg.val_per_family, cfg.duration, cfg.seed).draw()
    _start_or_resume(cfg, paths)
    behaviours = train + val
    # Stepping clips first (their experts take longest): no process is left with one at the end.
    order = sorted(range(len(behaviours)), key=lambda i: (not behaviours[i].steps, -behaviours[i].n_frames))
    rows = [None] * len(behaviours)
    with _pool(cfg.workers, paths.clips) as pool:
        done = pool.imap(_clip_job, [(behaviours[i], cfg, paths) for i in order])
        for i, row in zip(order, tqdm(done, total=len(order), desc="clips", disable=not progress)):
            rows[i] = row
    for s in SETS:
        C.write_splits(paths.dataset(s) / "clip_splits", [b.name for b in train], [b.name for b in val])
        write_dataset_metrics(paths.dataset(s))
    merge_mocap(paths.clips, [r["clip"] for r in rows])
    return rows


def merge_mocap(clips_dir: Path, names: list[str]) -> Path:
    """All clips in one dm_control mocap file, as `MultiClipMocapTracking` takes them."""
    out = clips_dir / "mocap.h5"
    tmp = clips_dir / "mocap.h5.tmp"
    with h5py.File(tmp, "w") as f:
        for name in names:
            with h5py.File(clips_dir / f"{name}.h5", "r") as g:
                g.copy(name, f)
    os.replace(tmp, out)
    return out


def link_mocapact(mocapact_dir: str | os.PathLike, paths: RunPaths) -> None:
    """Paper scale: point runs/<scale>/data/{small,large} at the real MoCapAct rollout directories.
    The data's fingerprint is the clip files' names and sizes: linking other files discards what was
    trained or evaluated on the previous ones."""
    from hmg.data import clip_files  # noqa: PLC0415

    sources = {s: Path(mocapact_dir).expanduser().resolve() / s for s in SETS}
    listing = [(s, p.name, p.stat().st_size) for s in SETS for p in clip_files(sources[s])]  # clear error if none
    _stamp(paths, hashlib.sha1(json.dumps(listing).encode()).hexdigest()[:16])
    paths.data.mkdir(parents=True, exist_ok=True)
    for s, source in sources.items():
        link = paths.dataset(s)
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(source, target_is_directory=True)
        print(f"{link} -> {source}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Build the embedded expert dataset of a scale.")
    p.add_argument("scale", help="smoke, default, or a params YAML file")
    p.add_argument("--runs", default=None, help="root of the run directories (default: runs/)")
    p.add_argument("--mocapact-dir", default=None, help="real MoCapAct data (overrides data.mocapact_dir)")
    p.add_argument("--candidates", nargs="*", default=None, metavar="FAMILY",
                   help="only measure the expert on these families (default: the locomotion ones) "
                        "into the locomotion-quality table; no dataset is written")
    p.add_argument("--rollouts", type=int, default=8,
                   help="with --candidates: noisy rollouts per behaviour (default 8)")
    p.add_argument("--expert", choices=("shipped", *STEPPING_EXPERTS), default="shipped",
                   help="with --candidates: the stepping expert to measure on every family (default: "
                        "each family's shipped one; another one writes locomotion_quality_<expert>)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    params = load_params(args.scale)
    paths = RunPaths.for_scale(params.scale, args.runs)
    mocapact_dir = args.mocapact_dir or params.data.mocapact_dir
    if mocapact_dir:
        try:
            link_mocapact(mocapact_dir, paths)
        except DataError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0
    if params.scale == "paper":
        p.error("the paper scale reads the real MoCapAct data: give --mocapact-dir DIR (make data "
                "SCALE=paper MOCAPACT=DIR) with DIR/small and DIR/large")
    from hmg.report import expert_quality_table  # noqa: PLC0415 (pandas only when reporting)
    if args.candidates is not None:
        families = tuple(args.candidates) or LOCOMOTION_FAMILIES
        unknown = [f for f in families if f not in FAMILIES]
        if unknown:
            p.error(f"--candidates: unknown {unknown}; expected some of {FAMILIES}")
        if args.rollouts < 1:
            p.error(f"--rollouts: expected at least 1, got {args.rollouts}")
        params = replace(params, data=replace(params.data, quality_rollouts=args.rollouts))
        rows = measure_candidates(params.data, families, paths, args.expert)
        name = "locomotion_quality" + ("" if args.expert == "shipped" else f"_{args.expert}")
        print(expert_quality_table(rows, paths.figures, params, name=name, expert=args.expert).to_string())
        return 0
    rows = collect(params.data, paths)
    expert_quality_table(rows, paths.figures, params)
    return 0


if __name__ == "__main__":
    sys.exit(main())
