"""Motion-completion records on disk: one NPZ per (model run, protocol, rollout seed) with the ragged
per-step arrays concatenated and their offsets, the per-episode table and what made them, and a CSV
summary beside it. One naming rule (`record_path`) for the study and the command line."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from io import StringIO
from pathlib import Path

import numpy as np
import pandas as pd

from hmg.io import atomic_path
from hmg.mocapact.layout import CONTROL_TIMESTEP

RAGGED = ("observations", "qpos", "joints", "reference_joints")
# What made a record, in every record's meta: the model's name (HMG, ... or expert), its run directory's
# name, its training seed (None for the expert), the protocol (a split, a stress condition, or one named
# on the command line) and the seed of the start frames, pushes and noise.
MADE_BY = ("model", "run", "training_seed", "protocol", "rollout_seed")


def record_path(evaluation_dir: str | os.PathLike, run: str, protocol: str, rollout_seed: int) -> Path:
    """`<model run>-<protocol>-r<rollout seed>.npz`, e.g. finetune-small-s0-val-r0.npz or expert-push10-r0.npz."""
    return Path(evaluation_dir) / f"{run}-{protocol}-r{rollout_seed}.npz"


def save_records(records: list[dict], path: str | os.PathLike, meta: dict, config: dict | None = None) -> Path:
    """One NPZ (ragged arrays concatenated, with offsets) plus a CSV summary beside it, atomically;
    `meta` says what made them (every key of MADE_BY)."""
    missing = [k for k in MADE_BY if k not in meta]
    if missing:
        raise ValueError(f"{path}: record meta lacks {missing}, expected every one of {MADE_BY}")
    path = Path(path)
    rows = np.array([len(r["joints"]) for r in records], dtype=np.int64)
    arrays = {k: np.concatenate([r[k] for r in records]) for k in RAGGED if k in records[0]}
    table = pd.DataFrame([{k: v for k, v in r.items() if k not in RAGGED} for r in records])
    for i, (k, v) in enumerate(meta.items()):
        table.insert(i, k, v)
    table["seconds"] = table["length"] * CONTROL_TIMESTEP
    with atomic_path(path.with_suffix(".csv")) as tmp:
        table.to_csv(tmp, index=False)
    with atomic_path(path, keep_suffix=True) as tmp:  # last: the record is complete once its NPZ exists
        np.savez(
            tmp,
            offsets=np.r_[0, np.cumsum(rows)],
            meta=json.dumps({**meta, "config": config}),
            table=table.to_json(),
            **arrays,
        )
    return path


def load_meta(path: str | os.PathLike) -> dict:
    """What made a record file (MADE_BY and its settings); {} for a file that is not a readable record
    (a damaged one, or one written before the naming rule), which the study then remakes."""
    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
    except (OSError, ValueError, KeyError, EOFError):
        return {}
    return meta if all(k in meta for k in MADE_BY) else {}


def load_records(path: str | os.PathLike) -> tuple[list[dict], dict]:
    try:
        with np.load(path) as z:
            offsets, meta = z["offsets"], json.loads(str(z["meta"]))
            table = pd.read_json(StringIO(str(z["table"])))
            arrays = {k: z[k] for k in RAGGED if k in z}
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise ValueError(f"{path}: not a readable record file ({type(e).__name__}: {e})") from None
    records = []
    for i, row in enumerate(table.to_dict("records")):
        a, b = offsets[i], offsets[i + 1]
        records.append({**row, **{k: v[a:b] for k, v in arrays.items()}})
    return records, meta


def saved_records(path: str | os.PathLike, config: dict, made_by: dict, make: Callable[[], list[dict]]) -> list[dict]:
    """The records at `path` while they were made under `config` (the protocol, the training record, ...);
    otherwise `make()`'s, saved there first with `made_by` (MADE_BY): a rerun measures only what changed."""
    path = Path(path)
    if not (path.exists() and load_meta(path).get("config") == config):
        save_records(make(), path, made_by, config)
    return load_records(path)[0]
