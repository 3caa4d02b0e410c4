"""Tiny clip files in our embedded layout and in the released 2868-column layout.

Every GPT column holds a recognisable value, code·1e5 + 1000·t + j at row t and GPT dim j (exact in
float32), and every other column holds noise in (−2, −1], so a reader that picks a wrong column or
order fails loudly.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np

from hmg.mocapact.h5 import write_clip_file
from hmg.mocapact.layout import (
    ACT_DIM,
    EMBEDDED_OBSERVABLES,
    MOCAPACT_OBSERVABLES,
    OBS_DIM,
    gpt_columns,
    observable_indices,
)

LAYOUTS = {"embedded": EMBEDDED_OBSERVABLES, "mocapact": MOCAPACT_OBSERVABLES}
S = R = 2
# clip -> snippet -> T of its S start-rollouts then its R RSI rollouts, chosen so windows are easy to count.
CLIPS = {
    "SYN_wave_003": {"SYN_wave_003-0-60": [55, 40, 31, 45], "SYN_wave_003-45-100": [50, 32, 33, 20]},
    "SYN_walk_001": {"SYN_walk_001-0-24": [19, 19, 10, 12]},
}
# By hand: max(T − 31, 0) per episode.
WINDOWS = (24 + 9 + 0 + 14) + (19 + 1 + 2 + 0) + 0  # 69
WINDOWS_HALF = (24 + 0) + (19 + 2) + 0  # episodes 0 and 2 of every snippet: 45
WINDOWS_QUARTER = 24 + 19 + 0  # episode 0 of every snippet: 43
TRANSITIONS = 171 + 135 + 60
WEIGHTS = {"SYN_wave_003-0-60": 35, "SYN_wave_003-45-100": 38, "SYN_walk_001-0-24": 87}  # int(210/L·10)


def gpt_values(code: int, T: int) -> np.ndarray:
    return (code * 100_000 + 1000 * np.arange(T + 1)[:, None] + np.arange(OBS_DIM)).astype(np.float32)


def make_episode(rng: np.random.Generator, observables, T: int, code: int, rewards: bool = True) -> dict:
    dim = sum(d for _, d in observables)
    obs = -1.0 - rng.random((T + 1, dim), dtype=np.float32)
    obs[:, gpt_columns(observable_indices(observables))] = gpt_values(code, T)
    mean = rng.uniform(-1, 1, (T, ACT_DIM)).astype(np.float32)
    episode = {
        "proprioceptive": obs,
        "mean_actions": mean,
        "actions": np.clip(mean + 0.1 * rng.standard_normal(mean.shape), -1, 1).astype(np.float32),
        "early_termination": bool(code % 2),
    }
    if rewards:
        episode["rewards"] = rng.random(T, dtype=np.float32)
        episode["norm_episode_length"] = float(rng.uniform(0.2, 1.0))
    return episode


def make_snippets(
    clip: str, observables, rng: np.random.Generator, first_code: int = 1, rewards: bool = True
) -> dict[str, list[dict]]:
    code, snippets = first_code, {}
    for snippet, lengths in CLIPS[clip].items():
        snippets[snippet] = []
        for T in lengths:
            snippets[snippet].append(make_episode(rng, observables, T, code, rewards))
            code += 1
    return snippets


def write_dataset(directory: Path, layout: str, rewards: bool = True, seed: int = 0) -> dict:
    """Write every clip of CLIPS; return {(clip, snippet, i): episode dict} with its `code`."""
    directory.mkdir(parents=True, exist_ok=True)
    rng, written, code = np.random.default_rng(seed), {}, 1
    for clip in CLIPS:
        snippets = make_snippets(clip, LAYOUTS[layout], rng, code, rewards)
        write_clip_file(directory / f"{clip}.hdf5", snippets, LAYOUTS[layout], S, R)
        for snippet, episodes in snippets.items():
            for i, ep in enumerate(episodes):
                written[clip, snippet, i] = {**ep, "code": code}
                code += 1
    return written


def write_long_clips(directory: Path, n: int, episodes: int = 100, T: int = 200) -> list[Path]:
    """`n` embedded-layout clip files `SYN_long_000`, … of one snippet with `episodes` rollouts of T steps
    each (28 MB a file at the defaults): the first written, the others copies with their snippet renamed."""
    directory.mkdir(parents=True, exist_ok=True)
    rng, first, n_start = np.random.default_rng(0), directory / "SYN_long_000.hdf5", episodes // 2
    snippet = [make_episode(rng, EMBEDDED_OBSERVABLES, T, code, rewards=False) for code in range(episodes)]
    write_clip_file(first, {"SYN_long_000-0-210": snippet}, EMBEDDED_OBSERVABLES, n_start, episodes - n_start)
    paths = [first]
    for k in range(1, n):
        paths.append(Path(shutil.copy(first, directory / f"SYN_long_{k:03d}.hdf5")))
        with h5py.File(paths[-1], "r+") as f:
            f.move("SYN_long_000-0-210", f"SYN_long_{k:03d}-0-210")
    return paths
