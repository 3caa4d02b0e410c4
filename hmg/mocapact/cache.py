"""The window cache: a compact float32 copy of a rollout directory's GPT observations and labels, so
that training never reads HDF5 in its hot loop, and the 32-step windows served from it.

Cache format (one directory `windows-<key>` per set of inputs, written as a tmp dir then renamed):
* `obs.npy` float32 (Σ(T+1), D): GPT observations, raw, every kept episode's T+1 rows back to back, the
  columns of one observation set (D = 206 in `full`; hmg.mocapact.observations).
* `mean_actions.npy` float32 (ΣT, 56): the labels, T rows per episode.
* `index.npz`: per episode `episode_obs_offset`, `episode_act_offset`, `episode_length` (int64),
  `episode_snippet`, `episode_number` (int32, the `<snippet>/<i>` group); per snippet `snippet_clip`
  (int32), `snippet_weight` (int64, clip-length up-sampling weight); per window `window_episode`
  (int32) and `window_start` (int32).
* `meta.json`: the key (hash of the inputs, the set's observables among them), the inputs, clip ids,
  snippet names and counts, and the build's throughput: `input_bytes`, `seconds`, `workers` (not part of the key).

The build holds a few episodes per process whatever the input size: each episode's rows go to their
precomputed offsets by positioned writes, and the per-window index is written in chunks.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import pickle
import shutil
import time
import zipfile
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from tqdm import tqdm

from hmg.io import reclaim_temporaries, temporary_sibling
from hmg.mocapact import h5
from hmg.mocapact import observations as obs_sets
from hmg.mocapact.dataset import clip_files, describe, describe_clip, kept_episodes
from hmg.mocapact.h5 import METRICS_FILE, DataError
from hmg.mocapact.layout import ACT_DIM, CONTEXT
from hmg.processes import die_with_parent

CACHE_FORMAT = 2  # 2: fractions counted over S+R
FLOAT32 = np.dtype(np.float32)
WINDOW_CHUNK = 4096  # episodes per chunk of the per-window index (a few MB of it in memory at a time)
log = logging.getLogger(__name__)


def _cache_key(data_dir: Path, clips: list[str], fraction: float, observations: str) -> str:
    files = [(c, (p := data_dir / f"{c}.hdf5").stat().st_size, p.stat().st_mtime_ns) for c in clips]
    inputs = {
        "format": CACHE_FORMAT,
        "data_dir": str(data_dir.resolve()),
        "fraction": fraction,
        "context": CONTEXT,
        "observables": obs_sets.observables(observations),
        "files": files,
    }
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class _ClipTask:
    """One clip file's share of a build: its kept episodes and the rows they go to."""

    path: Path
    obs_file: Path
    act_file: Path
    obs_start: int
    """Byte offset of row 0 in `obs_file` (after the .npy header); `act_start` likewise."""
    act_start: int
    kept: np.ndarray
    """The observation set's columns of the GPT's 206."""
    snippets: tuple[str, ...]
    """The clip's snippet names; then one entry per kept episode in the arrays below."""
    snippet: np.ndarray
    """Index into `snippets`."""
    number: np.ndarray
    """The episode's group `<snippet>/<number>`."""
    length: np.ndarray
    """Its number of actions T."""
    obs_row: np.ndarray
    """Its first row in `obs_file`; `act_row` in `act_file`."""
    act_row: np.ndarray


def _preallocate(path: Path, rows: int, width: int) -> int:
    """A float32 (rows, width) .npy with the header np.save writes and its data not yet written (a sparse
    file); returns the data's byte offset."""
    header = {"descr": np.lib.format.dtype_to_descr(FLOAT32), "fortran_order": False, "shape": (rows, width)}
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        start = fh.tell()
        fh.truncate(start + rows * width * FLOAT32.itemsize)
    return start


def _pwrite(fd: int, rows: np.ndarray, offset: int) -> None:
    """Write `rows` at byte `offset`: a positioned write leaves nothing in this process's memory, where a
    memory map's dirty pages would count towards its RSS and grow with the output."""
    view = memoryview(np.ascontiguousarray(rows)).cast("B")
    while view:
        written = os.pwrite(fd, view, offset)
        view, offset = view[written:], offset + written


