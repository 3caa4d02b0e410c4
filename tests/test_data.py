"""Reading MoCapAct-layout directories: episodes, description, splits, windows, cache, stats, bad input."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from h5_fixtures import (
    CLIPS,
    TRANSITIONS,
    WEIGHTS,
    WINDOWS,
    WINDOWS_HALF,
    WINDOWS_QUARTER,
    S,
    gpt_values,
    write_dataset,
)

from hmg.__main__ import main
from hmg.bench.data import bench_reading
from hmg.mocapact import h5 as h5layout
from hmg.mocapact.cache import WindowDataset, build_cache, normalisation_stats
from hmg.mocapact.dataset import (
    SHIPPED_SPLITS,
    DataError,
    SnippetInfo,
    describe,
    inspect_directory,
    read_episode,
    read_split,
)
from hmg.mocapact.h5 import write_dataset_metrics
from hmg.mocapact.layout import CONTEXT

WAVE = "SYN_wave_003"
SNIP = "SYN_wave_003-0-60"


@pytest.fixture(scope="module", params=["embedded", "mocapact"])
def dataset(request, tmp_path_factory):
    directory = tmp_path_factory.mktemp(request.param)
    written = write_dataset(directory, request.param)
    write_dataset_metrics(directory)
    return directory, written


@pytest.fixture
def copy(dataset, tmp_path):
    """A private copy of the dataset to damage."""
    shutil.copytree(dataset[0], tmp_path / "data")
    return tmp_path / "data"


def test_read_episode_picks_the_gpt_columns_in_order(dataset):
    directory, written = dataset
    for (clip, snippet, i), ep in written.items():
        obs, act = read_episode(directory / f"{clip}.hdf5", snippet, i)
        T = len(ep["mean_actions"])
        assert obs.dtype == act.dtype == np.float32 and obs.shape == (T + 1, 206) and act.shape == (T, 56)
        np.testing.assert_array_equal(obs, gpt_values(ep["code"], T))
        np.testing.assert_array_equal(act, ep["mean_actions"])
    obs, _ = read_episode(directory / f"{WAVE}.hdf5", SNIP, 1)  # code 2; joints_pos first, body_height last
    assert obs[3, 0] == 2 * 100_000 + 3000 and obs[3, 205] == 2 * 100_000 + 3000 + 205


def test_inspect_json_agrees_with_what_was_written(dataset, copy, capsys):
    directory = copy
    (directory / "SYN_half_001.hdf5.tmp").write_bytes(b"a write in progress")  # ignored by the reader
    assert main(["inspect", str(directory), "--json"]) == 0
    out = capsys.readouterr().out
    assert len(out.splitlines()) == 1
    width = 237 if dataset[0].name.startswith("embedded") else 2868
    assert json.loads(out) == {
        "clips": 2,
        "snippets": 3,
        "episodes": 12,
        "transitions": TRANSITIONS,
        "windows": WINDOWS,
        "obs_dim": 206,
        "act_dim": 56,
        "proprio_dims": [width],
        "values_checked": TRANSITIONS * (206 + 56) + 12 * 206,  # every GPT observation row and action read
    }
    assert main(["inspect", str(directory)]) == 0
    assert "2 clips, 3 snippets, 12 episodes, 366 transitions, 69 windows" in capsys.readouterr().out


def test_describe_reads_lengths_from_the_metrics(dataset):
    infos = describe(dataset[0])
    assert [c.clip_id for c in infos] == ["SYN_walk_001", WAVE]
    snippets = {s.name: s for c in infos for s in c.snippets}
    assert [s.name for s in infos[1].snippets] == list(CLIPS[WAVE])
    assert snippets[SNIP] == SnippetInfo(SNIP, 0, 60, S, (55, 40, 31, 45))
    assert {name: s.upsampling_weight for name, s in snippets.items()} == WEIGHTS


def test_fraction_keeps_the_first_start_and_rsi_rollouts():
    snippet = SnippetInfo("X-0-100", 0, 100, 10, (50,) * 20)
    assert snippet.episodes(0.25) == [0, 1, 2, 10, 11]  # 5 of 20: 3 start + 2 RSI
    assert snippet.episodes(0.5) == [0, 1, 2, 3, 4, 10, 11, 12, 13, 14]
    assert snippet.episodes(1.0) == list(range(20))
    assert SnippetInfo("X-0-100", 0, 100, 30, (50,) * 40).episodes(0.1) == [0, 1, 2, 30]  # 4 of 40, 3 : 1
    small = SnippetInfo("X-0-100", 0, 100, 2, (50,) * 4)  # the default scale's Small: S = R = 2
    assert (small.episodes(0.25), small.episodes(0.5), small.episodes(1.0)) == ([0], [0, 2], [0, 1, 2, 3])
    with pytest.raises(ValueError, match="expected 0 < fraction <= 1"):
        snippet.episodes(0.0)


def test_upsampling_weights_follow_mocapact():
    weight = lambda length: SnippetInfo("X", 0, length, 1, (1,)).upsampling_weight  # noqa: E731
    assert (weight(24), weight(257), weight(210), weight(55)) == (87, 8, 10, 38)


def test_cache_windows_equal_direct_hdf5_reads(dataset, tmp_path):
    directory, written = dataset
    cache = build_cache(directory, tmp_path, progress=False)
    actions, next_obs = WindowDataset(cache), WindowDataset(cache, target="next_obs")
    assert len(actions) == actions.n_windows == WINDOWS
    episodes = {
        key: read_episode(directory / f"{key[0]}.hdf5", key[1], key[2]) for key in sorted(written, key=lambda k: k[0])
    }  # clips sorted by id, as the cache has them
    expected = [
        (obs[s : s + CONTEXT], act[s : s + CONTEXT], obs[s + 1 : s + CONTEXT + 1])
        for (obs, act) in episodes.values()
        for s in range(len(act) - CONTEXT + 1)
    ]
    assert len(expected) == WINDOWS
    index, meta = actions.index, actions.meta
    episode = index["window_episode"]
    snippet = index["episode_snippet"][episode]
    assert [
        (meta["clips"][index["snippet_clip"][n]], meta["snippets"][n], int(i), int(s))
        for n, i, s in zip(snippet, index["episode_number"][episode], index["window_start"])
    ] == [(clip, snip, i, s) for (clip, snip, i), (_, act) in episodes.items() for s in range(len(act) - CONTEXT + 1)]
    for i, (obs, act, nxt) in enumerate(expected):
        np.testing.assert_array_equal(actions[i][0], obs)
        np.testing.assert_array_equal(actions[i][1], act)
        np.testing.assert_array_equal(next_obs[i][1], nxt)
    ids = np.array([5, 0, 68, 5, 33])
    obs, act = actions.batch(ids)
    assert obs.shape == (5, CONTEXT, 206) and act.shape == (5, CONTEXT, 56) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs, np.stack([expected[i][0] for i in ids]))
    np.testing.assert_array_equal(act, np.stack([expected[i][1] for i in ids]))
    with pytest.raises(IndexError):
        actions.batch(np.array([WINDOWS]))


def test_fraction_and_upsampling_window_counts(dataset, tmp_path):
    directory, _ = dataset
    half = WindowDataset(build_cache(directory, tmp_path, fraction=0.5, progress=False))
    assert half.n_windows == WINDOWS_HALF
    assert WindowDataset(build_cache(directory, tmp_path, fraction=0.25, progress=False)).n_windows == WINDOWS_QUARTER
    up = WindowDataset(build_cache(directory, tmp_path, progress=False), upsample=True)
    per_snippet = {SNIP: 47, "SYN_wave_003-45-100": 22, "SYN_walk_001-0-24": 0}
    assert len(up) == sum(WEIGHTS[s] * n for s, n in per_snippet.items()) == 2481
    repeated = np.repeat(np.arange(WINDOWS), [35] * 47 + [38] * 22)  # window order: walk (none), then wave
    np.testing.assert_array_equal(up.window_ids(np.arange(len(up))), repeated)


def test_cache_is_reused_and_keyed_on_its_inputs(dataset, tmp_path, monkeypatch):
    directory, _ = dataset
    first = build_cache(directory, tmp_path, progress=False)
    stamp = (first / "obs.npy").stat().st_mtime_ns
    monkeypatch.setattr(h5layout, "read_episode_values", lambda *a: pytest.fail("the cache was rebuilt"))
    assert build_cache(directory, tmp_path, progress=False) == first
    assert (first / "obs.npy").stat().st_mtime_ns == stamp
    monkeypatch.undo()
    assert build_cache(directory, tmp_path, clips=[WAVE], progress=False) != first
    assert build_cache(directory, tmp_path, fraction=0.5, progress=False) != first
    assert all(not p.name.startswith(".tmp") for p in tmp_path.iterdir())
    meta = json.loads((first / "meta.json").read_text())
    assert meta["clips"] == ["SYN_walk_001", WAVE] and meta["windows"] == WINDOWS and meta["episodes"] == 12


def test_rewritten_data_gets_a_new_cache(copy, tmp_path):
    first = build_cache(copy, tmp_path / "cache", progress=False)
    os.utime(copy / f"{WAVE}.hdf5", ns=(1, 1))
    assert build_cache(copy, tmp_path / "cache", progress=False) != first


def test_normalisation_stats_from_metrics_and_from_the_cache(dataset, tmp_path):
    directory, written = dataset
    rows = np.concatenate([gpt_values(ep["code"], len(ep["mean_actions"])) for ep in written.values()])
    mean, var = normalisation_stats(directory)
    assert mean.dtype == var.dtype == np.float32 and mean.shape == var.shape == (206,)
    np.testing.assert_allclose(mean, rows.astype(np.float64).mean(0), rtol=1e-6)
    np.testing.assert_allclose(var, rows.astype(np.float64).var(0), rtol=1e-5)
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(directory / f"{WAVE}.hdf5", bare)
    with pytest.raises(DataError, match="dataset_metrics.npz: file does not exist and no cache"):
        normalisation_stats(bare)
    cached_mean, cached_var = normalisation_stats(bare, build_cache(bare, tmp_path / "cache", progress=False))
    wave = np.concatenate(
        [gpt_values(ep["code"], len(ep["mean_actions"])) for (clip, _, _), ep in written.items() if clip == WAVE]
    ).astype(np.float64)
    np.testing.assert_allclose(cached_mean, wave.mean(0), rtol=1e-6)
    np.testing.assert_allclose(cached_var, wave.var(0), rtol=1e-5)


def test_splits(copy, tmp_path):
    (copy / "clip_splits").mkdir()
    (copy / "clip_splits" / "train_clips.txt").write_text(f"SYN_walk_001\n\n{WAVE}")  # no final newline
    assert read_split(copy, "train") == ["SYN_walk_001", WAVE]
    elsewhere = tmp_path / "splits"
    elsewhere.mkdir()
    (elsewhere / "train_clips.txt").write_text("SYN_walk_001\n")
    (elsewhere / "val_clips.txt").write_text(f"{WAVE}\n")
    assert read_split(copy, "train", elsewhere) == ["SYN_walk_001", WAVE]  # the data dir's own comes first
    assert read_split(copy, "val", elsewhere) == [WAVE]
    with pytest.raises(DataError, match="test_clips.txt: not found in .*clip_splits, .*splits"):
        read_split(copy, "test", elsewhere)
    (elsewhere / "val_clips.txt").write_text(f"{WAVE}\nCMU_143_40")
    with pytest.raises(DataError) as error:
        read_split(copy, "val", elsewhere)
    assert str(error.value) == (
        f"{elsewhere / 'val_clips.txt'}: names 1 of its 2 clips without a file in {copy} (first 'CMU_143_40', "
        f"expected {copy / 'CMU_143_40'}.hdf5); a directory with other clips needs its own clip_splits/"
    )
    (elsewhere / "val_clips.txt").write_text(f"{WAVE}\n{WAVE}\n")
    with pytest.raises(DataError, match="expected distinct clip ids"):
        read_split(copy, "val", elsewhere)


def test_the_release_split_lists_are_shipped(tmp_path):
    """A release directory without clip_splits/ reads the lists that come with MoCapAct's code: 773 and 63
    distinct clips, disjoint, each list without a final newline (whose last line MoCapAct's shell loop drops)."""
    release = tmp_path / "large"
    release.mkdir()
    lists = {split: (SHIPPED_SPLITS / f"{split}_clips.txt").read_text() for split in ("train", "val")}
    names = {split: text.split("\n") for split, text in lists.items()}
    for name in names["train"] + names["val"]:
        (release / f"{name}.hdf5").touch()
    train, val = read_split(release, "train"), read_split(release, "val")
    assert (len(train), len(val)) == (773, 63) and not set(train) & set(val)
    assert (train[-1], val[-1]) == ("CMU_143_42", "CMU_143_40") and not any(t.endswith("\n") for t in lists.values())
    (release / "CMU_016_22.hdf5").unlink()
    with pytest.raises(DataError, match=r"names 1 of its 773 clips without a file .* \(first 'CMU_016_22'"):
        read_split(release, "train")


# ------------------------------------------------------------------------------------- bad input


def _edit(path, edit):
    with h5py.File(path, "r+") as f:
        edit(f)


def _fails(directory, *parts, metadata=True):
    """The cache build and `inspect_directory` (what `hmg inspect` runs), each in one process and in two,
    and, where the metadata shows the fault, `describe` stop with one message holding `parts`."""
    calls = [
        lambda: build_cache(directory, directory.parent / "cache", progress=False),
        lambda: build_cache(directory, directory.parent / "cache", progress=False, workers=2),
        lambda: inspect_directory(directory),
        lambda: inspect_directory(directory, workers=2),
    ]
    calls += [lambda: describe(directory)] if metadata else []
    for call in calls:
        with pytest.raises(DataError) as error:
            call()
        assert all(p in str(error.value) for p in parts), str(error.value)


def test_missing_file(copy):
    with pytest.raises(DataError, match="SYN_nope_001.hdf5: file does not exist, expected a MoCapAct clip file"):
        read_episode(copy / "SYN_nope_001.hdf5", "SYN_nope_001-0-60", 0)
    with pytest.raises(DataError, match="SYN_nope_001.hdf5: file does not exist"):
        build_cache(copy, copy / "cache", clips=["SYN_nope_001"])


@pytest.mark.parametrize("damage", ["truncated", "corrupt"])
def test_truncated_and_corrupt_files(copy, damage):
    path = copy / f"{WAVE}.hdf5"
    content = path.read_bytes()
    path.write_bytes(content[: len(content) // 2] if damage == "truncated" else np.random.default_rng(0).bytes(8192))
    _fails(copy, f"{path}: cannot be opened as HDF5 (truncated or corrupt?)")
    with pytest.raises(DataError, match="truncated or corrupt"):
        read_episode(path, SNIP, 0)


def test_missing_keys(copy):
    path = copy / f"{WAVE}.hdf5"
    _edit(path, lambda f: f.__delitem__(f"{SNIP}/1/mean_actions"))
    _fails(copy, f"{path}: key '{SNIP}/1/mean_actions' is missing, expected a dataset")
    _edit(path, lambda f: f.__delitem__("observable_indices"))
    _fails(copy, f"{path}: key 'observable_indices/walker/joints_pos' is missing, expected a dataset")
    with pytest.raises(DataError, match="observable_indices/walker/joints_pos' is missing"):
        read_episode(path, SNIP, 0)


def test_wrong_dimensions(copy):
    path = copy / f"{WAVE}.hdf5"

    def narrow(f):
        del f[f"{SNIP}/1/mean_actions"]
        f[f"{SNIP}/1/mean_actions"] = np.zeros((40, 55), np.float32)

    _edit(path, narrow)
    _fails(copy, f"{path}: key '{SNIP}/1/mean_actions' has shape (40, 55), expected (T, 56) with T = 40")
    _edit(path, lambda f: f[f"{SNIP}/start_metrics/episode_lengths"].write_direct(np.array([55, 41])))
    _fails(copy, f"{path}: key '{SNIP}/1/observations/proprioceptive' has shape (41, ", "expected (T+1, D) with T = 41")


def test_proprio_narrower_than_the_indices(copy):
    path = copy / f"{WAVE}.hdf5"

    def narrow(f):
        obs = f[f"{SNIP}/0/observations/proprioceptive"][()]
        del f[f"{SNIP}/0/observations/proprioceptive"]
        f[f"{SNIP}/0/observations/proprioceptive"] = obs[:, :50]

    _edit(path, narrow)
    _fails(copy, f"{path}: key '{SNIP}/0/observations/proprioceptive' has shape (56, 50), expected (T+1, D)")


@pytest.mark.parametrize("key, value", [("observations/proprioceptive", np.nan), ("mean_actions", np.inf)])
def test_nan_and_inf_fail_the_cache_build(copy, key, value):
    path = copy / f"{WAVE}.hdf5"
    with h5py.File(path, "r+") as f:
        columns = h5layout.read_gpt_columns(f, path)
        ds = f[f"{SNIP}/2/{key}"]
        row = ds[7]
        row[columns[10] if key.startswith("obs") else 3] = value
        ds[7] = row
    at = f"row 7, column {columns[10]} (GPT dim 10)" if key.startswith("obs") else "index (7, 3)"
    _fails(copy, f"{path}: key '{SNIP}/2/{key}' holds {value} at {at}, expected finite values", metadata=False)
    describe(copy)  # metadata checks do not read values


def test_empty_directory_and_cli_errors(tmp_path, capsys):
    with pytest.raises(DataError, match="no \\*.hdf5 clip files"):
        describe(tmp_path)
    (tmp_path / "SYN_wave_003.hdf5.tmp").write_bytes(b"half")
    assert main(["inspect", str(tmp_path), "--json"]) == 2
    assert capsys.readouterr().err == (
        f"error: {tmp_path}: no *.hdf5 clip files, expected MoCapAct rollout files <clip_id>.hdf5\n"
    )
    run = subprocess.run(
        [sys.executable, "-m", "hmg", "inspect", str(tmp_path / "absent")],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parents[1],
    )
    assert run.returncode == 2 and run.stdout == "" and "Traceback" not in run.stderr
    assert run.stderr == (
        f"error: {tmp_path / 'absent'}: directory does not exist, expected MoCapAct rollout files <clip_id>.hdf5\n"
    )


def test_bench_reading_reports_rates(dataset, tmp_path):
    result = bench_reading(dataset[0], n_windows=640, n_hdf5_windows=64, cache_dir=tmp_path)
    assert result["dataset_windows"] == WINDOWS and result["cache_windows"] == 640 and result["hdf5_windows"] == 64
    assert result["cache_windows_per_s"] > result["hdf5_windows_per_s"] > 0
