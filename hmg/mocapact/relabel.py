"""A MoCapAct-layout directory whose actions another source gave: the observations of a set, each episode's
`actions` and `mean_actions` replaced by a labeller's (an inverse-dynamics model's pseudo-labels).

The labelled directory holds the same clips, snippets and episodes as its source, in the same layout, so the
reader, the window cache and `python -m hmg inspect` take it like any other set. It keeps the GPT's 206
observation columns only (a release file's other 2662 are not needed to train on it), writes its own
`clip_splits/` and `dataset_metrics.npz`, and `labels.json` says where its actions come from. The source's
actions are never read: only its observations, episode lengths and early-termination flags.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm.auto import tqdm

from hmg.io import atomic_path, write_json
from hmg.mocapact import h5
from hmg.mocapact.dataset import read_split
from hmg.mocapact.layout import ACT_DIM, GPT_OBSERVABLES

LABELS_FILE = "labels.json"
"""What a labelled directory's actions are: the labeller, its source and the key it was built under."""

Labeller = Callable[[np.ndarray], np.ndarray]
"""(T+1, 206) raw GPT observations of one episode -> (T, 56) actions in [-1, 1]."""


def source_key(source: Path, splits: tuple[str, ...], labeller_id: str) -> str:
    """What a labelled directory depends on: the labeller and the source's clip files of `splits` (names,
    sizes, modification times), so that a retrained labeller or a rebuilt source makes it stale."""
    files = [
        (c, (p := source / f"{c}.hdf5").stat().st_size, p.stat().st_mtime_ns)
        for split in splits
        for c in read_split(source, split)
    ]
    return hashlib.sha256(json.dumps([labeller_id, str(source.resolve()), files]).encode()).hexdigest()[:16]


def is_current(out: Path, key: str) -> bool:
    """Whether `out` is a finished labelled directory built under `key`."""
    try:
        return json.loads((out / LABELS_FILE).read_text())["key"] == key
    except (OSError, ValueError, KeyError):
        return False


def relabel_directory(
    source: str | Path,
    out: str | Path,
    labeller: Labeller,
    labeller_id: str,
    provenance: dict,
    splits: tuple[str, ...] = ("train", "val"),
    progress: bool = True,
) -> Path:
    """Write `out`: the clips of `source`'s `splits`, every episode's actions from `labeller`. Built beside
    `out` and renamed into place when whole (a killed build leaves the old directory or none); a finished one
    built under the same labeller and source is kept. `provenance` goes into `labels.json`."""
    source, out = Path(source), Path(out)
    key = source_key(source, splits, labeller_id)
    if is_current(out, key):
        return out
    clips = {split: read_split(source, split) for split in splits}
    names = [c for split in splits for c in clips[split]]
    if not names:
        raise h5.DataError(f"{source}: no clips in the splits {', '.join(splits)}, expected some to label")
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        for clip in tqdm(names, desc=f"labelling {source.name}", disable=not progress):
            _relabel_clip(source / f"{clip}.hdf5", tmp / f"{clip}.hdf5", labeller)
        (tmp / "clip_splits").mkdir()
        for split, ids in clips.items():
            (tmp / "clip_splits" / f"{split}_clips.txt").write_text("".join(f"{c}\n" for c in ids))
        h5.write_dataset_metrics(tmp)
        write_json(tmp / LABELS_FILE, {"key": key, "source": str(source), "labeller": labeller_id, **provenance})
        if out.exists():
            shutil.rmtree(out)
    return out


def _relabel_clip(path: Path, target: Path, labeller: Labeller) -> None:
    """One clip file: its episodes' GPT observations with the labeller's actions, in the writer's layout."""
    with h5.open_clip(path) as f:
        n_start, n_rsi = h5.rollout_counts(f, path)
        columns = h5.read_gpt_columns(f, path)
        snippets = {}
        for snippet in h5.snippet_names(f, path):
            lengths = h5.episode_lengths(f, path, snippet, n_start, n_rsi)
            ended = h5.read(f, path, f"{snippet}/early_termination", (len(lengths),), "b", "(S+R,) bool")
            episodes = []
            for i, T in enumerate(lengths):
                key = h5.proprio_key(snippet, i)
                obs = h5.read(f, path, key, (T + 1, None), "f", f"(T+1, D) with T = {T}")[:, columns]
                obs = obs.astype(np.float32, copy=False)
                h5.check_finite(obs, path, key, columns)
                actions = np.clip(np.asarray(labeller(obs), dtype=np.float32), -1.0, 1.0)
                if actions.shape != (T, ACT_DIM):
                    shape = f"got labels of shape {actions.shape}, expected ({T}, {ACT_DIM})"
                    raise h5.bad(path, f"{snippet}/{i}", shape)
                episodes.append(
                    {
                        "proprioceptive": obs,
                        "actions": actions,
                        "mean_actions": actions,
                        "early_termination": bool(ended[i]),
                    }
                )
            snippets[snippet] = episodes
    h5.write_clip_file(target, snippets, GPT_OBSERVABLES, n_start, n_rsi)
