"""The pseudo-labelling rival: an inverse-dynamics model trained on Small labels Large's observations, and the
labelled set goes through `inspect` and training like any other set; the IDM never reads Large's actions."""

import json
import shutil

import h5py
import numpy as np
import pytest

from hmg.__main__ import main
from hmg.learn.idm import IDMConfig, Transitions, load_idm, train_idm, transition_error
from hmg.mocapact import h5
from hmg.mocapact.dataset import clip_files, describe, read_split
from hmg.mocapact.relabel import LABELS_FILE, relabel_directory

IDM = IDMConfig(hidden=32, steps=300, val_interval=50, patience=2)


@pytest.fixture(scope="module")
def idm(tiny_runs, tmp_path_factory):
    paths, _ = tiny_runs
    out = tmp_path_factory.mktemp("idm") / "idm-small-s0"
    return paths, out, train_idm(IDM, paths.dataset("small"), paths.cache, out, progress=False)


def label(idm_dir, source, out):
    idm = load_idm(idm_dir)
    return relabel_directory(source, out, idm.label, idm.weights_id(), {"test": True}, progress=False)


def actions_of(data_dir):
    """Every episode's mean actions, by clip file, snippet and episode."""
    out = {}
    for path in clip_files(data_dir):
        with h5py.File(path) as f:
            for key in f:
                if key.startswith(path.stem + "-"):
                    for i in (k for k in f[key] if k.isdigit()):
                        out[f"{path.stem}/{key}/{i}"] = (f[f"{key}/{i}/mean_actions"][()], f[f"{key}/{i}/actions"][()])
    return out


def scramble_actions(data_dir):
    """Overwrite every episode's actions and mean actions in place with random values in [-1, 1]."""
    rng = np.random.default_rng(0)
    for path in clip_files(data_dir):
        with h5py.File(path, "r+") as f:
            keys = []
            f.visititems(lambda name, node: keys.append(name) if name.endswith("actions") else None)
            for key in keys:
                f[key][...] = rng.uniform(-1, 1, f[key].shape).astype(np.float32)


def test_the_idm_learns_from_small_alone_and_stops_on_its_validation_split(idm):
    paths, out, record = idm
    assert record["data"] == str(paths.dataset("small"))
    small = describe(paths.dataset("small"), read_split(paths.dataset("small"), "train"), check_episodes=False)
    assert record["train_transitions"] == sum(T for c in small for s in c.snippets for T in s.lengths)
    assert record["stopped"] in ("patience", "cap") and 0 < record["best_step"] <= record["steps"]
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert min(e["val_mse"] for e in log) == pytest.approx(record["best_val_mse"])
    # the kept weights are the best validation's, and better than predicting zero actions
    val = Transitions(paths.dataset("small"), paths.cache, "val")
    assert transition_error(load_idm(out), val) == pytest.approx(record["best_val_mse"], rel=1e-5)
    zero = float(np.mean(np.square(val.batch(np.arange(len(val)))[2].numpy())))
    assert record["best_val_mse"] < zero
    # a finished run is read back, not trained again
    mtime = (out / "idm.pt").stat().st_mtime_ns
    assert train_idm(IDM, paths.dataset("small"), paths.cache, out, progress=False) == record
    assert (out / "idm.pt").stat().st_mtime_ns == mtime


def test_the_labelled_set_goes_through_inspect_and_training_and_never_reads_larges_actions(idm, tmp_path, capsys):
    paths, idm_dir, _ = idm
    large = paths.dataset("large")
    labelled = label(idm_dir, large, tmp_path / "idm-labelled-large")
    assert json.loads((labelled / LABELS_FILE).read_text())["test"] is True
    for split in ("train", "val"):
        assert read_split(labelled, split) == read_split(large, split)
    # the same episodes as Large, the IDM's actions in place of the expert's
    ours, theirs = actions_of(labelled), actions_of(large)
    assert ours.keys() == theirs.keys()
    for key, (mean, executed) in ours.items():
        assert mean.shape == theirs[key][0].shape and np.array_equal(mean, executed)
        assert not np.array_equal(mean, theirs[key][0])
    # Large with its actions scrambled gives the same labels: only its observations are read
    scrambled = tmp_path / "scrambled"
    shutil.copytree(large, scrambled)
    scramble_actions(scrambled)
    assert actions_of(scrambled).keys() == theirs.keys()
    relabelled = actions_of(label(idm_dir, scrambled, tmp_path / "from-scrambled"))
    assert all(np.array_equal(relabelled[k][0], ours[k][0]) for k in ours)
    # `inspect` takes it as any set, with Large's counts
    assert main(["inspect", str(labelled), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == len(theirs) and info["obs_dim"] == 206
    # and the training entry point trains on it
    out = tmp_path / "model"
    args = "--preset nano --batch-size 8 --val-interval 10 --val-windows 64 --steps 20 --warmup 5 --quiet".split()
    assert main(["train", "scratch", "--scale", "smoke", "--runs", str(paths.root.parent), *args,
                 "--data", str(labelled), "--out", str(out)]) == 0  # fmt: skip
    record = json.loads((out / "record.json").read_text())
    assert record["steps"] == 20 and np.isfinite(record["best_val_mse"])


def test_a_labelled_set_is_rebuilt_only_when_its_labeller_or_source_changes(idm, tmp_path):
    paths, idm_dir, _ = idm
    out = label(idm_dir, paths.dataset("large"), tmp_path / "labelled")
    stamp = (out / LABELS_FILE).stat().st_mtime_ns
    label(idm_dir, paths.dataset("large"), out)
    assert (out / LABELS_FILE).stat().st_mtime_ns == stamp
    zeros = lambda obs: np.zeros((len(obs) - 1, 56))  # noqa: E731
    relabel_directory(paths.dataset("large"), out, zeros, "zeros", {}, progress=False)
    assert all(not m.any() for m, _ in actions_of(out).values())
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_a_bad_labeller_leaves_nothing_behind(idm, tmp_path):
    paths, _, _ = idm
    one_too_many = lambda obs: np.full((len(obs), 56), 0.5)  # noqa: E731
    with pytest.raises(h5.DataError, match=r"SYN_\w+\.hdf5: key '.+/0' got labels of shape \(\d+, 56\)"):
        relabel_directory(paths.dataset("large"), tmp_path / "bad", one_too_many, "bad", {}, progress=False)
    assert list(tmp_path.iterdir()) == []
