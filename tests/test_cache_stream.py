"""The window cache at scale: the same bytes from any number of workers, nothing left by a failed build,
its throughput in meta.json, memory-mapped reading, and a peak RSS that does not grow with the input."""

from __future__ import annotations

import json
import logging
import shutil

import h5py
import numpy as np
import pytest
from h5_fixtures import TRANSITIONS, write_dataset, write_long_clips

from hmg.__main__ import main
from hmg.config import TrainConfig
from hmg.learn.step import World
from hmg.learn.train import datasets
from hmg.mocapact import h5 as h5layout
from hmg.mocapact.cache import WindowDataset, build_cache
from hmg.mocapact.dataset import DataError
from hmg.mocapact.layout import ACT_DIM, MOCAPACT_PROPRIO_DIM

FILES = ("obs.npy", "mean_actions.npy", "index.npz")
THROUGHPUT = ("input_bytes", "seconds", "workers")


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """Two clip files in the release's 2868-column layout."""
    directory = tmp_path_factory.mktemp("release")
    write_dataset(directory, "mocapact")
    return directory


@pytest.mark.parametrize("fraction", [1.0, 0.5])
def test_two_workers_write_the_same_cache_as_one(release, tmp_path, fraction, caplog):
    one = build_cache(release, tmp_path / "one", fraction=fraction, progress=False)
    with caplog.at_level(logging.INFO, logger="hmg.mocapact.cache"):
        two = build_cache(release, tmp_path / "two", fraction=fraction, progress=False, workers=2)
    assert one.name == two.name
    for name in FILES:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
    meta_one, meta_two = (json.loads((d / "meta.json").read_text()) for d in (one, two))
    assert (meta_one["workers"], meta_two["workers"]) == (1, 2)
    assert {k: v for k, v in meta_one.items() if k not in THROUGHPUT} == {
        k: v for k, v in meta_two.items() if k not in THROUGHPUT
    }
    assert meta_one["input_bytes"] == meta_two["input_bytes"] and meta_two["seconds"] > 0
    if fraction == 1.0:  # every episode's whole proprioceptive rows and its mean actions
        assert meta_two["input_bytes"] == 4 * ((TRANSITIONS + 12) * MOCAPACT_PROPRIO_DIM + TRANSITIONS * ACT_DIM)
    gb = meta_two["input_bytes"] / 1e9
    assert f"window cache: {gb:.3g} GB of HDF5 in " in caplog.text and "GB/s, 2 workers)" in caplog.text


def test_a_bad_file_fails_a_two_worker_build_by_name_and_leaves_nothing(release, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(release, data)
    path, key = data / "SYN_wave_003.hdf5", "SYN_wave_003-45-100/1/mean_actions"  # the second clip file
    with h5py.File(path, "r+") as f:
        f[key][3, 7] = np.nan
    cache_dir = tmp_path / "new" / "cache"
    with pytest.raises(DataError) as error:
        build_cache(data, cache_dir, progress=False, workers=2)
    assert str(error.value) == f"{path}: key '{key}' holds nan at index (3, 7), expected finite values"
    assert not (tmp_path / "new").exists()
    with h5py.File(data / "SYN_walk_001.hdf5", "r+") as f:  # and the first one
        del f["SYN_walk_001-0-24/2/mean_actions"]
    with pytest.raises(DataError, match="SYN_walk_001.hdf5: key 'SYN_walk_001-0-24/2/mean_actions' is missing"):
        build_cache(data, cache_dir, progress=False, workers=2)
    assert not (tmp_path / "new").exists()


def test_training_reads_the_cache_by_memory_map(release, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(release, data)
    (data / "clip_splits").mkdir()
    (data / "clip_splits" / "train_clips.txt").write_text("SYN_wave_003\n")
    (data / "clip_splits" / "val_clips.txt").write_text("SYN_walk_001\n")
    train_set, val_set = datasets(TrainConfig(regime="pretrain"), data, tmp_path / "cache", World(), progress=False)
    for dataset in (train_set, val_set, WindowDataset(build_cache(data, tmp_path / "cache", progress=False))):
        assert isinstance(dataset.obs, np.memmap) and isinstance(dataset.mean_actions, np.memmap)
        assert dataset.obs.mode == dataset.mean_actions.mode == "r"


def test_bench_stream_peak_rss_does_not_grow_with_the_input(tmp_path, capsys):
    four = tmp_path / "four"
    paths = write_long_clips(four, 4)  # 4 x 28 MB; the cache holds 4 x 16 MB
    (tmp_path / "one").mkdir()
    shutil.copy(paths[0], tmp_path / "one")
    dirs = [str(tmp_path / "one"), str(four)]
    (tmp_path / "tmp").mkdir()
    assert main(["bench-stream", *dirs, "--workers", "1", "2", "--tmp", str(tmp_path / "tmp")]) == 0
    *table, line = capsys.readouterr().out.strip().splitlines()
    assert table[0].startswith("| directory | input GB | wall s | GB/s | workers |") and len(table) == 2 + 3
    rows = json.loads(line)["bench_stream"]
    assert [(r["dir"], r["workers"]) for r in rows] == [(dirs[0], 1), (dirs[1], 1), (dirs[1], 2)]  # 1 file, 1 worker
    assert rows[1]["input_bytes"] == 4 * rows[0]["input_bytes"] == rows[2]["input_bytes"]
    # With a memory map this grew by about the cache's size (+61 MB); positioned writes keep it flat.
    assert rows[1]["peak_rss_mb"] - rows[0]["peak_rss_mb"] < 16
    assert rows[0]["worker_peak_rss_mb"] is None and rows[2]["worker_peak_rss_mb"] > 0
    assert all(r["gb_per_s"] > 0 and r["page_cache"].startswith("may be cached") for r in rows)
    assert not any((tmp_path / "tmp").iterdir())
    assert main(["bench-stream", dirs[0], "--workers", "1", "--tmp", str(tmp_path / "tmp"), "--evict"]) == 0
    (evicted,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["bench_stream"]
    assert evicted["page_cache"] == "evicted before the build (posix_fadvise)" and evicted["gb_per_s"] > 0


def test_bench_stream_bad_input(tmp_path, capsys):
    assert main(["bench-stream", str(tmp_path / "absent")]) == 2
    assert "absent: directory does not exist" in capsys.readouterr().err
    assert main(["bench-stream", str(tmp_path), "--workers", "0"]) == 2
    assert capsys.readouterr().err == "error: --workers 0: expected >= 1\n"


def test_the_episode_datasets_are_looked_up_once(release, monkeypatch, tmp_path):
    """One lookup per dataset and episode (each takes about a quarter of the time its reading does)."""
    calls, node = [], h5layout.node

    def counted(f, path, key, group=False):
        calls.append(key)
        return node(f, path, key, group)

    monkeypatch.setattr(h5layout, "node", counted)
    build_cache(release, tmp_path, progress=False)
    episode_keys = [k for k in calls if k.endswith(("proprioceptive", "mean_actions"))]
    assert len(episode_keys) == len(set(episode_keys)) == 2 * 12
