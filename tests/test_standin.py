"""The stand-in of the MoCapAct release (`make standin`) and the paper scale's evaluation on it: every one of
the 2868 columns there and true, the stand-in linked and read as the release would be, the mocap file as the
termination reference, replayed prompts, and MoCapAct clip experts (in their released format) driving the
prompt."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from hmg.__main__ import main
from hmg.config import RolloutConfig, load_params
from hmg.evaluate import rollout
from hmg.mocapact.dataset import describe, inspect_directory, read_split
from hmg.mocapact.h5 import DataError
from hmg.mocapact.layout import CONTROL_TIMESTEP, MOCAPACT_OBSERVABLES, MOCAPACT_PROPRIO_DIM, observable_indices
from hmg.paths import RunPaths, expert_reference
from hmg.sim import collect, standin, tracking
from hmg.sim.balance import Statics
from hmg.sim.expert import build_standing
from hmg.sim.humanoid import Humanoid
from hmg.study.data import build_data
from hmg.study.study import ModelSpec, Study
from tests.test_experts import write_expert

COLUMNS = observable_indices(MOCAPACT_OBSERVABLES)


@pytest.fixture(scope="module")
def stand_in(tiny_runs, tmp_path_factory):
    paths, _ = tiny_runs
    out = standin.write_standin(paths.data, paths.clips, tmp_path_factory.mktemp("standin"), progress=False)
    return paths, out


@pytest.fixture(scope="module")
def humanoid():
    return Humanoid()


def column(obs: np.ndarray, name: str) -> np.ndarray:
    return obs[:, COLUMNS["walker/" + name]]


def test_every_release_column_is_there_and_true(stand_in, humanoid):
    paths, out = stand_in
    for s in ("small", "large"):
        assert sorted(p.name for p in out.joinpath(s).glob("*.hdf5")) == sorted(
            p.name for p in paths.dataset(s).glob("*.hdf5")
        )
        assert read_split(out / s, "val") == read_split(paths.dataset(s), "val")
    clip = read_split(out / "large", "train")[0]
    reference = rollout.mocap_reference(humanoid, out / standin.MOCAP_FILE, clip)
    with h5py.File(out / "large" / f"{clip}.hdf5") as f, h5py.File(paths.dataset("large") / f"{clip}.hdf5") as g:
        assert {k: list(v[()]) for k, v in f["observable_indices/walker"].items()} == {
            k.removeprefix("walker/"): list(v) for k, v in COLUMNS.items()
        }
        snippet = next(k for k in f if k.startswith(clip))
        for i in range(len(f[f"{snippet}/early_termination"])):
            obs, recorded = (h[f"{snippet}/{i}/observations/proprioceptive"][()] for h in (f, g))
            assert obs.shape == (len(recorded), MOCAPACT_PROPRIO_DIM) and obs.dtype == np.float32
            for name, columns in g["observable_indices/walker"].items():  # the embedded columns, as recorded
                np.testing.assert_array_equal(column(obs, name), recorded[:, columns[()]])
            joints, T = column(obs, "joints_pos"), len(obs)
            start = int(np.argmin(np.abs(reference.ref_joints - joints[0]).max(1)))
            # dm_control's reference observables: the reference 1..5 frames ahead, relative to the walker.
            ahead = reference.ref_joints[start + np.arange(T)[:, None] + np.arange(1, 6)]
            np.testing.assert_allclose(
                column(obs, "reference_rel_joints").reshape(T, 5, 56), ahead - joints[:, None], atol=1e-5
            )
            # The control-timestep velocity against the previous row (zero at the first, as after a reset).
            np.testing.assert_allclose(
                column(obs, "joints_vel_control")[1:], np.diff(joints, axis=0) / CONTROL_TIMESTEP, atol=2e-3
            )
            assert not column(obs, "joints_vel_control")[0].any()
            time = column(obs, "time_in_clip")[:, 0]
            step = time[1] - time[0]
            np.testing.assert_allclose(time, (start + np.arange(T)) * step, rtol=1e-5, atol=1e-7)
            rewards = f[f"{snippet}/{i}/rewards"][()]
            assert rewards.shape == (T - 1,) and np.all((rewards >= 0) & (rewards <= 1.45))
        assert f[f"{snippet}/start_metrics/norm_episode_returns"].shape == (2,)
    with np.load(out / "large" / "dataset_metrics.npz", allow_pickle=True) as z:
        assert z["proprio_mean"].shape == (MOCAPACT_PROPRIO_DIM,) and len(z["snippet_returns"].item()) > 0
        assert "values" not in z and "advantages" not in z  # no critic: nothing true to put there
    infos, values = inspect_directory(out / "large")
    assert values > 0 and {c.proprio_dim for c in infos} == {MOCAPACT_PROPRIO_DIM}


def test_the_mocap_reference_is_the_trackers(tiny_runs, humanoid):
    paths, _ = tiny_runs
    clip = read_split(paths.dataset("large"), "val")[0]
    statics = Statics(humanoid)
    tracked = tracking.load(
        humanoid, statics, build_standing(humanoid, cache_dir=paths.clips), expert_reference(paths.clips, clip)
    )
    ref = rollout.mocap_reference(humanoid, paths.clips / "mocap.h5", clip)
    np.testing.assert_allclose(ref.ref_joints, tracked.ref_joints, atol=1e-9)
    np.testing.assert_allclose(ref.ref_bodies, tracked.ref_bodies, atol=1e-9)
    np.testing.assert_allclose(ref.qpos[:, 7:], tracked.expert.ref.qpos[:, humanoid.qpos_idx], atol=1e-9)
    np.testing.assert_allclose(ref.qvel[:, 6:], tracked.expert.ref.qvel[:, humanoid.dof_idx], atol=1e-9)
    with pytest.raises(DataError, match="key 'SYN_ghost_000/walkers/walker_0' is missing"):
        rollout.mocap_reference(humanoid, paths.clips / "mocap.h5", "SYN_ghost_000")


def test_the_paper_path_on_the_stand_in(stand_in, tmp_path, monkeypatch, capsys):
    paths, out = stand_in
    linked = RunPaths("paper", tmp_path / "paper")
    collect.link_mocapact(out, linked)
    # The study's sizes on linked data are the files' own (the release: 20 and 200 rollouts per snippet).
    study = Study(load_params("paper"), linked)
    assert [study.rollouts_per_snippet(s) for s in ("small", "large")] == [2, 4]
    assert study.sized("scratch", 4) == ModelSpec("scratch", "large", 1.0)
    # `make data SCALE=paper MOCAPACT=DIR` linked it: the study reads it as is, its quality from its metrics.
    assert list(build_data(study, progress=False)["episodes"]) == [
        sum(len(c.snippets) * 2 for c in describe(out / "small")),
        sum(len(c.snippets) * 4 for c in describe(out / "large")),
    ]
    quality = (linked.figures / "expert_quality.csv").read_text()
    assert quality.startswith("split,episodes,ended early") and len(quality.splitlines()) == 3
    # The command line on the same links: replayed prompts, no mocap file in params/paper.yaml.
    cli = ["evaluate", "--scale", "paper", "--runs", str(tmp_path), "--episodes-per-clip", "1", "--quiet"]
    cli += ["--max-steps", "40", "--workers", "1", "--protocol", "cli-standin"]
    assert main([*cli, "--prompt", "replay"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["ends_on"] == ["contact"]
    assert main([*cli, "--prompt", "expert"]) == 2
    assert "gives no data.experts_dir (MoCapAct's clip experts); give it, or --prompt replay" in capsys.readouterr().err
    with pytest.raises(ValueError, match="the paper scale reads the real MoCapAct data"):
        build_data(Study(load_params("paper"), RunPaths("paper", tmp_path / "bare")), progress=False)
    data = linked.dataset("large")
    val = read_split(data, "val")
    cfg = RolloutConfig(episodes_per_clip=1, max_steps=60, workers=1)
    mocap = out / standin.MOCAP_FILE
    # The Real row without clip experts: the recorded expert rollout replayed open-loop, to its end.
    real = rollout.evaluate(None, {}, linked.clips, cfg, False, rollout.plan_replays(data, val, cfg, True), "", mocap)
    lengths = {s.name.split("-")[0]: s.lengths[0] for c in describe(data, val) for s in c.snippets}
    assert [r["length"] for r in real] == [min(lengths[r["clip"]], cfg.max_steps) for r in real]
    assert {r["ends_on"] for r in real} == {"contact and error"} and {r["prompt"] for r in real} == {"replay"}
    alone = rollout.evaluate(None, {}, linked.clips, cfg, False, rollout.plan_replays(data, val, cfg, True), "")
    assert {r["ends_on"] for r in alone} == {"contact"}
    # MoCapAct's clip experts, in their released format, prompt from the mocap file's frame.
    experts = tmp_path / "experts"
    for c in describe(data, val):
        for s in c.snippets:
            write_expert(experts, monkeypatch, hidden=(16, 16, 16), snippet=(c.clip_id, s.start, s.end))
    planned = rollout.plan_clip_experts(data, val, cfg, experts)
    assert len(planned) == len(val) and all(e.clip_expert for e in planned)
    records = rollout.evaluate(None, {}, linked.clips, cfg, False, planned, "", mocap)
    assert all(r["prompt"] == "expert" and r["length"] >= 1 for r in records)
    reference = rollout.mocap_reference(Humanoid(), mocap, planned[0].clip)
    np.testing.assert_allclose(records[0]["qpos"][0, :3], reference.qpos[planned[0].start, :3], atol=1e-6)


def test_standin_refuses_what_it_cannot_make(tmp_path):
    run = [sys.executable, "-m", "hmg", "standin", "--runs", str(tmp_path), "--quiet"]
    out = subprocess.run([*run, "--scale", "smoke"], capture_output=True, text=True)
    assert out.returncode == 2 and "no finished embedded collection, expected `make data SCALE=smoke`" in out.stderr
    out = subprocess.run([*run, "--scale", "rehearsal"], capture_output=True, text=True)
    assert out.returncode == 2 and "its data is linked MoCapAct data" in out.stderr
