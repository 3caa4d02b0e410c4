"""Motion-completion records on disk: one NPZ per (model, seed, condition) with the ragged per-step
arrays concatenated and their offsets, the per-episode table and what made them, and a CSV summary."""

from __future__ import annotations

import json
import os
from io import StringIO
from pathlib import Path

import numpy as np
import pandas as pd

from hmg.io import atomic_path
from hmg.mocapact.layout import CONTROL_TIMESTEP

RAGGED = ("observations", "qpos", "joints", "reference_joints")


def save_records(records: list[dict], path: str | os.PathLike, meta: dict, config: dict | None = None) -> Path:
    """One NPZ (ragged arrays concatenated, with offsets) plus a CSV summary beside it, atomically."""
    path = Path(path)
    rows = np.array([len(r["joints"]) for r in records], dtype=np.int64)
    arrays = {k: np.concatenate([r[k] for r in records]) for k in RAGGED if k in records[0]}
    table = pd.DataFrame([{k: v for k, v in r.items() if k not in RAGGED} for r in records])
    for k, v in meta.items():
        table.insert(0, k, v)
    table["seconds"] = table["length"] * CONTROL_TIMESTEP
    with atomic_path(path, keep_suffix=True) as tmp:
        np.savez(
            tmp,
            offsets=np.r_[0, np.cumsum(rows)],
            meta=json.dumps({**meta, "config": config}),
            table=table.to_json(),
            **arrays,
        )
    with atomic_path(path.with_suffix(".csv")) as tmp:
        table.to_csv(tmp, index=False)
    return path


def load_meta(path: str | os.PathLike) -> dict:
    with np.load(path) as z:
        return json.loads(str(z["meta"]))


def load_records(path: str | os.PathLike) -> tuple[list[dict], dict]:
    with np.load(path) as z:
        offsets, meta = z["offsets"], json.loads(str(z["meta"]))
        table = pd.read_json(StringIO(str(z["table"])))
        arrays = {k: z[k] for k in RAGGED if k in z}
    records = []
    for i, row in enumerate(table.to_dict("records")):
        a, b = offsets[i], offsets[i + 1]
        records.append({**row, **{k: v[a:b] for k, v in arrays.items()}})
    return records, meta
