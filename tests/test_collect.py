"""A tiny real collection through the real entry point: layout, labels, determinism, resume."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from conftest import TINY

from hmg.config import DataConfig
from hmg.mocapact.dataset import describe, read_episode, read_split
from hmg.mocapact.layout import REF_LOOKAHEAD
from hmg.paths import RunPaths
from hmg.sim import collect
from hmg.study.progress import plan_path

CFG = DataConfig(**TINY)


@pytest.fixture(scope="module")
def collected(tiny_runs):
    return tiny_runs


def h5_contents(directory):
    out = {}
    for path in sorted(directory.glob("*.hdf5")):
        with h5py.File(path, "r") as f:
            f.visititems(
                lambda k, v: out.__setitem__(f"{path.name}/{k}", v[()]) if isinstance(v, h5py.Dataset) else None
            )
    return out


def test_layout_counts_and_labels(collected):
    paths, rows = collected
    # Collected longest clip first, reported in the catalogue's order: training, then validation.
    assert [r["clip"] for r in rows] == ["SYN_stand_000", "SYN_wave_000", "SYN_stand_001", "SYN_wave_001"]
    small, large = describe(paths.dataset("small")), describe(paths.dataset("large"))
    assert [c.clip_id for c in small] == [c.clip_id for c in large]
    for c in large:
        for s in c.snippets:
            assert (s.n_start, s.n_rsi) == (2, 2)
    assert read_split(paths.dataset("large"), "val") == ["SYN_stand_001", "SYN_wave_001"]
    clip = large[0]
    snippet = clip.snippets[0]
    obs, labels = read_episode(clip.path, snippet.name, 0)
    T = snippet.lengths[0]
    assert obs.shape == (T + 1, 206) and labels.shape == (T, 56)
    assert T == snippet.end - snippet.start - REF_LOOKAHEAD  # a start-rollout runs to the end
    with h5py.File(clip.path, "r") as f:
        executed = f[f"{snippet.name}/0/actions"][()]
    noise = (executed - labels)[np.abs(executed) < 0.999]
    assert 0.09 < noise.std() < 0.11  # executed = clip(label + N(0, 0.1²))
    # A random-start rollout begins somewhere in the snippet, not at its first frame.
    rsi_obs, _ = read_episode(clip.path, snippet.name, 2)
    assert snippet.lengths[2] < T or not np.allclose(rsi_obs[0], obs[0])
    assert (paths.dataset("large") / "dataset_metrics.npz").exists()
    assert (paths.clips / "mocap.h5").exists()
    # Small is nested in Large: its start- and RSI-rollouts are Large's first ones of each kind.
    for c_small, c_large in zip(small, large):
        for s_small, s_large in zip(c_small.snippets, c_large.snippets):
            assert (s_small.n_start, s_small.n_rsi) == (1, 1)
            for i, j in ((0, 0), (1, s_large.n_start)):
                ours, theirs = read_episode(c_small.path, s_small.name, i), read_episode(c_large.path, s_large.name, j)
                for a, b in zip(ours, theirs):
                    np.testing.assert_array_equal(a, b)


def test_inspect_agrees_with_what_was_written(collected):
    paths, _ = collected
    out = subprocess.run(
        [sys.executable, "-m", "hmg", "inspect", str(paths.dataset("large")), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    info = json.loads(out.stdout)
    infos = describe(paths.dataset("large"))
    lengths = [T for c in infos for s in c.snippets for T in s.lengths]
    assert info["clips"] == 4 and info["episodes"] == len(lengths) == 4 * 4
    assert info["transitions"] == sum(lengths)
    assert info["windows"] == sum(max(T - 31, 0) for T in lengths)


def test_same_seed_same_files_whatever_the_process_count_and_resume(collected, tmp_path):
    paths, _ = collected
    one = RunPaths("smoke", tmp_path / "smoke")
    collect.collect(DataConfig(**{**CFG.__dict__, "workers": 1}), one, progress=False)
    reference = h5_contents(paths.dataset("large"))
    ours = h5_contents(one.dataset("large"))
    assert reference.keys() == ours.keys()
    for k in reference:
        np.testing.assert_array_equal(reference[k], ours[k], err_msg=k)
    # A killed run leaves a temporary file and misses a clip: the rerun fills in exactly that clip.
    victim = one.dataset("large") / "SYN_wave_000.hdf5"
    victim.unlink()
    half = one.dataset("large") / "SYN_wave_000.hdf5.tmp-999999999"  # no process has that id
    half.write_bytes(b"half-written")
    kept = (one.dataset("large") / "SYN_stand_000.hdf5").stat().st_mtime_ns
    collect.collect(DataConfig(**{**CFG.__dict__, "workers": 1}), one, progress=False)
    assert (one.dataset("large") / "SYN_stand_000.hdf5").stat().st_mtime_ns == kept and not half.exists()
    for k, v in h5_contents(one.dataset("large")).items():
        np.testing.assert_array_equal(v, reference[k], err_msg=k)


def test_the_data_does_not_depend_on_the_callers_numerics(collected, tmp_path):
    """The collection's processes run under fixed numerics (hmg.sim.collect.PORTABLE_NUMERICS), so a caller with
    other BLAS kernels, vector loops and threads (as another machine would have) writes the same files."""
    paths, _ = collected
    other = RunPaths("smoke", tmp_path / "smoke")
    script = (
        "import sys; from pathlib import Path; from hmg.config import DataConfig; from hmg.paths import RunPaths; "
        "from hmg.sim import collect; "
        f"collect.collect(DataConfig(**{dict(TINY)!r}), RunPaths('smoke', Path(sys.argv[1])), progress=False)"
    )
    env = {
        **os.environ,
        "OPENBLAS_CORETYPE": "Sandybridge",
        "NPY_DISABLE_CPU_FEATURES": "",
        "OPENBLAS_NUM_THREADS": "3",
    }
    subprocess.run([sys.executable, "-c", script, str(other.root)], check=True, env=env, capture_output=True)
    reference, ours = h5_contents(paths.dataset("large")), h5_contents(other.dataset("large"))
    assert reference.keys() == ours.keys()
    for k in reference:
        np.testing.assert_array_equal(reference[k], ours[k], err_msg=k)


def test_changed_parameters_rebuild(collected, tmp_path):
    one = RunPaths("smoke", tmp_path / "smoke")
    small_cfg = DataConfig(**{**CFG.__dict__, "families": ("stand",), "workers": 1})
    collect.collect(small_cfg, one, progress=False)
    assert len(describe(one.dataset("small"))) == 2
    trained = one.root / "models" / "scratch-small-s0" / "last.pt"  # made from the old data
    trained.parent.mkdir(parents=True)
    trained.write_bytes(b"weights")
    one.notebooks.mkdir(parents=True)
    executed, plan = one.notebooks / "03_models.ipynb", plan_path(one.notebooks)  # the make that rebuilds
    executed.write_text("{}")
    plan.write_text("{}")
    collect.collect(DataConfig(**{**small_cfg.__dict__, "noise": 0.05}), one, progress=False)
    assert not trained.exists() and not executed.exists()
    assert plan.exists()  # the make in progress keeps its plan: its step ends as it began
    with h5py.File(one.dataset("small") / "SYN_stand_000.hdf5", "r") as f:
        name = next(k for k in f if k.startswith("SYN"))
        noise = f[f"{name}/0/actions"][()] - f[f"{name}/0/mean_actions"][()]
    assert noise.std() < 0.07


def test_paper_scale_needs_the_real_data(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "hmg", "data", "--scale", "paper", "--runs", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "--mocapact-dir" in out.stderr
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hmg",
            "data",
            "--scale",
            "paper",
            "--runs",
            str(tmp_path),
            "--mocapact-dir",
            str(tmp_path / "nowhere"),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "nowhere" in out.stderr


def test_linking_other_mocapact_files_discards_what_was_made_from_the_old_ones(tmp_path):
    from h5_fixtures import write_dataset

    for name in ("one", "moved", "other"):
        for s in collect.SETS:
            write_dataset(tmp_path / name / s, "mocapact", seed=0 if name != "other" else 1)
    # The same files elsewhere: equal names and sizes. Other files: one clip fewer.
    (tmp_path / "other" / "large" / "SYN_walk_001.hdf5").unlink()
    paths = RunPaths.for_scale("paper", tmp_path / "runs")
    collect.link_mocapact(tmp_path / "one", paths)
    assert (paths.dataset("small") / "SYN_wave_003.hdf5").exists()
    trained = paths.models / "gpt-large-s0" / "last.pt"
    trained.parent.mkdir(parents=True)
    trained.write_bytes(b"weights")
    collect.link_mocapact(tmp_path / "moved", paths)
    assert trained.exists() and paths.dataset("large").resolve() == (tmp_path / "moved" / "large").resolve()
    collect.link_mocapact(tmp_path / "other", paths)
    assert not trained.exists() and paths.dataset("large").resolve() == (tmp_path / "other" / "large").resolve()
