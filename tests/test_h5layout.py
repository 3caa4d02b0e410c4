"""The clip-file writer, the dataset metrics and the validated opening of clip files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from h5_fixtures import CLIPS, LAYOUTS, R, S, make_snippets, write_dataset

from hmg.mocapact import h5 as h5layout
from hmg.mocapact.h5 import DataError, open_clip, write_clip_file, write_dataset_metrics
from hmg.mocapact.layout import EMBEDDED_OBSERVABLES, PREFIX, observable_indices

CLIP = "SYN_wave_003"
SNIP = "SYN_wave_003-0-60"


@pytest.fixture
def snippets() -> dict[str, list[dict]]:
    return make_snippets(CLIP, EMBEDDED_OBSERVABLES, np.random.default_rng(1))


def test_layout_keys_dtypes_and_values(tmp_path, snippets):
    path = tmp_path / f"{CLIP}.hdf5"
    write_clip_file(path, snippets, EMBEDDED_OBSERVABLES, S, R)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no .tmp left behind
    with h5py.File(path) as f:
        assert set(f) == {"n_rsi_rollouts", "n_start_rollouts", "ref_steps", "observable_indices", "stats", *snippets}
        for key, value in (("n_rsi_rollouts", R), ("n_start_rollouts", S)):
            assert f[key].shape == () and f[key].dtype == np.int64 and f[key][()] == value
        np.testing.assert_array_equal(f["ref_steps"][()], [1, 2, 3, 4, 5])
        assert f["ref_steps"].dtype == np.int64
        expected = observable_indices(EMBEDDED_OBSERVABLES)
        assert {PREFIX + k for k in f["observable_indices/walker"]} == set(expected)
        for name, columns in expected.items():
            assert f[f"observable_indices/{name}"].dtype == np.int64
            np.testing.assert_array_equal(f[f"observable_indices/{name}"][()], columns)

        episodes = [ep for eps in snippets.values() for ep in eps]
        for name, key in (("proprio", "proprioceptive"), ("act", "actions"), ("mean_act", "mean_actions")):
            rows = np.concatenate([ep[key] for ep in episodes]).astype(np.float64)
            assert f[f"stats/{name}_mean"].dtype == np.float32
            np.testing.assert_allclose(f[f"stats/{name}_mean"][()], rows.mean(0), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(f[f"stats/{name}_var"][()], rows.var(0), rtol=1e-5, atol=1e-6)
        assert f["stats/count"].dtype == np.int64
        assert f["stats/count"][()] == sum(len(ep["proprioceptive"]) for ep in episodes) == 171 + 135 + 8

        g = f[SNIP]
        assert g["early_termination"].dtype == bool
        np.testing.assert_array_equal(g["early_termination"][()], [ep["early_termination"] for ep in snippets[SNIP]])
        np.testing.assert_array_equal(g["start_metrics/episode_lengths"][()], [55, 40])
        np.testing.assert_array_equal(g["rsi_metrics/episode_lengths"][()], [31, 45])
        assert g["rsi_metrics/episode_lengths"].dtype == np.int64
        rsi = snippets[SNIP][S:]
        returns = [float(np.sum(ep["rewards"], dtype=np.float64)) for ep in rsi]
        np.testing.assert_allclose(g["rsi_metrics/episode_returns"][()], returns)
        norm = [ep["norm_episode_length"] for ep in rsi]
        assert g["rsi_metrics/norm_episode_lengths"].dtype == np.float64
        np.testing.assert_array_equal(g["rsi_metrics/norm_episode_lengths"][()], norm)
        np.testing.assert_allclose(
            g["rsi_metrics/norm_episode_returns"][()], [r / T * n for r, T, n in zip(returns, [31, 45], norm)]
        )
        ep = g["3"]
        assert set(ep) == {"observations", "actions", "mean_actions", "rewards"}  # no values/advantages
        for key, name in (
            ("observations/proprioceptive", "proprioceptive"),
            ("actions", "actions"),
            ("mean_actions", "mean_actions"),
            ("rewards", "rewards"),
        ):
            assert ep[key].dtype == np.float32
            np.testing.assert_array_equal(ep[key][()], snippets[SNIP][3][name])


def test_no_rewards_means_no_return_fields(tmp_path):
    path = tmp_path / f"{CLIP}.hdf5"
    snippets = make_snippets(CLIP, EMBEDDED_OBSERVABLES, np.random.default_rng(0), rewards=False)
    write_clip_file(path, snippets, EMBEDDED_OBSERVABLES, S, R)
    with h5py.File(path) as f:
        assert set(f[f"{SNIP}/start_metrics"]) == {"episode_lengths"}
        assert "rewards" not in f[f"{SNIP}/0"]


def _break(snippets, key, value):
    snippets[SNIP][1][key] = value
    return snippets


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda s: _break(s, "mean_actions", s[SNIP][1]["mean_actions"][:, :55]),
            "key 'SYN_wave_003-0-60/1/mean_actions' has shape (40, 55), expected (T, 56)",
        ),
        (
            lambda s: _break(s, "actions", s[SNIP][1]["actions"][:-1]),
            "key 'SYN_wave_003-0-60/1/actions' has shape (39, 56), expected (T, 56) with T = 40",
        ),
        (
            lambda s: _break(s, "proprioceptive", s[SNIP][1]["proprioceptive"][:, :-1]),
            "key 'SYN_wave_003-0-60/1/observations/proprioceptive' has shape (41, 236), expected (T+1, 237)",
        ),
        (
            lambda s: _break(s, "mean_actions", s[SNIP][1]["mean_actions"].astype(np.float64)),
            "key 'SYN_wave_003-0-60/1/mean_actions' has dtype float64, expected float32",
        ),
        (
            lambda s: _break(
                s,
                "proprioceptive",
                np.where(np.eye(41, 237, 5, dtype=bool), np.nan, s[SNIP][1]["proprioceptive"]).astype(np.float32),
            ),
            "key 'SYN_wave_003-0-60/1/observations/proprioceptive' holds nan at index (0, 5), expected finite",
        ),
        (
            lambda s: _break(s, "actions", np.full((40, 56), np.inf, np.float32)),
            "key 'SYN_wave_003-0-60/1/actions' holds inf at index (0, 0), expected finite",
        ),
        (
            lambda s: _break(s, "mean_actions", np.full((40, 56), 1.5, np.float32)),
            "key 'SYN_wave_003-0-60/1/mean_actions' reaches 1.5, expected values in [-1, 1]",
        ),
        (
            lambda s: _break(s, "rewards", np.zeros(39, np.float32)),
            "key 'SYN_wave_003-0-60/1/rewards' has shape (39,), expected (T,) with T = 40",
        ),
        (
            lambda s: (s[SNIP][1].pop("mean_actions"), s)[1],
            "key 'SYN_wave_003-0-60/1/mean_actions' is missing from the episode dict",
        ),
        (lambda s: (s[SNIP][1].pop("rewards"), s)[1], "key 'SYN_wave_003-0-60' gives 'rewards' for some episodes only"),
        (lambda s: (s[SNIP].pop(), s)[1], "key 'SYN_wave_003-0-60' has 3 episodes, expected n_start + n_rsi = 4"),
        (
            lambda s: {"SYN_other_001-0-60" if k == SNIP else k: v for k, v in s.items()},
            "key 'SYN_other_001-0-60' is not a snippet name, expected 'SYN_wave_003-<start>-<end>'",
        ),
    ],
)
def test_write_rejects_bad_episodes_before_touching_the_file(tmp_path, snippets, change, message):
    path = tmp_path / f"{CLIP}.hdf5"
    write_clip_file(
        path, make_snippets(CLIP, EMBEDDED_OBSERVABLES, np.random.default_rng(2)), EMBEDDED_OBSERVABLES, S, R
    )
    before = path.read_bytes()
    with pytest.raises(DataError) as error:
        write_clip_file(path, change(snippets), EMBEDDED_OBSERVABLES, S, R)
    assert str(error.value).startswith(f"{path}: ") and message in str(error.value)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == [path.name]


def test_observables_must_hold_the_gpt_observables(tmp_path, snippets):
    observables = tuple((n, d) for n, d in EMBEDDED_OBSERVABLES if n != "sensors_touch")
    with pytest.raises(DataError, match="observable_indices/walker/sensors_touch' has dim None, expected 10"):
        write_clip_file(tmp_path / f"{CLIP}.hdf5", snippets, observables, S, R)


def test_failure_while_writing_leaves_no_file(tmp_path, snippets, monkeypatch):
    def fail(*args):
        raise RuntimeError("disk gone")

    monkeypatch.setattr(h5layout, "_write_snippet", fail)
    with pytest.raises(RuntimeError, match="disk gone"):
        write_clip_file(tmp_path / f"{CLIP}.hdf5", snippets, EMBEDDED_OBSERVABLES, S, R)
    assert list(tmp_path.iterdir()) == []


def test_dataset_metrics_are_global_over_files(tmp_path):
    written = write_dataset(tmp_path, "embedded")
    (tmp_path / "SYN_half_001.hdf5.tmp").write_bytes(b"a write in progress")  # not a clip file yet
    path = write_dataset_metrics(tmp_path)
    assert path == tmp_path / "dataset_metrics.npz" and not (tmp_path / "dataset_metrics.npz.tmp").exists()
    with np.load(path, allow_pickle=True) as z:
        assert set(z.files) == {
            "proprio_mean",
            "proprio_var",
            "act_mean",
            "act_var",
            "mean_act_mean",
            "mean_act_var",
            "count",
            "snippet_returns",
        }
        for name, key in (("proprio", "proprioceptive"), ("act", "actions"), ("mean_act", "mean_actions")):
            rows = np.concatenate([ep[key] for ep in written.values()]).astype(np.float64)
            np.testing.assert_allclose(z[f"{name}_mean"], rows.mean(0), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(z[f"{name}_var"], rows.var(0), rtol=1e-5, atol=1e-6)
        assert z["count"] == 366 + 12
        returns = z["snippet_returns"].item()
    assert set(returns) == {s for c in CLIPS.values() for s in c}
    eps = [ep for (_, s, _), ep in written.items() if s == "SYN_walk_001-0-24"]
    expected = np.mean(
        [np.sum(ep["rewards"], dtype=np.float64) / len(ep["rewards"]) * ep["norm_episode_length"] for ep in eps]
    )
    assert returns["SYN_walk_001-0-24"] == pytest.approx(expected)


def test_dataset_metrics_without_rewards_omit_snippet_returns(tmp_path):
    write_dataset(tmp_path, "embedded", rewards=False)
    with np.load(write_dataset_metrics(tmp_path), allow_pickle=True) as z:
        assert "snippet_returns" not in z.files and "values" not in z.files


def test_dataset_metrics_reject_mixed_layouts_and_empty_dirs(tmp_path):
    with pytest.raises(DataError, match="no \\*.hdf5 clip files"):
        write_dataset_metrics(tmp_path)
    clip = "SYN_walk_001"
    write_clip_file(
        tmp_path / f"{clip}.hdf5",
        make_snippets(clip, LAYOUTS["mocapact"], np.random.default_rng(0)),
        LAYOUTS["mocapact"],
        S,
        R,
    )
    write_clip_file(
        tmp_path / f"{CLIP}.hdf5",
        make_snippets(CLIP, EMBEDDED_OBSERVABLES, np.random.default_rng(0)),
        EMBEDDED_OBSERVABLES,
        S,
        R,
    )
    with pytest.raises(
        DataError,
        match=r"SYN_wave_003-0-60/0/observations/proprioceptive' has shape \(56, 237\), "
        r"expected \(T\+1, 2868\)",
    ):
        write_dataset_metrics(tmp_path)


def test_open_clip_names_missing_truncated_and_corrupt_files(tmp_path, snippets):
    with pytest.raises(DataError, match="absent.hdf5: file does not exist"):
        with open_clip(tmp_path / "absent.hdf5"):
            pass
    path = tmp_path / f"{CLIP}.hdf5"
    write_clip_file(path, snippets, EMBEDDED_OBSERVABLES, S, R)
    data = path.read_bytes()
    for name, content in (
        ("truncated.hdf5", data[: len(data) // 2]),
        ("corrupt.hdf5", np.random.default_rng(0).bytes(4096)),
    ):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(DataError) as error:
            with open_clip(tmp_path / name):
                pass
        assert str(error.value).startswith(f"{tmp_path / name}: cannot be opened as HDF5 (truncated or corrupt?)")
        assert isinstance(error.value.__cause__, OSError)
