"""A MoCapAct-layout rollout directory (ours, 237 columns, or the released 2868-column one) for the GPT.

Describes clips, snippets and episodes from the metric arrays (as MoCapAct's `ExpertDataset` does),
reads `clip_splits/`-style split files and counts 32-step windows (docs/mocapact-layout.md).
Torch-free on purpose.
"""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmg.mocapact import h5
from hmg.mocapact.h5 import DataError
from hmg.mocapact.layout import ACT_DIM, CONTEXT, OBS_DIM, SNIPPET_MAX
from hmg.processes import die_with_parent

UPSAMPLING_MULTIPLIER = 10  # MoCapAct's clip-length up-sampling: int(SNIPPET_MAX / length x 10)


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
        return int(SNIPPET_MAX / (self.end - self.start) * UPSAMPLING_MULTIPLIER)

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


def kept_episodes(snippets: list[SnippetInfo], fraction: float) -> list[list[int]]:
    """The episodes of each snippet (in a set's order) that a share of the set keeps; a smaller share keeps
    a subset of a larger one. Down to one rollout per snippet, `SnippetInfo.episodes`; below it, the first
    rollout of every k-th snippet, k = round(1 / (fraction · (S+R))), so ¼ and ½ of a set of two rollouts
    per snippet stay distinct and nested."""
    out = []
    for i, snippet in enumerate(snippets):
        per_snippet = fraction * len(snippet.lengths)
        if round(per_snippet, 9) >= 1:
            out.append(snippet.episodes(fraction))
        else:
            out.append([0] if i % round(1 / per_snippet) == 0 else [])
    return out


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
    """The `*.hdf5` clip files of a directory (a write in progress has another suffix, never listed)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DataError(f"{data_dir}: directory does not exist, expected MoCapAct rollout files <clip_id>.hdf5")
    files = sorted(p for p in data_dir.glob("*.hdf5") if p.is_file())
    if not files:
        raise DataError(f"{data_dir}: no *.hdf5 clip files, expected MoCapAct rollout files <clip_id>.hdf5")
    return files


def describe_clip(path: str | Path, check_episodes: bool = True, values: bool = False) -> ClipInfo:
    """Snippets and episode lengths of one clip file; with `check_episodes`, also every episode's
    dataset shapes (metadata only); with `values`, also every episode's GPT columns and mean actions
    read, stopping at the first NaN/inf with its file, key, row and column (as the window cache would,
    before any training)."""
    path = Path(path)
    with h5.open_clip(path) as f:
        n_start, n_rsi = h5.rollout_counts(f, path)
        columns = h5.read_gpt_columns(f, path)
        snippets, widths = [], set()
        for name in h5.snippet_names(f, path):
            lengths = h5.episode_lengths(f, path, name, n_start, n_rsi)
            for i, T in enumerate(lengths) if check_episodes or values else ():
                datasets = h5.episode_datasets(f, path, name, i, int(T), columns)
                widths.add(datasets[0].shape[1])
                if values:
                    h5.read_episode_values(path, name, i, int(T), columns, datasets)
            start, end = h5.parse_snippet(name, path.stem)
            snippets.append(SnippetInfo(name, start, end, n_start, tuple(int(T) for T in lengths)))
    if len(widths) > 1:
        raise DataError(f"{path}: episodes have proprioceptive widths {sorted(widths)}, expected one width")
    return ClipInfo(path.stem, path, widths.pop() if widths else None, tuple(snippets))


def describe(data_dir: str | Path, clips: list[str] | None = None, check_episodes: bool = True) -> list[ClipInfo]:
    """Describe the given clips (default: every clip file in `data_dir`)."""
    paths = clip_files(data_dir) if clips is None else [Path(data_dir) / f"{c}.hdf5" for c in clips]
    return [describe_clip(p, check_episodes) for p in paths]


def inspect_directory(data_dir: str | Path, values: bool = True, workers: int = 1) -> tuple[list[ClipInfo], int]:
    """`describe` every clip file of a directory and, with `values`, read every value the GPT reads, over
    `workers` processes (in clip order, so the first bad file is the one reported). Returns the clips and
    the number of values read."""
    paths, describe_one = clip_files(data_dir), functools.partial(describe_clip, values=values)
    if workers <= 1 or len(paths) <= 1:
        infos = list(map(describe_one, paths))
    else:
        with mp.get_context("fork").Pool(min(workers, len(paths)), **die_with_parent()) as pool:
            infos = list(pool.imap(describe_one, paths))
    lengths = [T for c in infos for s in c.snippets for T in s.lengths]
    return infos, (sum(lengths) * (OBS_DIM + ACT_DIM) + len(lengths) * OBS_DIM) if values else 0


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


SHIPPED_SPLITS = Path(__file__).parent / "splits"
"""The released split lists (773 training and 63 validation clips, docs/mocapact-layout.md), for a
release directory that has no `clip_splits/` of its own: they come with MoCapAct's code, not its data."""


def read_split(data_dir: str | Path, split: str, splits_dir: str | Path | None = SHIPPED_SPLITS) -> list[str]:
    """Clip ids of `<split>_clips.txt`, from `<data_dir>/clip_splits/` if it has one, else `splits_dir`
    (by default the release's lists shipped with this package).

    One id per line; blank lines are skipped and the last line counts without a final newline (unlike
    MoCapAct's shell loop, which drops it: docs/mocapact-layout.md). Every clip must have a file in `data_dir`.
    """
    candidates = [Path(data_dir) / "clip_splits"] + ([Path(splits_dir)] if splits_dir is not None else [])
    found = [d / f"{split}_clips.txt" for d in candidates if (d / f"{split}_clips.txt").is_file()]
    if not found:
        raise DataError(f"{split}_clips.txt: not found in {', '.join(map(str, candidates))}, expected a split file")
    split_file = found[0]
    clips = [line.strip() for line in split_file.read_text().splitlines() if line.strip()]
    if not clips or len(set(clips)) != len(clips):
        raise DataError(
            f"{split_file}: expected distinct clip ids, one per line, got {len(clips)} lines "
            f"with {len(set(clips))} distinct"
        )
    missing = [clip for clip in clips if not (Path(data_dir) / f"{clip}.hdf5").is_file()]
    if missing:
        raise DataError(
            f"{split_file}: names {len(missing)} of its {len(clips)} clips without a file in {data_dir} (first "
            f"'{missing[0]}', expected {Path(data_dir) / missing[0]}.hdf5); a directory with other clips needs "
            "its own clip_splits/"
        )
    return clips


def summary(infos: list[ClipInfo]) -> dict:
    """Counts of a described dataset; `windows` are 32-step windows without up-sampling."""
    lengths = [T for c in infos for s in c.snippets for T in s.lengths]
    return {
        "clips": len(infos),
        "snippets": sum(len(c.snippets) for c in infos),
        "episodes": len(lengths),
        "transitions": int(sum(lengths)),
        "windows": int(sum(n_windows(T) for T in lengths)),
        "obs_dim": OBS_DIM,
        "act_dim": ACT_DIM,
        "proprio_dims": sorted({c.proprio_dim for c in infos if c.proprio_dim is not None}),
    }
