"""Training windows per second: the window cache against h5py slicing per window (MoCapAct's way)."""

from __future__ import annotations

import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from hmg.mocapact import h5
from hmg.mocapact.cache import WindowDataset, build_cache
from hmg.mocapact.layout import CONTEXT


def bench_reading(
    data_dir: str | Path,
    n_windows: int = 8192,
    batch_size: int = 64,
    n_hdf5_windows: int = 1024,
    cache_dir: str | Path | None = None,
    seed: int = 0,
) -> dict:
    """Windows/s of random batches from the cache vs the same windows read one by one from HDF5.

    The HDF5 side keeps every file open (its best case) and slices `proprioceptive[s:s+32]` then the
    GPT columns, and `mean_actions[s:s+32]`. Without `cache_dir` the cache is built in a temp dir.
    """
    with ExitStack() as stack:
        if cache_dir is None:
            cache_dir = stack.enter_context(tempfile.TemporaryDirectory(prefix="hmg-bench-"))
        t0 = time.perf_counter()
        dataset = WindowDataset(build_cache(data_dir, cache_dir, progress=False))
        build_s = time.perf_counter() - t0
        rng = np.random.default_rng(seed)
        batches = [rng.integers(0, len(dataset), batch_size) for _ in range(max(n_windows // batch_size, 1))]
        t0 = time.perf_counter()
        for b in batches:
            dataset.batch(b)
        cache_rate = len(batches) * batch_size / (time.perf_counter() - t0)

        meta, index = dataset.meta, dataset.index
        ids = np.concatenate(batches)[:n_hdf5_windows]
        episode = index["window_episode"][ids]
        clip = index["snippet_clip"][index["episode_snippet"][episode]]
        files = {
            c: stack.enter_context(h5.open_clip(Path(data_dir) / f"{meta['clips'][c]}.hdf5")) for c in np.unique(clip)
        }
        columns = {c: h5.read_gpt_columns(f, f.filename) for c, f in files.items()}
        t0 = time.perf_counter()
        for w, e, c in zip(ids, episode, clip):
            s = int(index["window_start"][w])
            group = files[c][f"{meta['snippets'][index['episode_snippet'][e]]}/{index['episode_number'][e]}"]
            _ = (
                group["observations/proprioceptive"][s : s + CONTEXT][:, columns[c]],
                group["mean_actions"][s : s + CONTEXT],
            )
        hdf5_rate = len(ids) / (time.perf_counter() - t0)
    return {
        "cache_windows_per_s": round(cache_rate),
        "hdf5_windows_per_s": round(hdf5_rate),
        "speedup": round(cache_rate / hdf5_rate, 1),
        "batch_size": batch_size,
        "cache_windows": len(batches) * batch_size,
        "hdf5_windows": len(ids),
        "dataset_windows": dataset.n_windows,
        "cache_build_s": round(build_s, 3),
    }
