"""Expert rollouts into MoCapAct's layout: the embedded Small and Large datasets.

For each behaviour (one clip): build the expert's reference (IK, inverse dynamics) and the dm_control
mocap clip; resample it smaller if its clean rollout falls; then roll the expert out with executed
action clip(label + N(0, σ²)) and the clean label stored as `mean_actions`, S start-rollouts then R
random-start (RSI) rollouts per snippet, as MoCapAct did with its clip experts; Small takes the first
S of each kind from Large's (the same experts and noise, a tenth of the rollouts). Episodes end at the
snippet end or when dm_control's tracking error exceeds 0.3 (`early_termination`).

Work is spread over processes by clip; every random draw is seeded by (seed, clip, set, snippet,
episode), so the files do not depend on the number of processes. A clip whose files exist is skipped,
so a killed collection resumes where it stopped; every file is written under a temporary name first.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import platform
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Iterator

import h5py
import mujoco
import numpy as np
from tqdm.auto import tqdm

from hmg.config import DataConfig
from hmg.io import atomic_path, write_json, write_text
from hmg.mocapact.dataset import clip_files
from hmg.mocapact.h5 import write_clip_file, write_dataset_metrics
from hmg.mocapact.layout import EMBEDDED_OBSERVABLES, REF_LOOKAHEAD
from hmg.paths import MAKE_STATE, ROOT, RunPaths, expert_reference, project_path
from hmg.processes import die_with_parent
from hmg.seeding import stream
from hmg.sim import clips, tracking
from hmg.sim.balance import Statics
from hmg.sim.expert import STEPPING_EXPERTS, Standing, SteppingConfig, build_standing
from hmg.sim.humanoid import Humanoid
from hmg.sim.quality import quality
from hmg.sim.tracking import Tracked, run_episode, track

log = logging.getLogger(__name__)
RSI_MIN_STEPS = 30
MAX_RESAMPLES = 4
SETS = ("small", "large")
# What the data depends on besides its parameters: the code of these packages and modules (the
# Makefile's data target lists the same; of the configuration the data section alone, and the window cache that
# training reads is not the data's).
GENERATING_CODE = (
    "hmg/config/data.py",
    "hmg/mocapact/dataset.py",
    "hmg/mocapact/h5.py",
    "hmg/mocapact/layout.py",
    "hmg/sim",
)


def prepare(h: Humanoid, statics: Statics, standing: Standing, behaviour: clips.Behaviour, clips_dir: Path) -> Tracked:
    """The tracked behaviour, from its saved reference if there is one, else built and saved with its
    dm_control mocap clip. A behaviour whose clean rollout falls is shrunk by 0.7 and rebuilt."""
    saved = expert_reference(clips_dir, behaviour.name)
    if saved.exists():
        return tracking.load(h, statics, standing, saved)
    resamples = 0
    while True:
        try:
            tracked = track(h, statics, standing, behaviour)
            why = None if tracking.clean_rollout_survives(h, tracked) else "clean expert rollout falls"
        except clips.InfeasibleBehaviour as e:
            why = str(e)
        if why is None:
            break
        if resamples == MAX_RESAMPLES:
            raise clips.InfeasibleBehaviour(f"{behaviour.name}: still infeasible after {resamples} resamples ({why})")
        resamples += 1
        log.warning("%s: %s; resampling at %.2f x amplitude", behaviour.name, why, behaviour.scale * 0.7)
        behaviour = clips.shrink(behaviour)
    tracked.resamples = resamples
    ref = tracked.expert.ref
    clips.write_mocap_file(
        clips_dir / f"{behaviour.name}.h5",
        {behaviour.name: clips.mocap_features(h, ref.qpos, ref.qvel)},
        attrs={behaviour.name: {"behaviour": behaviour.to_json()}},
    )
    with atomic_path(saved, keep_suffix=True) as tmp:
        np.savez(tmp, **ref.arrays(), behaviour=behaviour.to_json(), resamples=resamples)
    return tracked


def collect_set(h: Humanoid, tracked: Tracked, n_rollouts: int, noise: float, seed: int, set_id: int) -> dict:
    """Snippet name → S start-rollouts then R RSI-rollouts (S = R = n_rollouts)."""
    name, data = tracked.behaviour.name, h.new_data()
    snippets = {}
    for si, (s, e) in enumerate(clips.snippet_bounds(tracked.behaviour.n_frames)):
        min_steps = max(min(RSI_MIN_STEPS, e - s - REF_LOOKAHEAD) - 1, 0)
        episodes = []
        for i in range(2 * n_rollouts):
            rng = stream(seed, name, set_id, si, i)
            start = s if i < n_rollouts else int(rng.integers(s, max(e - REF_LOOKAHEAD - min_steps, s + 1)))
            ep = run_episode(h, tracked, start, max(e - REF_LOOKAHEAD - start, 1), noise, rng, data)
            ep.pop("survived_steps")
            episodes.append(ep)
        snippets[clips.snippet_name(name, s, e)] = episodes
    return snippets


# -- processes over clips -----------------------------------------------------------------------
_worker: dict = {}


# The numerics that make the data the same on every x86-64 machine (docs/expert.md, "Across machines"): left
# alone, OpenBLAS picks its kernels by the processor and numpy its float64 ufunc loops by the vector units, and
# a different last bit in the standing equilibrium or in the IK grows into other rollouts. Haswell's kernels
# run on every x86-64 processor with AVX2 and FMA; numpy's AVX2 loops likewise.
PORTABLE_NUMERICS = (
    {"OPENBLAS_CORETYPE": "Haswell", "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"}
    if platform.machine().lower() in ("x86_64", "amd64")
    else {}
)
# BLAS threads: one per clip worker (two processes' BLAS threads on two cores made the stepping expert's Riccati
# solves 3x slower); two for the standing gain, as it was computed when the committed study was built (the
# thread count changes its last bits; any fixed count would do, this one keeps the committed data).
WORKER_THREADS, STANDING_THREADS = 1, 2


@contextmanager
def _portable(threads: int) -> Iterator[None]:
    """The environment that processes started inside the block read at import: `PORTABLE_NUMERICS` and
    `threads` BLAS threads; this process's own environment is restored afterwards."""
    pinned = {**PORTABLE_NUMERICS, "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads)}
    before = {var: os.environ.get(var) for var in pinned}
    os.environ.update(pinned)
    try:
        yield
    finally:
        for var, value in before.items():
            if value is None:
                del os.environ[var]
            else:
                os.environ[var] = value


def _pool(workers: int, clips_dir: Path):
    """Worker processes sharing the standing equilibrium (cached in `clips_dir`), started fresh under the
    portable numerics, as is the one process that builds the standing: whatever this process has loaded,
    the data does not depend on the machine."""
    clips_dir.mkdir(parents=True, exist_ok=True)
    with _portable(STANDING_THREADS), mp.get_context("spawn").Pool(1, **die_with_parent()) as one:
        standing = one.apply(_standing, (clips_dir,))
    with _portable(WORKER_THREADS):
        return mp.get_context("spawn").Pool(max(1, workers), **die_with_parent(_init_worker, (standing,)))


def _standing(clips_dir: Path) -> Standing:
    return build_standing(Humanoid(), cache_dir=clips_dir)


def _init_worker(standing: Standing) -> None:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    h = Humanoid()
    _worker.update(h=h, statics=Statics(h), standing=standing)


def _clip_job(job: tuple[clips.Behaviour, DataConfig, RunPaths]) -> dict:
    behaviour, cfg, paths = job
    h, statics, standing = _worker["h"], _worker["statics"], _worker["standing"]
    tracked = prepare(h, statics, standing, behaviour, paths.clips)
    name = tracked.behaviour.name
    small, large = (paths.dataset(s) / f"{name}.hdf5" for s in SETS)
    if not (small.exists() and large.exists()):
        # Small is a nested subset of Large: the first S start- and S RSI-rollouts of each snippet.
        snippets = collect_set(h, tracked, cfg.large_rollouts, cfg.noise, cfg.seed, SETS.index("large"))
        n = cfg.small_rollouts
        nested = {k: eps[:n] + eps[cfg.large_rollouts : cfg.large_rollouts + n] for k, eps in snippets.items()}
        write_clip_file(small, nested, EMBEDDED_OBSERVABLES, n, n)
        write_clip_file(large, snippets, EMBEDDED_OBSERVABLES, cfg.large_rollouts, cfg.large_rollouts)
    row_file = paths.clips / f"{name}.quality.json"
    if row_file.exists():
        return json.loads(row_file.read_text())
    n_noisy = cfg.locomotion_quality_rollouts if tracked.behaviour.steps else cfg.quality_rollouts
    row = quality(h, tracked, n_noisy, cfg.noise, cfg.seed)
    write_json(row_file, row)
    return row


def _candidate_job(job: tuple[clips.Behaviour, DataConfig, SteppingConfig | None]) -> dict:
    behaviour, cfg, stepping = job
    h, statics, standing = _worker["h"], _worker["statics"], _worker["standing"]
    start = time.process_time()
    tracked = track(h, statics, standing, behaviour, stepping=stepping)
    built = time.process_time()
    row = quality(h, tracked, cfg.quality_rollouts, cfg.noise, cfg.seed)
    return {
        **row,
        "build_cpu_s": built - start,
        "rollout_cpu_s_per_10s": (time.process_time() - built) / (1 + cfg.quality_rollouts),
    }


def measure_candidates(
    cfg: DataConfig, families: tuple[str, ...], paths: RunPaths, expert: str = "shipped", progress: bool = True
) -> list[dict]:
    """Expert quality of families that a dataset does not (yet) ship: each behaviour's expert built
    as collection would (without resampling; stepping with the family's shipped expert, or with
    `STEPPING_EXPERTS[expert]` for every family) and measured as in the expert-quality table, with its
    CPU cost. Nothing is written to the datasets."""
    stepping = None if expert == "shipped" else STEPPING_EXPERTS[expert]
    jobs = [
        (clips.sample_behaviour(f, i, cfg.seed, cfg.duration[1]), cfg, stepping)
        for f in families
        for i in range(sum(cfg.per_family(f)))
    ]
    with _pool(cfg.workers, paths.clips) as pool:
        return list(tqdm(pool.imap(_candidate_job, jobs), total=len(jobs), desc="candidates", disable=not progress))


def fingerprint(cfg: DataConfig) -> str:
    """What the dataset depends on: its parameters (not the process count) and the generating code."""
    settings = {k: v for k, v in asdict(cfg).items() if k != "workers"}
    h = hashlib.sha1(json.dumps([settings, mujoco.__version__], sort_keys=True).encode())
    for path in generating_files():
        h.update(path.relative_to(ROOT).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def generating_files() -> list[Path]:
    """The source files of `GENERATING_CODE`, in a fixed order."""
    files = []
    for name in GENERATING_CODE:
        path = ROOT / name
        files += sorted(path.glob("*.py")) if path.is_dir() else [path]
    return files


def _stamp(paths: RunPaths, key: str, also: tuple[Path, ...] = ()) -> None:
    """Record the data's fingerprint. If it differs from the recorded one, first discard `also` and
    what was trained or evaluated on the old data (a finished training run is otherwise reused as is)."""
    stamp = paths.root / "DATA_FINGERPRINT"
    if stamp.exists() and stamp.read_text().strip() != key:
        stale = paths.made_from_data()
        log.warning(
            "%s: parameters, code or linked files changed since the data was made; discarding "
            "the old data and what was made from it (%s)",
            paths.root,
            ", ".join(d.name for d in (*also, *stale)),
        )
        for d in (*also, *stale):
            if d == paths.notebooks and d.is_dir():  # the make in progress keeps its plan
                for f in d.iterdir():
                    if not f.name.startswith(MAKE_STATE):
                        shutil.rmtree(f) if f.is_dir() else f.unlink()
            else:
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
        write_text(path, text + "\n")


def collect(cfg: DataConfig, paths: RunPaths, progress: bool = True) -> list[dict]:
    """Build the embedded Small and Large sets; returns one expert-quality row per clip."""
    train, val = clips.draw_catalogue(cfg)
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
        clips.write_splits(paths.dataset(s) / "clip_splits", [b.name for b in train], [b.name for b in val])
        write_dataset_metrics(paths.dataset(s))
    merge_mocap(paths.clips, [r["clip"] for r in rows])
    return rows


def merge_mocap(clips_dir: Path, names: list[str]) -> Path:
    """All clips in one dm_control mocap file, as `MultiClipMocapTracking` takes them."""
    out = clips_dir / "mocap.h5"
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        for name in names:
            with h5py.File(clips_dir / f"{name}.h5", "r") as g:
                g.copy(name, f)
    return out


def is_linked(paths: RunPaths, cfg: DataConfig) -> bool:
    """Whether a scale's data is MoCapAct data (or a stand-in of it): named by data.mocapact_dir, or linked
    by `make data MOCAPACT=DIR` (`link_mocapact`)."""
    return bool(cfg.mocapact_dir) or paths.dataset("large").is_symlink()


def link_mocapact(mocapact_dir: str | os.PathLike, paths: RunPaths) -> None:
    """Paper scale: point runs/<scale>/data/{small,large} at the real MoCapAct rollout directories (or a
    stand-in of them). The data's fingerprint is the clip files' names and sizes: linking other files
    discards what was trained or evaluated on the previous ones."""
    sources = {s: project_path(mocapact_dir).resolve() / s for s in SETS}
    listing = [(s, p.name, p.stat().st_size) for s in SETS for p in clip_files(sources[s])]  # clear error if none
    _stamp(paths, hashlib.sha1(json.dumps(listing).encode()).hexdigest()[:16])
    paths.data.mkdir(parents=True, exist_ok=True)
    for s, source in sources.items():
        link = paths.dataset(s)
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(source, target_is_directory=True)
        print(f"{link} -> {source}")