def _copy_clip(task: _ClipTask) -> int:
    """Copy one clip file's kept episodes into the cache's arrays; return the bytes read: the sizes of their
    `proprioceptive` (every column is read) and `mean_actions` datasets."""
    read, obs_fd, act_fd = 0, os.open(task.obs_file, os.O_WRONLY), os.open(task.act_file, os.O_WRONLY)
    try:
        with h5.open_clip(task.path) as f:
            columns = h5.read_gpt_columns(f, task.path)
            for n, i, T, obs_row, act_row in zip(task.snippet, task.number, task.length, task.obs_row, task.act_row):
                snippet, i, T = task.snippets[n], int(i), int(T)
                datasets = h5.episode_datasets(f, task.path, snippet, i, T, columns)
                obs, act = h5.read_episode_values(task.path, snippet, i, T, columns, datasets)
                if len(task.kept) != obs.shape[1]:  # the full set keeps every column: no copy
                    obs = obs[:, task.kept]
                _pwrite(obs_fd, obs, task.obs_start + int(obs_row) * obs.shape[1] * FLOAT32.itemsize)
                _pwrite(act_fd, act, task.act_start + int(act_row) * ACT_DIM * FLOAT32.itemsize)
                read += sum(d.nbytes for d in datasets)
    finally:
        os.close(obs_fd)
        os.close(act_fd)
    return read


def _window_chunks(counts: np.ndarray, starts: bool) -> Iterator[np.ndarray]:
    """Per window, a chunk of episodes at a time: its episode, or (`starts`) its start step."""
    for first in range(0, len(counts), WINDOW_CHUNK):
        c = counts[first : first + WINDOW_CHUNK]
        if starts:
            yield np.arange(c.sum(), dtype=np.int32) - np.repeat((np.cumsum(c) - c).astype(np.int32), c)
        else:
            yield np.repeat(np.arange(first, first + len(c), dtype=np.int32), c)


def _write_npz(path: Path, entries: dict[str, tuple[np.dtype, int, Iterable[np.ndarray]]]) -> None:
    """What np.savez writes (one uncompressed .npy per name, the same bytes), each 1-D entry (dtype, length,
    chunks) written chunk by chunk."""
    with zipfile.ZipFile(path, "w", allowZip64=True) as z:
        for name, (dtype, n, chunks) in entries.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as fh:
                header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": (n,)}
                np.lib.format.write_array_header_1_0(fh, header)
                for chunk in chunks:
                    fh.write(np.ascontiguousarray(chunk, dtype))


def _figure(x: float) -> str:
    """Three significant figures, all digits from 1000 on (never an exponent there)."""
    return f"{x:.3g}" if x < 1000 else f"{x:.0f}"


def _whole(a: np.ndarray) -> tuple[np.dtype, int, tuple[np.ndarray]]:
    """A whole array as a `_write_npz` entry."""
    return a.dtype, len(a), (a,)


