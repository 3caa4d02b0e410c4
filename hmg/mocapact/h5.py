"""One clip file in MoCapAct's rollout layout: an atomic writer, the root metrics, validated reads.

The layout is MoCapAct's (docs/mocapact-layout.md), so the same readers serve our files
and the released ones. What we never write, because we have nothing true to put there:
* `values` and `advantages` (per episode, and in `dataset_metrics.npz`): our experts have no critic.
* `episode_returns` / `norm_episode_returns` unless rewards are given, and `norm_episode_lengths` /
  `norm_episode_returns` unless each episode's normalised length is given.
Episodes are stored uncompressed, one contiguous dataset per episode: lzf/gzip saved 0–15 % on smooth
float32 rollouts but made whole-episode reads 1.2–4× slower.

Every bad input raises `DataError` naming the file, the HDF5 key and what was expected.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import h5py
import numpy as np

from hmg.io import atomic_path
from hmg.mocapact.layout import ACT_DIM, GPT_OBSERVABLES, PREFIX, REF_LOOKAHEAD, gpt_columns, observable_indices

Observables = tuple[tuple[str, int], ...]
SNIPPET_RE = re.compile(r"^(?P<clip>.+)-(?P<start>\d+)-(?P<end>\d+)$")
REF_STEPS = np.arange(1, REF_LOOKAHEAD + 1, dtype=np.int64)  # the reference frames an observation looks ahead
STATS = ("proprio", "act", "mean_act")
METRICS_FILE = "dataset_metrics.npz"  # the dataset-level statistics beside the clip files


class DataError(ValueError):
    """Missing or malformed rollout data; the message names the file, the key and the expectation."""


def bad(path: str | Path, key: str, problem: str) -> DataError:
    return DataError(f"{path}: key '{key}' {problem}")


def parse_snippet(name: str, clip_id: str) -> tuple[int, int] | None:
    """(start, end) of a snippet group named `<clip_id>-<start>-<end>`, else None."""
    match = SNIPPET_RE.match(name)
    if match is None or match["clip"] != clip_id:
        return None
    return int(match["start"]), int(match["end"])


class Moments:
    """Streaming count, mean and variance (E[x²]−E[x]² about the first row, in float64, so exact
    cancellation cannot make a constant column's variance negative)."""

    def __init__(self) -> None:
        self.count, self.shift, self.sum, self.sumsq = 0, None, None, None

    def add(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.float64)
        if self.shift is None:
            self.shift = rows[0].copy()
            self.sum, self.sumsq = np.zeros_like(self.shift), np.zeros_like(self.shift)
        d = rows - self.shift
        self.sum += d.sum(0)
        self.sumsq += (d * d).sum(0)
        self.count += len(rows)

    def mean_var(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.sum / self.count
        return self.shift + m, np.maximum(self.sumsq / self.count - m * m, 0.0)


def _float32(path: Path, key: str, value: Any, shape: tuple[int, ...], expected: str) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype != np.float32:
        raise bad(path, key, f"has dtype {a.dtype}, expected float32")
    if a.shape != shape:
        raise bad(path, key, f"has shape {a.shape}, expected {expected}")
    check_finite(a, path, key)
    return a


def check_finite(a: np.ndarray, path: str | Path, key: str, columns: np.ndarray | None = None) -> None:
    """Raise at the first NaN/inf; `columns` maps the last axis of a column selection back to the file's."""
    if not np.isfinite(a).all():
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        at = f"index {where}" if columns is None else f"row {where[0]}, column {columns[where[1]]} (GPT dim {where[1]})"
        raise bad(path, key, f"holds {a[where]} at {at}, expected finite values")


def _validate_episode(path: Path, key: str, ep: Mapping[str, Any], dim: int) -> int:
    """Check one episode dict against the layout; return its number of actions T."""
    for name in ("proprioceptive", "actions", "mean_actions", "early_termination"):
        if name not in ep:
            raise bad(path, f"{key}/{name}", "is missing from the episode dict")
    obs = np.asarray(ep["proprioceptive"])
    okey = f"{key}/observations/proprioceptive"
    if obs.ndim != 2 or obs.shape[0] < 2:
        raise bad(path, okey, f"has shape {obs.shape}, expected (T+1, {dim}) with T >= 1")
    T = obs.shape[0] - 1
    _float32(path, okey, obs, (T + 1, dim), f"(T+1, {dim})")
    for name in ("actions", "mean_actions"):
        a = _float32(
            path,
            f"{key}/{name}",
            ep[name],
            (T, ACT_DIM),
            f"(T, {ACT_DIM}) with T = {T} from observations/proprioceptive",
        )
        if np.abs(a).max() > 1.0:
            raise bad(path, f"{key}/{name}", f"reaches {np.abs(a).max()}, expected values in [-1, 1]")
    if "rewards" in ep:
        _float32(path, f"{key}/rewards", ep["rewards"], (T,), f"(T,) with T = {T}")
    if not isinstance(ep["early_termination"], (bool, np.bool_)):
        raise bad(path, f"{key}/early_termination", "is not a bool")
    if "norm_episode_length" in ep:
        value = ep["norm_episode_length"]
        if not isinstance(value, (float, np.floating)) or not 0.0 <= value <= 1.0:
            raise bad(path, f"{key}/norm_episode_length", f"is {value!r}, expected a float in [0, 1]")
    return T


def _validate(
    path: Path, snippets: Mapping[str, Sequence[Mapping[str, Any]]], observables: Observables, n_start: int, n_rsi: int
) -> dict[str, list[int]]:
    """Check everything before the file is opened; return the episode lengths of each snippet."""
    if path.suffix != ".hdf5":
        raise DataError(f"{path}: expected a file name <clip_id>.hdf5")
    dims = dict(observables)
    for name, dim in GPT_OBSERVABLES:
        if dims.get(name) != dim:
            raise bad(path, f"observable_indices/{PREFIX}{name}", f"has dim {dims.get(name)}, expected {dim}")
    if n_start < 0 or n_rsi < 0 or n_start + n_rsi == 0 or not snippets:
        raise DataError(f"{path}: expected at least one snippet and n_start + n_rsi >= 1 episodes")
    dim, lengths = sum(dims.values()), {}
    for snippet, episodes in snippets.items():
        if parse_snippet(snippet, path.stem) is None:
            raise bad(path, snippet, f"is not a snippet name, expected '{path.stem}-<start>-<end>'")
        if len(episodes) != n_start + n_rsi:
            raise bad(path, snippet, f"has {len(episodes)} episodes, expected n_start + n_rsi = {n_start + n_rsi}")
        lengths[snippet] = [_validate_episode(path, f"{snippet}/{i}", ep, dim) for i, ep in enumerate(episodes)]
        for optional in ("rewards", "norm_episode_length"):
            if len({optional in ep for ep in episodes}) > 1:
                raise bad(path, snippet, f"gives '{optional}' for some episodes only, expected all or none")
    return lengths


def write_clip_file(
    path: str | Path,
    snippets: Mapping[str, Sequence[Mapping[str, Any]]],
    observables: Observables,
    n_start: int,
    n_rsi: int,
) -> None:
    """Write `<clip_id>.hdf5` atomically (`hmg.io.atomic_path`).

    `snippets` maps `<clip_id>-<start>-<end>` to its n_start start-rollouts followed by n_rsi RSI
    rollouts; each episode is a dict with `proprioceptive` (T+1, D) float32 (columns in the order of
    `observables`), `actions` and `mean_actions` (T, 56) float32 in [-1, 1], `early_termination`
    bool, and optionally `rewards` (T,) float32 and `norm_episode_length` float.
    """
    path = Path(path)
    lengths = _validate(path, snippets, observables, n_start, n_rsi)
    moments = {name: Moments() for name in STATS}
    try:
        with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
            f["n_rsi_rollouts"], f["n_start_rollouts"] = np.int64(n_rsi), np.int64(n_start)
            f["ref_steps"] = REF_STEPS
            for name, columns in observable_indices(observables).items():
                f[f"observable_indices/{name}"] = columns
            for snippet, episodes in snippets.items():
                _write_snippet(f.create_group(snippet), episodes, lengths[snippet], n_start, moments)
            for name, m in moments.items():
                mean, var = m.mean_var()
                f[f"stats/{name}_mean"], f[f"stats/{name}_var"] = mean.astype(np.float32), var.astype(np.float32)
            f["stats/count"] = np.int64(moments["proprio"].count)
    except OSError as e:
        raise DataError(f"{path}: cannot write the clip file: {e}") from e


def _write_snippet(
    g: h5py.Group, episodes: Sequence[Mapping[str, Any]], lengths: list[int], n_start: int, moments: dict[str, Moments]
) -> None:
    g["early_termination"] = np.array([bool(ep["early_termination"]) for ep in episodes], dtype=bool)
    for group, part, T in (
        ("start_metrics", episodes[:n_start], lengths[:n_start]),
        ("rsi_metrics", episodes[n_start:], lengths[n_start:]),
    ):
        metrics = g.create_group(group)
        metrics["episode_lengths"] = np.array(T, dtype=np.int64)
        has_norm, has_rewards = "norm_episode_length" in episodes[0], "rewards" in episodes[0]  # all or none
        if has_norm:
            norm = metrics["norm_episode_lengths"] = np.array([ep["norm_episode_length"] for ep in part], np.float64)
        if has_rewards:
            returns = metrics["episode_returns"] = np.array([np.sum(ep["rewards"], dtype=np.float64) for ep in part])
        if has_norm and has_rewards:  # MoCapAct's r_norm = return / length × l_norm
            metrics["norm_episode_returns"] = returns / np.array(T, dtype=np.float64) * norm
    for i, ep in enumerate(episodes):
        e = g.create_group(str(i))
        e["observations/proprioceptive"] = ep["proprioceptive"]
        e["actions"], e["mean_actions"] = ep["actions"], ep["mean_actions"]
        if "rewards" in ep:
            e["rewards"] = ep["rewards"]
        for name, key in zip(STATS, ("proprioceptive", "actions", "mean_actions")):
            moments[name].add(ep[key])


# ----------------------------------------------------------------------------------------- reading


@contextmanager
def open_clip(path: str | Path) -> Iterator[h5py.File]:
    """Open a clip file read-only; a missing, truncated or corrupt file is a DataError."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file does not exist, expected a MoCapAct clip file <clip_id>.hdf5")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataError(
            f"{path}: cannot be opened as HDF5 (truncated or corrupt?), expected a MoCapAct clip file: {e}"
        ) from e
    with f:
        yield f


def node(f: h5py.File, path: str | Path, key: str, group: bool = False) -> h5py.Dataset | h5py.Group:
    """`f[key]`, or a DataError saying which key is missing and what it should be."""
    kind = h5py.Group if group else h5py.Dataset
    try:
        obj = f[key]
    except KeyError as e:
        raise bad(path, key, f"is missing, expected a {'group' if group else 'dataset'}") from e
    except (OSError, RuntimeError) as e:
        raise bad(path, key, f"cannot be read (corrupt file?): {e}") from e
    if not isinstance(obj, kind):
        raise bad(path, key, f"is a {type(obj).__name__}, expected a {kind.__name__}")
    return obj


def read(
    f: h5py.File,
    path: str | Path,
    key: str,
    shape: tuple[int | None, ...],
    kind: str,
    expected: str,
    rows: slice = slice(None),
) -> np.ndarray:
    """Read `f[key][rows]` after checking its shape (None: any size) and dtype kind ('f', 'i', 'b')."""
    return read_dataset(node(f, path, key), path, key, shape, kind, expected, rows)


def read_dataset(
    ds: h5py.Dataset,
    path: str | Path,
    key: str,
    shape: tuple[int | None, ...],
    kind: str,
    expected: str,
    rows: slice = slice(None),
) -> np.ndarray:
    """`read` of the dataset `key`, already looked up: a lookup takes about 0.1 ms, a quarter of reading a
    200-step episode of 2868 columns from the page cache."""
    if len(ds.shape) != len(shape) or any(s is not None and s != d for s, d in zip(shape, ds.shape)):
        raise bad(path, key, f"has shape {ds.shape}, expected {expected}")
    if ds.dtype.kind not in kind:
        raise bad(path, key, f"has dtype {ds.dtype}, expected {'float' if kind == 'f' else 'integer'} values")
    try:
        return ds[rows] if ds.shape else ds[()]
    except (OSError, RuntimeError, ValueError) as e:
        raise bad(path, key, f"cannot be read (truncated or corrupt?): {e}") from e


def rollout_counts(f: h5py.File, path: str | Path) -> tuple[int, int]:
    """(n_start_rollouts, n_rsi_rollouts) of a clip file."""
    counts = tuple(
        int(read(f, path, key, (), "iu", "an integer scalar")) for key in ("n_start_rollouts", "n_rsi_rollouts")
    )
    if min(counts) < 0:
        raise DataError(f"{path}: n_start_rollouts/n_rsi_rollouts are {counts}, expected non-negative")
    return counts


def read_gpt_columns(f: h5py.File, path: str | Path) -> np.ndarray:
    """Columns of the GPT's 206-dim vector in this file's `proprioceptive`, from `observable_indices`."""
    indices = {}
    for name, dim in GPT_OBSERVABLES:
        key = f"observable_indices/{PREFIX}{name}"
        indices[PREFIX + name] = read(f, path, key, (dim,), "iu", f"({dim},) column indices")
    columns = gpt_columns(indices)
    if columns.min() < 0 or len(np.unique(columns)) != len(columns):
        raise bad(path, "observable_indices", "has negative or repeated columns, expected distinct ones")
    return columns


def snippet_names(f: h5py.File, path: str | Path) -> list[str]:
    """Top-level groups named `<clip_id>-<start>-<end>`, by (start, end)."""
    clip_id = Path(path).stem
    spans = {name: parse_snippet(name, clip_id) for name in f.keys()}
    names = sorted((n for n, s in spans.items() if s is not None), key=lambda n: spans[n])
    if not names:
        raise DataError(f"{path}: no snippet groups, expected top-level groups '{clip_id}-<start>-<end>'")
    return names


def episode_lengths(f: h5py.File, path: str | Path, snippet: str, n_start: int, n_rsi: int) -> np.ndarray:
    """T of each episode (start-rollouts then RSI), from the metrics as MoCapAct's reader does."""
    parts = [
        read(f, path, f"{snippet}/{group}/episode_lengths", (n,), "iu", f"({n},) int64 with n = {what}")
        for group, n, what in (("start_metrics", n_start, "n_start_rollouts"), ("rsi_metrics", n_rsi, "n_rsi_rollouts"))
    ]
    lengths = np.concatenate(parts).astype(np.int64)
    if len(lengths) and lengths.min() < 1:
        raise bad(path, f"{snippet}/start_metrics/episode_lengths", "holds lengths < 1, expected T >= 1")
    return lengths


def proprio_key(snippet: str, episode: int) -> str:
    return f"{snippet}/{episode}/observations/proprioceptive"


def episode_datasets(
    f: h5py.File, path: str | Path, snippet: str, episode: int, T: int, columns: np.ndarray
) -> tuple[h5py.Dataset, h5py.Dataset]:
    """The `proprioceptive` and `mean_actions` datasets of one episode, their shapes checked against T and
    the columns (metadata only)."""
    okey, akey = proprio_key(snippet, episode), f"{snippet}/{episode}/mean_actions"
    obs = node(f, path, okey)
    if len(obs.shape) != 2 or obs.shape[0] != T + 1 or obs.shape[1] <= columns.max():
        raise bad(
            path,
            okey,
            f"has shape {obs.shape}, expected (T+1, D) with T = {T} from the episode "
            f"lengths and D > {columns.max()} (observable_indices)",
        )
    act = node(f, path, akey)
    if act.shape != (T, ACT_DIM):
        raise bad(path, akey, f"has shape {act.shape}, expected (T, {ACT_DIM}) with T = {T} from the episode lengths")
    return obs, act


def read_episode_arrays(
    f: h5py.File, path: str | Path, snippet: str, episode: int, T: int, columns: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Selected proprio columns (T+1, len(columns)) and mean actions (T, 56), float32, checked finite."""
    datasets = episode_datasets(f, path, snippet, episode, T, columns)
    return read_episode_values(path, snippet, episode, T, columns, datasets)


def read_episode_values(
    path: str | Path,
    snippet: str,
    episode: int,
    T: int,
    columns: np.ndarray,
    datasets: tuple[h5py.Dataset, h5py.Dataset],
) -> tuple[np.ndarray, np.ndarray]:
    """`read_episode_arrays` of an episode whose `episode_datasets` are at hand."""
    okey, akey = proprio_key(snippet, episode), f"{snippet}/{episode}/mean_actions"
    # Whole rows, then the columns: as fast as selecting the GPT's 5 column blocks of a 2868-column row in HDF5
    # (5.4 vs 5.6 GB/s page-cached, 1.9 vs 1.6 evicted), faster than h5py's list (3.7) or per-block (2.3) reads.
    obs = read_dataset(datasets[0], path, okey, (T + 1, None), "f", f"(T+1, D) with T = {T}")[:, columns]
    act = read_dataset(datasets[1], path, akey, (T, ACT_DIM), "f", f"(T, {ACT_DIM}) with T = {T}")
    obs, act = obs.astype(np.float32, copy=False), act.astype(np.float32, copy=False)
    check_finite(obs, path, okey, columns)
    check_finite(act, path, akey)
    return obs, act


def write_dataset_metrics(directory: str | Path) -> Path:
    """Write `<directory>/dataset_metrics.npz` (docs/mocapact-layout.md) over every `*.hdf5` there, atomically.

    Global mean/var of proprio rows, actions and mean actions (recomputed by reading, in float64),
    `count` (observation rows) and `snippet_returns` {snippet: mean norm_episode_return}, the latter
    only if some snippet has returns and then only for those. `values`/`advantages` are omitted.
    """
    directory = Path(directory)
    files = sorted(directory.glob("*.hdf5"))
    if not files:
        raise DataError(f"{directory}: no *.hdf5 clip files, expected MoCapAct rollout files")
    moments, returns, width = {name: Moments() for name in STATS}, {}, None
    for path in files:
        with open_clip(path) as f:
            n_start, n_rsi = rollout_counts(f, path)
            for snippet in snippet_names(f, path):
                lengths = episode_lengths(f, path, snippet, n_start, n_rsi)
                for i, T in enumerate(lengths):
                    obs = read(f, path, proprio_key(snippet, i), (T + 1, width), "f", f"(T+1, {width or 'D'})")
                    width = obs.shape[1]
                    moments["proprio"].add(obs)
                    for name, key in (("act", "actions"), ("mean_act", "mean_actions")):
                        moments[name].add(read(f, path, f"{snippet}/{i}/{key}", (T, ACT_DIM), "f", f"({T}, 56)"))
                keys = [f"{snippet}/{g}/norm_episode_returns" for g in ("start_metrics", "rsi_metrics")]
                if all(k in f for k in keys):
                    returns[snippet] = float(np.concatenate([f[k][()] for k in keys]).mean())
    out = {}
    for name, m in moments.items():
        out[f"{name}_mean"], out[f"{name}_var"] = (a.astype(np.float32) for a in m.mean_var())
    out["count"] = np.int64(moments["proprio"].count)
    if returns:
        out["snippet_returns"] = np.array(returns, dtype=object)
    target = directory / METRICS_FILE
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **out)
    return target
