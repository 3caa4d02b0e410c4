"""A MoCapAct-layout rollout directory (ours, 237 columns, or the released 2868-column one) for the GPT.

Describes clips, snippets and episodes from the metric arrays (as MoCapAct's `ExpertDataset` does),
reads `clip_splits/`-style split files, enumerates 32-step windows (§3.6), and builds a compact float32
window cache so that training never reads HDF5 in its hot loop. Torch-free on purpose.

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

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hmg import h5layout as h5
from hmg.h5layout import DataError
from hmg.layout import ACT_DIM, CONTEXT, GPT_OBSERVABLES, OBS_DIM

METRICS_FILE = "dataset_metrics.npz"
CACHE_FORMAT = 2  # 2: fractions counted over S+R
MAX_CLIP_LEN, UPSAMPLING_MULTIPLIER = 210, 10  # MoCapAct's clip-length up-sampling constants


@dataclass(frozen=True)
class SnippetInfo:
    name: str
    start: int
    end: int
    n_start: int
    lengths: tuple[int, ...]  # T of each episode: n_start start-rollouts, then the RSI rollouts

    @property
    def n_rsi(self) -> int:
        return len(self.lengths) - self.n_start

    @property
    def upsampling_weight(self) -> int:
        """How often each window is repeated under MoCapAct's `--clip_len_upsampling`."""
        return int(MAX_CLIP_LEN / (self.end - self.start) * UPSAMPLING_MULTIPLIER)

    def episodes(self, fraction: float = 1.0) -> list[int]:
        """round(fraction · (S+R)) rollouts (at least one), shared between the first start-rollouts and
        the first RSI rollouts in proportion S : R. Counting over S+R keeps the ablation's ¼ and ½
        distinct even for S = R = 2 (1 and 2 rollouts), where per-kind rounding would give 1+1 for both."""
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction is {fraction}, expected 0 < fraction <= 1")
        total = self.n_start + self.n_rsi
        half_up = lambda x: math.floor(round(x, 9) + 0.5)  # noqa: E731 - round: 0.1·30 is 3.0000000000000004
        keep = max(1, half_up(fraction * total))
        n_start = min(self.n_start, max(1 if self.n_start else 0, half_up(keep * self.n_start / total)))
        n_rsi = min(self.n_rsi, keep - n_start)
        return list(range(n_start)) + list(range(self.n_start, self.n_start + n_rsi))


@dataclass(frozen=True)
class ClipInfo:
    clip_id: str
    path: Path
    proprio_dim: int | None  # width of `proprioceptive`; None when episodes were not checked
    snippets: tuple[SnippetInfo, ...]


def n_windows(length: int) -> int:
    """Start indices s ∈ [0, T−32] of an episode with T actions (none when T < 32)."""
    return max(length - CONTEXT + 1, 0)