def build_cache(
    data_dir: str | Path,
    cache_dir: str | Path,
    clips: list[str] | None = None,
    fraction: float = 1.0,
    progress: bool = True,
    made: list[Path] | None = None,
    workers: int = 1,
    observations: str = obs_sets.FULL,
) -> Path:
    """Build (or reuse) the window cache of `clips` (default: all) at `fraction`, with the columns of an
    observation set (hmg.mocapact.observations); return its directory.

    The directory is `cache_dir/windows-<key>`, the key hashing the inputs (including each file's size
    and mtime, so rewritten data gets a new cache). `workers` processes copy whole clip files, each
    episode to its precomputed rows, so the cache is the same file for any number of them. NaN/inf in the
    GPT columns or labels fail here, naming the first bad file in clip order, and leave nothing behind.
    `made` collects the directories this call created (`remove_made` undoes them).
    """
    if workers < 1:
        raise ValueError(f"workers: {workers}, expected >= 1")
    t0 = time.perf_counter()
    data_dir, cache_dir = Path(data_dir), Path(cache_dir)
    reclaim_temporaries(cache_dir)  # a killed build's, even where another build finished the cache
    infos = describe(data_dir, clips, check_episodes=False)
    clips = [c.clip_id for c in infos]
    key = _cache_key(data_dir, clips, fraction, observations)
    final = cache_dir / f"windows-{key}"
    if (final / "meta.json").is_file() and json.loads((final / "meta.json").read_text())["key"] == key:
        return final
    snippets = [s for c in infos for s in c.snippets]
    snippet_clip = np.repeat(np.arange(len(infos), dtype=np.int32), [len(c.snippets) for c in infos])
    kept = [np.array(k, dtype=np.int32) for k in kept_episodes(snippets, fraction)]
    episode_snippet = np.repeat(np.arange(len(snippets), dtype=np.int32), [len(k) for k in kept])
    episode_number = np.concatenate(kept)
    length = np.concatenate([np.array(s.lengths, dtype=np.int64)[k] for s, k in zip(snippets, kept)])
    obs_offset, act_offset = np.cumsum(length + 1) - (length + 1), np.cumsum(length) - length
    windows = np.maximum(length - (CONTEXT - 1), 0)  # n_windows of each episode
    created = [p for p in reversed([cache_dir, *cache_dir.parents]) if not p.exists()]
    if made is not None:
        made.extend(created)
    cache_dir.mkdir(parents=True, exist_ok=True)
    try:
        with temporary_sibling(final) as tmp:  # a dead build's temporary is reclaimed first
            tmp.mkdir()
            kept = obs_sets.columns(observations)
            obs_start = _preallocate(tmp / "obs.npy", int(length.sum() + len(length)), len(kept))
            act_start = _preallocate(tmp / "mean_actions.npy", int(length.sum()), ACT_DIM)
            bounds = np.searchsorted(snippet_clip[episode_snippet], np.arange(len(infos) + 1))  # episodes by clip
            local = episode_snippet - np.searchsorted(snippet_clip, snippet_clip)[episode_snippet]  # snippet in clip
            tasks = [
                _ClipTask(
                    c.path,
                    tmp / "obs.npy",
                    tmp / "mean_actions.npy",
                    obs_start,
                    act_start,
                    kept,
                    tuple(s.name for s in c.snippets),
                    *(a[lo:hi] for a in (local, episode_number, length, obs_offset, act_offset)),
                )
                for c, lo, hi in zip(infos, bounds, bounds[1:])
            ]
            workers = min(workers, len(tasks))
            with ExitStack() as stack:  # in clip order, so the first bad file is the one reported
                if workers == 1:
                    copied = map(_copy_clip, tasks)
                else:  # leaving the block on an error stops every worker
                    copied = stack.enter_context(mp.get_context("fork").Pool(workers, **die_with_parent())).imap(
                        _copy_clip, tasks
                    )
                input_bytes = sum(
                    tqdm(copied, total=len(tasks), desc="window cache", unit="clip", disable=not progress)
                )
            _write_npz(
                tmp / "index.npz",
                {
                    "episode_obs_offset": _whole(obs_offset),
                    "episode_act_offset": _whole(act_offset),
                    "episode_length": _whole(length),
                    "episode_snippet": _whole(episode_snippet),
                    "episode_number": _whole(episode_number),
                    "snippet_clip": _whole(snippet_clip),
                    "snippet_weight": _whole(np.array([s.upsampling_weight for s in snippets], dtype=np.int64)),
                    "window_episode": (np.int32, int(windows.sum()), _window_chunks(windows, starts=False)),
                    "window_start": (np.int32, int(windows.sum()), _window_chunks(windows, starts=True)),
                },
            )
            seconds = time.perf_counter() - t0
            meta = {
                "key": key,
                "format": CACHE_FORMAT,
                "data_dir": str(data_dir.resolve()),
                "fraction": fraction,
                "observations": observations,
                "clips": clips,
                "snippets": [s.name for s in snippets],
                "episodes": len(length),
                "obs_rows": int(length.sum() + len(length)),
                "windows": int(windows.sum()),
                "input_bytes": int(input_bytes),
                "seconds": round(seconds, 3),
                "workers": workers,
            }
            (tmp / "meta.json").write_text(json.dumps(meta))
            try:
                tmp.rename(final)
            except OSError:  # built concurrently, or a stale incomplete directory: keep a complete one
                if not (final / "meta.json").is_file():
                    shutil.rmtree(final, ignore_errors=True)
                    tmp.rename(final)
            if made is not None:
                made.append(final)
    except BaseException:
        remove_made(created)  # a failed first build leaves nothing behind
        raise
    gb = input_bytes / 1e9
    log.info(
        f"window cache: {_figure(gb)} GB of HDF5 in {_figure(seconds)} s ({_figure(gb / max(seconds, 1e-9))} GB/s, "
        f"{workers} worker{'s' if workers > 1 else ''})"
    )
    return final


def remove_made(made: list[Path]) -> None:
    """Undo what `build_cache` calls created: their window caches, then the directories they made, where
    nothing else has come into them since."""
    for path in reversed(made):
        if path.name.startswith("windows-"):
            shutil.rmtree(path, ignore_errors=True)
        elif path.is_dir() and not any(path.iterdir()):
            path.rmdir()


