"""The window cache: a compact float32 copy of a rollout directory's GPT observations and labels, so
that training never reads HDF5 in its hot loop, and the 32-step windows served from it.

Cache format (one directory `windows-<key>` per set of inputs, written as a tmp dir then renamed):
* `obs.npy` float32 (Σ(T+1), 206): GPT observations, raw, every kept episode's T+1 rows back to back.
* `mean_actions.npy` float32 (ΣT, 56): the labels, T rows per episode.
* `index.npz`: per episode `episode_obs_offset`, `episode_act_offset`, `episode_length` (int64),
  `episode_snippet`, `episode_number` (int32, the `<snippet>/<i>` group); per snippet `snippet_clip`
  (int32), `snippet_weight` (int64, clip-length up-sampling weight); per window `window_episode`
  (int32) and `window_start` (int32).
* `meta.json`: the key (hash of the inputs), the inputs, clip ids, snippet names and counts.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hmg.mocapact import h5
from hmg.mocapact.dataset import clip_files, describe, describe_clip, n_windows
from hmg.mocapact.h5 import METRICS_FILE, DataError
from hmg.mocapact.layout import ACT_DIM, CONTEXT, GPT_OBSERVABLES, OBS_DIM

CACHE_FORMAT = 2  # 2: fractions counted over S+R


def _cache_key(data_dir: Path, clips: list[str], fraction: float) -> str:
    files = [(c, (p := data_dir / f"{c}.hdf5").stat().st_size, p.stat().st_mtime_ns) for c in clips]
    inputs = {
        "format": CACHE_FORMAT,
        "data_dir": str(data_dir.resolve()),
        "fraction": fraction,
        "context": CONTEXT,
        "observables": GPT_OBSERVABLES,
        "files": files,
    }
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def build_cache(
    data_dir: str | Path,
    cache_dir: str | Path,
    clips: list[str] | None = None,
    fraction: float = 1.0,
    progress: bool = True,
    made: list[Path] | None = None,
) -> Path:
    """Build (or reuse) the window cache of `clips` (default: all) at `fraction`; return its directory.

    The directory is `cache_dir/windows-<key>`, the key hashing the inputs (including each file's size
    and mtime, so rewritten data gets a new cache). NaN/inf in the GPT columns or labels fail here, and
    leave nothing behind. `made` collects the directories this call created (`remove_made` undoes them).
    """
    data_dir, cache_dir = Path(data_dir), Path(cache_dir)
    infos = describe(data_dir, clips, check_episodes=False)
    clips = [c.clip_id for c in infos]
    key = _cache_key(data_dir, clips, fraction)
    final = cache_dir / f"windows-{key}"
    if (final / "meta.json").is_file() and json.loads((final / "meta.json").read_text())["key"] == key:
        return final
    snippets = [(ci, s) for ci, c in enumerate(infos) for s in c.snippets]
    episodes = [(n, i) for n, (_, s) in enumerate(snippets) for i in s.episodes(fraction)]  # (snippet, i)
    length = np.array([snippets[n][1].lengths[i] for n, i in episodes], dtype=np.int64)
    obs_offset = np.concatenate([[0], np.cumsum(length + 1)[:-1]]).astype(np.int64)
    act_offset = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64)
    created = [p for p in reversed([cache_dir, *cache_dir.parents]) if not p.exists()]
    if made is not None:
        made.extend(created)
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = cache_dir / f".tmp-windows-{key}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        obs = np.lib.format.open_memmap(tmp / "obs.npy", "w+", np.float32, (int((length + 1).sum()), OBS_DIM))
        act = np.lib.format.open_memmap(tmp / "mean_actions.npy", "w+", np.float32, (int(length.sum()), ACT_DIM))
        e = 0  # episodes are grouped by clip, in clip order
        for ci, c in enumerate(tqdm(infos, desc="window cache", unit="clip", disable=not progress)):
            with h5.open_clip(c.path) as f:
                columns = h5.read_gpt_columns(f, c.path)
                while e < len(episodes) and snippets[episodes[e][0]][0] == ci:
                    snippet, i = snippets[episodes[e][0]][1], episodes[e][1]
                    o, a = h5.read_episode_arrays(f, c.path, snippet.name, i, int(length[e]), columns)
                    obs[obs_offset[e] : obs_offset[e] + len(o)], act[act_offset[e] : act_offset[e] + len(a)] = o, a
                    e += 1
        obs.flush(), act.flush()
        del obs, act
        window_episode = np.repeat(np.arange(len(length), dtype=np.int32), [n_windows(T) for T in length])
        window_start = np.concatenate([np.arange(n_windows(T), dtype=np.int32) for T in length])
        np.savez(
            tmp / "index.npz",
            episode_obs_offset=obs_offset,
            episode_act_offset=act_offset,
            episode_length=length,
            episode_snippet=np.array([n for n, _ in episodes], dtype=np.int32),
            episode_number=np.array([i for _, i in episodes], dtype=np.int32),
            snippet_clip=np.array([ci for ci, _ in snippets], dtype=np.int32),
            snippet_weight=np.array([s.upsampling_weight for _, s in snippets], dtype=np.int64),
            window_episode=window_episode,
            window_start=window_start,
        )
        meta = {
            "key": key,
            "format": CACHE_FORMAT,
            "data_dir": str(data_dir.resolve()),
            "fraction": fraction,
            "clips": clips,
            "snippets": [s.name for _, s in snippets],
            "episodes": len(length),
            "obs_rows": int((length + 1).sum()),
            "windows": len(window_episode),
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
        shutil.rmtree(tmp, ignore_errors=True)
        remove_made(created)  # a failed first build leaves nothing behind
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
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
        cache = Path(cache)
        self.meta = json.loads((cache / "meta.json").read_text())
        index = dict(np.load(cache / "index.npz"))
        self.obs = np.load(cache / "obs.npy", mmap_mode="r")
        self.mean_actions = np.load(cache / "mean_actions.npy", mmap_mode="r")
        self.target, self.index = target, index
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
        """(obs [B, 32, 206], target [B, 32, 56 or 206]) float32 for an index array."""
        w = self.window_ids(indices)
        rows = self.obs_rows[w][:, None] + self._steps
        if self.target == "next_obs":
            return np.asarray(self.obs[rows]), np.asarray(self.obs[rows + 1])
        return np.asarray(self.obs[rows]), np.asarray(self.mean_actions[self.act_rows[w][:, None] + self._steps])

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        obs, target = self.batch(np.array([i]))
        return obs[0], target[0]


def normalisation_stats(data_dir: str | Path, cache: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """float32 (206,) mean and variance of the GPT dims: `dataset_metrics.npz` selected by the GPT
    columns of the first clip file, or, without that file, computed over the cache's observation rows."""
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
        return stats[0][columns].astype(np.float32), stats[1][columns].astype(np.float32)
    if cache is None:
        raise DataError(f"{metrics}: file does not exist and no cache was given to compute the stats from")
    moments, obs = h5.Moments(), np.load(Path(cache) / "obs.npy", mmap_mode="r")
    for start in range(0, len(obs), 1 << 16):
        moments.add(obs[start : start + (1 << 16)])
    return tuple(a.astype(np.float32) for a in moments.mean_var())