def clip_files(data_dir: str | Path) -> list[Path]:
    """The `*.hdf5` clip files of a directory (a `.hdf5.tmp` is a write in progress, never listed)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DataError(f"{data_dir}: directory does not exist, expected MoCapAct rollout files <clip_id>.hdf5")
    files = sorted(p for p in data_dir.glob("*.hdf5") if p.is_file())
    if not files:
        raise DataError(f"{data_dir}: no *.hdf5 clip files, expected MoCapAct rollout files <clip_id>.hdf5")
    return files


def describe_clip(path: str | Path, check_episodes: bool = True) -> ClipInfo:
    """Snippets and episode lengths of one clip file; with `check_episodes`, also every episode's
    dataset shapes (metadata only, no array data read)."""
    path = Path(path)
    with h5.open_clip(path) as f:
        n_start, n_rsi = h5.rollout_counts(f, path)
        columns = h5.read_gpt_columns(f, path)
        snippets, widths = [], set()
        for name in h5.snippet_names(f, path):
            lengths = h5.episode_lengths(f, path, name, n_start, n_rsi)
            if check_episodes:
                widths |= {h5.check_episode(f, path, name, i, T, columns) for i, T in enumerate(lengths)}
            start, end = h5.parse_snippet(name, path.stem)
            snippets.append(SnippetInfo(name, start, end, n_start, tuple(int(T) for T in lengths)))
    if len(widths) > 1:
        raise DataError(f"{path}: episodes have proprioceptive widths {sorted(widths)}, expected one width")
    return ClipInfo(path.stem, path, widths.pop() if widths else None, tuple(snippets))


def describe(data_dir: str | Path, clips: list[str] | None = None, check_episodes: bool = True) -> list[ClipInfo]:
    """Describe the given clips (default: every clip file in `data_dir`)."""
    paths = clip_files(data_dir) if clips is None else [Path(data_dir) / f"{c}.hdf5" for c in clips]
    return [describe_clip(p, check_episodes) for p in paths]


def clip_frames(data_dir: str | Path, clips: list[str] | None = None) -> dict[str, int]:
    """Clip id -> number of frames of its clip (the last snippet's end frame + 1)."""
    return {c.clip_id: max(s.end for s in c.snippets) + 1 for c in describe(data_dir, clips, check_episodes=False)}


def read_episode(path: str | Path, snippet: str, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """Raw GPT observations (T+1, 206) and mean actions (T, 56), float32, of `<snippet>/<episode>`,
    columns chosen through the file's own `observable_indices` (so any layout works)."""
    with h5.open_clip(path) as f:
        n_start, n_rsi = h5.rollout_counts(f, path)
        lengths = h5.episode_lengths(f, path, snippet, n_start, n_rsi)
        if not 0 <= episode < len(lengths):
            raise h5.bad(path, f"{snippet}/{episode}", f"does not exist, expected 0 <= episode < {len(lengths)}")
        return h5.read_episode_arrays(f, path, snippet, episode, int(lengths[episode]), h5.read_gpt_columns(f, path))


def read_split(data_dir: str | Path, split: str, splits_dir: str | Path | None = None) -> list[str]:
    """Clip ids of `<split>_clips.txt`, from `<data_dir>/clip_splits/` if it has one, else `splits_dir`.

    One id per line; blank lines are skipped and the last line counts without a final newline (unlike
    MoCapAct's shell loop). Every clip must have a file in `data_dir`.
    """
    candidates = [Path(data_dir) / "clip_splits"] + ([Path(splits_dir)] if splits_dir is not None else [])
    found = [d / f"{split}_clips.txt" for d in candidates if (d / f"{split}_clips.txt").is_file()]
    if not found:
        raise DataError(f"{split}_clips.txt: not found in {', '.join(map(str, candidates))}, expected a split file")
    split_file = found[0]
    clips = [line.strip() for line in split_file.read_text().splitlines() if line.strip()]
    if not clips or len(set(clips)) != len(clips):
        raise DataError(f"{split_file}: expected distinct clip ids, one per line, got {len(clips)} lines "
                        f"with {len(set(clips))} distinct")
    for clip in clips:
        if not (Path(data_dir) / f"{clip}.hdf5").is_file():
            raise DataError(f"{split_file}: names clip '{clip}', but {Path(data_dir) / clip}.hdf5 does not exist")
    return clips


def summary(infos: list[ClipInfo]) -> dict:
    """Counts of a described dataset; `windows` are 32-step windows without up-sampling."""
    lengths = [T for c in infos for s in c.snippets for T in s.lengths]
    return {"clips": len(infos), "snippets": sum(len(c.snippets) for c in infos), "episodes": len(lengths),
            "transitions": int(sum(lengths)), "windows": int(sum(n_windows(T) for T in lengths)),
            "obs_dim": OBS_DIM, "act_dim": ACT_DIM,
            "proprio_dims": sorted({c.proprio_dim for c in infos if c.proprio_dim is not None})}


# ------------------------------------------------------------------------------------------ cache


def _cache_key(data_dir: Path, clips: list[str], fraction: float) -> str:
    files = [(c, (p := data_dir / f"{c}.hdf5").stat().st_size, p.stat().st_mtime_ns) for c in clips]
    inputs = {"format": CACHE_FORMAT, "data_dir": str(data_dir.resolve()), "fraction": fraction,
              "context": CONTEXT, "observables": GPT_OBSERVABLES, "files": files}
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def build_cache(data_dir: str | Path, cache_dir: str | Path, clips: list[str] | None = None,
                fraction: float = 1.0, progress: bool = True) -> Path:
    """Build (or reuse) the window cache of `clips` (default: all) at `fraction`; return its directory.

    The directory is `cache_dir/windows-<key>`, the key hashing the inputs (including each file's size
    and mtime, so rewritten data gets a new cache). NaN/inf in the GPT columns or labels fail here.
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
                    obs[obs_offset[e]:obs_offset[e] + len(o)], act[act_offset[e]:act_offset[e] + len(a)] = o, a
                    e += 1
        obs.flush(), act.flush()
        del obs, act
        window_episode = np.repeat(np.arange(len(length), dtype=np.int32), [n_windows(T) for T in length])
        window_start = np.concatenate([np.arange(n_windows(T), dtype=np.int32) for T in length])
        np.savez(tmp / "index.npz", episode_obs_offset=obs_offset, episode_act_offset=act_offset,
                 episode_length=length,
                 episode_snippet=np.array([n for n, _ in episodes], dtype=np.int32),
                 episode_number=np.array([i for _, i in episodes], dtype=np.int32),
                 snippet_clip=np.array([ci for ci, _ in snippets], dtype=np.int32),
                 snippet_weight=np.array([s.upsampling_weight for _, s in snippets], dtype=np.int64),
                 window_episode=window_episode, window_start=window_start)
        meta = {"key": key, "format": CACHE_FORMAT, "data_dir": str(data_dir.resolve()), "fraction": fraction,
                "clips": clips, "snippets": [s.name for _, s in snippets], "episodes": len(length),
                "obs_rows": int((length + 1).sum()), "windows": len(window_episode)}
        (tmp / "meta.json").write_text(json.dumps(meta))
        try:
            tmp.rename(final)
        except OSError:  # built concurrently, or a stale incomplete directory: keep a complete one
            if not (final / "meta.json").is_file():
                shutil.rmtree(final, ignore_errors=True)
                tmp.rename(final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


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
        except (OSError, ValueError, KeyError, EOFError) as e:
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
        moments.add(obs[start:start + (1 << 16)])
    return tuple(a.astype(np.float32) for a in moments.mean_var())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hmg.data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    inspect = sub.add_parser("inspect", help="count clips, snippets, episodes, transitions and windows")
    inspect.add_argument("data_dir")
    inspect.add_argument("--json", action="store_true", help="print one JSON line")
    args = parser.parse_args(argv)
    try:
        info = summary(describe(args.data_dir))
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info))
    else:
        print(f"{args.data_dir}: {info['clips']} clips, {info['snippets']} snippets, {info['episodes']} episodes, "
              f"{info['transitions']} transitions, {info['windows']} windows of {CONTEXT} steps; "
              f"obs {info['obs_dim']} of proprio {info['proprio_dims']}, act {info['act_dim']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