class WindowDataset:
    """32-step windows of a cache by integer index, fetched in batches by numpy fancy indexing.

    `target='actions'`: (obs[s:s+32], mean_actions[s:s+32]); `target='next_obs'`: (obs[s:s+32],
    obs[s+1:s+33]) for observation pretraining (same start set, since an episode has T+1 rows).
    `upsample=True` repeats each window by its snippet's clip-length weight (train only).
    """

    def __init__(self, cache: str | Path, target: str = "actions", upsample: bool = False) -> None:
        if target not in ("actions", "next_obs"):
            raise ValueError(f"target is {target!r}, expected 'actions' or 'next_obs'")
        self.cache = cache = Path(cache)
        self.meta = json.loads((cache / "meta.json").read_text())
        index = dict(np.load(cache / "index.npz"))
        self.obs = np.load(cache / "obs.npy", mmap_mode="r")
        self.mean_actions = np.load(cache / "mean_actions.npy", mmap_mode="r")
        self.target, self.index = target, index
        self.observations = self.meta.get("observations", obs_sets.FULL)
        """The observation set of its columns (hmg.mocapact.observations)."""
        episode, start = index["window_episode"], index["window_start"].astype(np.int64)
        self.obs_rows = index["episode_obs_offset"][episode] + start
        self.act_rows = index["episode_act_offset"][episode] + start
        weights = index["snippet_weight"][index["episode_snippet"][episode]]
        self.cum_weights = np.cumsum(weights) if upsample else None
        self._steps = np.arange(CONTEXT)

    @property
    def n_windows(self) -> int:
        return len(self.obs_rows)

    def __len__(self) -> int:
        return int(self.cum_weights[-1]) if self.cum_weights is not None and self.n_windows else self.n_windows

    def window_ids(self, indices: np.ndarray) -> np.ndarray:
        """Window of each dataset index (identity unless up-sampled)."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= len(self)):
            raise IndexError(f"window index out of range [0, {len(self)})")
        return indices if self.cum_weights is None else np.searchsorted(self.cum_weights, indices, side="right")

    def batch(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(obs [B, 32, D], target [B, 32, 56 or D]) float32 for an index array (D: the set's dims, 206 in full)."""
        w = self.window_ids(indices)
        rows = self.obs_rows[w][:, None] + self._steps
        if self.target == "next_obs":
            return np.asarray(self.obs[rows]), np.asarray(self.obs[rows + 1])
        return np.asarray(self.obs[rows]), np.asarray(self.mean_actions[self.act_rows[w][:, None] + self._steps])

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        obs, target = self.batch(np.array([i]))
        return obs[0], target[0]


def normalisation_stats(
    data_dir: str | Path, cache: str | Path | None = None, observations: str = obs_sets.FULL
) -> tuple[np.ndarray, np.ndarray]:
    """float32 mean and variance of an observation set's dims (206 in full): `dataset_metrics.npz` selected
    by the GPT columns of the first clip file, or, without that file, computed over the cache's observation
    rows (the cache must hold the same set)."""
    metrics = Path(data_dir) / METRICS_FILE
    if metrics.is_file():
        first = clip_files(data_dir)[0]
        with h5.open_clip(first) as f:
            columns = h5.read_gpt_columns(f, first)
        info = describe_clip(first)
        try:
            with np.load(metrics, allow_pickle=True) as z:
                stats = [np.asarray(z[k], dtype=np.float64) for k in ("proprio_mean", "proprio_var")]
        except (OSError, ValueError, KeyError, EOFError, pickle.UnpicklingError) as e:
            raise DataError(f"{metrics}: cannot read 'proprio_mean'/'proprio_var', expected an npz: {e}") from e
        for key, a in zip(("proprio_mean", "proprio_var"), stats):
            if a.shape != (info.proprio_dim,):
                raise h5.bad(metrics, key, f"has shape {a.shape}, expected ({info.proprio_dim},) as in {first}")
            h5.check_finite(a[columns], metrics, key)
        kept = columns[obs_sets.columns(observations)]
        return stats[0][kept].astype(np.float32), stats[1][kept].astype(np.float32)
    if cache is None:
        raise DataError(f"{metrics}: file does not exist and no cache was given to compute the stats from")
    held = json.loads((Path(cache) / "meta.json").read_text()).get("observations", obs_sets.FULL)
    obs_sets.check_same_set(observations, held, "normalisation statistics", str(cache))
    moments, obs = h5.Moments(), np.load(Path(cache) / "obs.npy", mmap_mode="r")
    for start in range(0, len(obs), 1 << 16):
        moments.add(obs[start : start + (1 << 16)])
    return tuple(a.astype(np.float32) for a in moments.mean_var())
