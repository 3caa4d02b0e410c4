"""Where two machines part: a fingerprint of the data's intermediate results, in the order they are computed,
and a description of the machine that made them.

Each machine sees only itself, so the study commits both (`data_fingerprint.csv`, `machine.json` in the
figures directory), and with them each training run's loss at log-spaced steps (`<models table>_fingerprint.csv`);
`hmg.study.verify` compares a rerun's with them and names the first stage, and the first training step, that
differs. A stage's hash changes with its last bit; its L1 norm says how far apart the two results are.
"""

from __future__ import annotations

import ctypes
import glob
import hashlib
import json
import os
import platform
import sys
from pathlib import Path

import mujoco
import numpy as np
import pandas as pd
import torch

from hmg.io import read_jsonl, save_table, write_text
from hmg.mocapact.dataset import describe, read_episode
from hmg.paths import RunPaths, expert_reference
from hmg.sim.collect import PORTABLE_NUMERICS

# In the order the collection computes them: the standing equilibrium and its gain (shared by every clip), then
# per clip its IK reference, its feed-forward (inverse dynamics), its gains, and its first recorded rollout.
STAGES = ("standing equilibrium", "standing gain", "reference", "feed-forward", "gains", "first rollout")


def digest(*arrays: np.ndarray) -> tuple[str, float]:
    """The first 16 hex digits of the arrays' SHA-256 (their bytes, in order) and their L1 norm."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16], float(sum(np.abs(np.asarray(a, dtype=np.float64)).sum() for a in arrays))


def data_fingerprint(paths: RunPaths) -> pd.DataFrame:
    """One row per stage (and clip): `stage, clip, sha256, l1`, in the order of `STAGES`."""
    standing = sorted(paths.clips.glob("standing-*.npz"))
    if len(standing) != 1:
        raise FileNotFoundError(f"{paths.clips}: expected one standing-*.npz (make data), found {len(standing)}")
    rows = []
    with np.load(standing[0]) as z:
        rows.append(("standing equilibrium", "", *digest(z["qpos"], z["ctrl"])))
        rows.append(("standing gain", "", *digest(z["gain"])))
    infos = describe(paths.dataset("large"), check_episodes=False)
    per_clip = []
    for info in infos:
        with np.load(expert_reference(paths.clips, info.clip_id)) as z:
            per_clip += [
                ("reference", info.clip_id, *digest(z["qpos"], z["qvel"])),
                ("feed-forward", info.clip_id, *digest(z["act"], z["ctrl"])),
                ("gains", info.clip_id, *(digest(z["knots"], z["gains"]) if "gains" in z else ("", 0.0))),
            ]
        obs, labels = read_episode(info.path, info.snippets[0].name, 0)
        per_clip.append(("first rollout", info.clip_id, *digest(obs, labels)))
    per_clip.sort(key=lambda r: (STAGES.index(r[0]), r[1]))
    return pd.DataFrame(rows + per_clip, columns=["stage", "clip", "sha256", "l1"])


def training_fingerprint(runs: dict[str, Path]) -> pd.DataFrame:
    """Per training run (name -> directory), its training loss at log-spaced logged steps (the 1st, 2nd, 4th,
    8th, ... log line and the last), so that another machine can tell at which step its training parts."""
    rows = []
    for name, run in runs.items():
        log = read_jsonl(run / "log.jsonl")
        picked = sorted({2**k - 1 for k in range(len(log).bit_length())} | {len(log) - 1}) if log else []
        rows += [(name, log[i]["step"], log[i]["train_loss"]) for i in picked]
    return pd.DataFrame(rows, columns=["run", "step", "train_loss"])


def machine() -> dict:
    """What the numerics depend on: the processor, its vector units as numpy and torch see them, the BLAS
    kernel, core count and versions, and the settings under which the collection runs."""
    cpuinfo = {}  # the first processor's fields
    for line in _read("/proc/cpuinfo").splitlines():
        key, _, value = line.partition(":")
        cpuinfo.setdefault(key.strip(), value.strip())
    model, flags = cpuinfo.get("model name", platform.processor()), cpuinfo.get("flags", "").split()
    features = np._core._multiarray_umath.__cpu_features__
    return {
        "processor": model,
        "machine": platform.machine(),
        "cores": os.cpu_count(),
        "vector units": [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile") if f in flags],
        "numpy": np.__version__,
        "numpy dispatch": [f for f in ("X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR") if features.get(f)],
        "openblas": _openblas_core(),
        "torch": torch.__version__,
        "torch cpu capability": torch.backends.cpu.get_cpu_capability(),
        "mujoco": mujoco.__version__,
        "python": sys.version.split()[0],
        "collection numerics": PORTABLE_NUMERICS,
    }


def write_fingerprint(paths: RunPaths, figures: Path) -> pd.DataFrame:
    """`data_fingerprint.{md,csv,tex}` and `machine.json` in `figures`."""
    table = data_fingerprint(paths)
    save_table(
        table,
        figures,
        "data_fingerprint",
        "The data's intermediate results in the order they are computed: a hash of each (16 hex digits of its "
        "SHA-256) and its L1 norm. Another machine's rerun compares its own with these (`make verify`) to find "
        "the first stage where the two machines part.",
    )
    write_text(figures / "machine.json", json.dumps(machine(), indent=2) + "\n")
    return table


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


def _openblas_core() -> str:
    """numpy's OpenBLAS kernel in this process (the collection's workers run their own: `collection numerics`)."""
    for lib in glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*")):
        for symbol in ("scipy_openblas_get_config64_", "openblas_get_config64_", "openblas_get_config"):
            try:
                get = getattr(ctypes.CDLL(lib), symbol)
            except (OSError, AttributeError):
                continue
            get.restype = ctypes.c_char_p
            return get().decode()
    return "unknown"
