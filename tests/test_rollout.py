"""Motion completion through the real entry points: falls, caps, prompts, determinism, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from hmg.__main__ import main
from hmg.config import RolloutConfig, TrainConfig
from hmg.evaluate import rollout as R
from hmg.evaluate.records import load_meta, load_records, record_path, save_records, saved_records
from hmg.learn.checkpoint import load_checkpoint
from hmg.learn.step import window_predictions
from hmg.mocapact.cache import WindowDataset, build_cache
from hmg.mocapact.dataset import clip_frames, describe, read_split

FAST = (
    "--preset nano --batch-size 8 --val-interval 10 --val-windows 32 --checkpoint-interval 10 --warmup 2 "
    "--obs-var-floor 1e-4 --quiet"
).split()


@pytest.fixture(scope="module")
def setup(tiny_runs, tmp_path_factory):
    paths, _ = tiny_runs
    out = tmp_path_factory.mktemp("models")
    runs = str(paths.root.parent)
    assert (
        main(["train", "scratch", "--scale", "smoke", "--runs", runs, *FAST, "--steps", "10", "--out", str(out / "s")])
        == 0
    )
    assert (
        main(["train", "pretrain", "--scale", "smoke", "--runs", runs, *FAST, "--steps", "10", "--out", str(out / "p")])
        == 0
    )
    ckpt = torch.load(out / "s" / "best.pt", weights_only=False)
    ckpt["model"]["head.weight"].zero_()  # a policy that always outputs ctrl 0
    torch.save(ckpt, out / "zero.pt")
    data = paths.dataset("large")
    clips = clip_frames(data, read_split(data, "train"))
    return paths, out, clips


def by_key(records):
    return {(r["clip"], r["episode"]): r for r in records}


def test_zero_actions_fall_after_the_prompt_and_the_expert_reaches_the_cap(setup):
    paths, out, clips = setup
    cfg = RolloutConfig(episodes_per_clip=2, max_steps=150, batch_size=2, workers=2, start="clip_start")
    zero = R.evaluate(out / "zero.pt", clips, paths.clips, cfg, progress=False)
    expert = R.evaluate(None, clips, paths.clips, cfg, progress=False)
    for r in zero:
        assert r["fell"] and not r["capped"]
        assert cfg.prompt_steps < r["length"] < cfg.max_steps  # the length counts the expert prompt
        assert len(r["observations"]) == len(r["joints"]) == len(r["reference_joints"]) == r["length"] + 1
    for r in expert:
        assert r["capped"] and not r["fell"] and r["length"] == cfg.max_steps
    # During the prompt both follow the expert: identical joints up to step 32.
    for key, r in by_key(zero).items():
        np.testing.assert_array_equal(
            r["joints"][: cfg.prompt_steps + 1], by_key(expert)[key]["joints"][: cfg.prompt_steps + 1]
        )


def test_same_seed_same_records_whatever_the_process_count(setup, tmp_path):
    paths, out, clips = setup
    cfg = RolloutConfig(episodes_per_clip=3, max_steps=60, batch_size=2, workers=2)
    a = R.evaluate(out / "s", clips, paths.clips, cfg, progress=False)
    b = R.evaluate(
        out / "s",
        clips,
        paths.clips,
        RolloutConfig(**{**cfg.__dict__, "workers": 1, "batch_size": 4}),
        progress=False,
    )
    assert len({r["start"] for r in a}) > 1  # random start frames
    # One worker or two, the same batches: the very same records.
    one = R.evaluate(out / "s", clips, paths.clips, RolloutConfig(**{**cfg.__dict__, "workers": 1}), progress=False)
    assert [(r["clip"], r["episode"]) for r in one] == [(r["clip"], r["episode"]) for r in a]
    for r, s in zip(a, one):
        assert r.keys() == s.keys()
        for k in r:
            np.testing.assert_array_equal(np.asarray(r[k]), np.asarray(s[k]), err_msg=k)
    # Another batch size: the same episodes up to float summation order.
    for key, r in by_key(a).items():
        s = by_key(b)[key]
        assert (r["start"], r["length"], r["fell"]) == (s["start"], s["length"], s["fell"])
        np.testing.assert_allclose(r["joints"], s["joints"], atol=1e-5)
    made_by = {"model": "s", "run": "s", "training_seed": 0, "protocol": "train", "rollout_seed": 0}
    path = save_records(a, record_path(tmp_path / "eval", "s", "train", 0), made_by)
    loaded, meta = load_records(path)
    assert path.name == "s-train-r0.npz" and meta["model"] == "s" and len(loaded) == len(a)
    np.testing.assert_array_equal(loaded[3]["reference_joints"], a[3]["reference_joints"])
    header = path.with_suffix(".csv").read_text().splitlines()[0]
    assert header.startswith("model,run,training_seed,protocol,rollout_seed,clip")
    with pytest.raises(ValueError, match=r"record meta lacks \['run', 'training_seed'"):
        save_records(a, tmp_path / "x.npz", {"model": "s", "protocol": "train", "rollout_seed": 0})
    assert not (tmp_path / "x.npz").exists()


def test_entry_point_and_bad_input(setup, tmp_path, capsys):
    paths, out, clips = setup
    runs = str(paths.root.parent)
    args = ["evaluate", "--scale", "smoke", "--runs", runs, "--episodes-per-clip", "1", "--max-steps", "40", "--quiet"]
    assert main([*args, "--model", str(out / "s"), "--split", "val", "--out", str(tmp_path / "e.npz")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and (tmp_path / "e.csv").exists()
    # The one naming rule: <model run>-<protocol>-r<rollout seed>, never a name the study writes.
    assert main([*args, "--model", str(out / "s"), "--seed", "3"]) == 0
    path = Path(json.loads(capsys.readouterr().out)["out"])
    assert path == paths.evaluation / "s-cli-val-r3.npz"
    assert {k: v for k, v in load_meta(path).items() if k != "config"} == {
        "model": "s",
        "run": "s",
        "training_seed": 0,
        "protocol": "cli-val",
        "rollout_seed": 3,
        "split": "val",
    }
    assert main([*args, "--model", str(out / "p")]) == 2
    assert "needs an action head" in capsys.readouterr().err
    assert main([*args, "--model", str(tmp_path / "nothing")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no expert reference"):
        R.evaluate(out / "s", {"SYN_ghost_000": 100}, paths.clips, RolloutConfig(), progress=False)


def test_scores_from_records(setup):
    from hmg.evaluate import metrics as M
    from hmg.learn.checkpoint import model_from_checkpoint

    paths, out, clips = setup
    cfg = RolloutConfig(episodes_per_clip=2, max_steps=120, batch_size=2, workers=2)
    records = {
        "scratch": R.evaluate(out / "s", clips, paths.clips, cfg, progress=False),
        "zero": R.evaluate(out / "zero.pt", clips, paths.clips, cfg, progress=False),
    }
    real = R.evaluate(None, clips, paths.clips, cfg, progress=False)
    table = M.prediction_scores(records, real, model_from_checkpoint(out / "p"), div_n=5, replications=3, bootstrap=20)
    assert list(table["model"]) == ["scratch", "zero", "Real"]
    real_row = table.set_index("model").loc["Real"]
    assert real_row["ADE"] < table.set_index("model").loc["zero", "ADE"]  # the expert tracks its reference
    lengths = M.length_summary({**records, "expert": real})
    assert lengths.set_index("model").loc["expert", "reached the cap"] == 1.0
    d = M.durability_table({**records, "expert": real}, [("expert", "zero")], margin_s=1.0)
    assert d.iloc[0]["behaviours"] == 2 and d.iloc[0]["A longer by ≥ 1 s"] == 2


def test_perturbations_after_the_prompt(setup):
    paths, out, clips = setup
    base = dict(episodes_per_clip=2, max_steps=80, batch_size=2, workers=2)
    clean = by_key(R.evaluate(None, clips, paths.clips, RolloutConfig(**base), progress=False))
    noisy = R.evaluate(None, clips, paths.clips, RolloutConfig(**base, noise=0.2), progress=False)
    again = by_key(
        R.evaluate(None, clips, paths.clips, RolloutConfig(**{**base, "workers": 1}, noise=0.2), progress=False)
    )
    prompt = RolloutConfig().prompt_steps
    for r in noisy:
        c = clean[(r["clip"], r["episode"])]
        np.testing.assert_array_equal(r["joints"][: prompt + 1], c["joints"][: prompt + 1])  # the prompt is clean
        assert np.abs(r["joints"][prompt + 2 :] - c["joints"][prompt + 2 : len(r["joints"])]).max() > 1e-3
        np.testing.assert_array_equal(r["joints"], again[(r["clip"], r["episode"])]["joints"])  # seeded per episode
    # A push of 200 N·s (about 3 m/s for 70 kg) topples the expert within 1.5 s; without it, it stands.
    pushed = R.evaluate(None, clips, paths.clips, RolloutConfig(**base, push=200.0), progress=False)
    assert all(r["fell"] for r in pushed)
    assert not any(r["fell"] for r in clean.values())
    with pytest.raises(ValueError, match="push: -1.0, expected >= 0"):
        RolloutConfig(push=-1.0)


def test_memoryless_baseline_trains_and_acts_on_one_observation(setup, tiny_runs, tmp_path):
    paths, out, clips = setup
    runs = str(paths.root.parent)
    assert (
        main(
            [
                "train",
                "scratch",
                "--scale",
                "smoke",
                "--runs",
                runs,
                *FAST,
                "--steps",
                "6",
                "--context",
                "1",
                "--out",
                str(tmp_path / "m"),
            ]
        )
        == 0
    )
    policy = R.Policy(tmp_path / "m")
    assert policy.context == 1 and policy.model.pos_emb.shape[1] == 1
    records = R.evaluate(
        tmp_path / "m",
        clips,
        paths.clips,
        RolloutConfig(episodes_per_clip=1, max_steps=40, batch_size=2, workers=1),
        progress=False,
    )
    assert len(records) == len(clips) and all(r["length"] > 32 for r in records)
    with pytest.raises(ValueError, match="divisor"):
        TrainConfig(context=5)


def test_replayed_prompt_reproduces_the_recorded_rollout(setup):
    from hmg.mocapact.dataset import read_episode

    paths, out, clips = setup
    cfg = RolloutConfig(episodes_per_clip=1, max_steps=60, batch_size=4, workers=1)
    data = paths.dataset("large")
    episodes = R.plan_replays(data, list(clips), cfg)
    assert len(episodes) == len(clips) and all(e.replay is not None for e in episodes)
    records = R.evaluate(out / "s", clips, paths.clips, cfg, progress=False, episodes=episodes)
    info = describe(data, [episodes[0].clip], check_episodes=False)[0]
    recorded, _ = read_episode(info.path, info.snippets[0].name, 0)
    replayed = records[0]["observations"][: cfg.prompt_steps + 1]
    # The state rebuilt from the first row and the recorded actions give the recorded observations back,
    # up to float32 rounding of the state amplified over 32 steps.
    np.testing.assert_allclose(replayed[:, :56], recorded[: cfg.prompt_steps + 1, :56], atol=5e-3)
    assert records[0]["prompt"] == "replay"
    with pytest.raises(ValueError, match="fewer than the 500 prompt steps"):
        R.replay_prompt(info.path, info.snippets[0].name, 0, steps=500)


def test_rollout_benchmark_runs_on_the_public_worker_api(setup):
    """`hmg.bench` times batched motion completion through `start_worker` / `tracked_clip` / `run_batch`."""
    from hmg.bench.rollout import bench_rollout

    paths, out, clips = setup
    result = bench_rollout(out / "s", paths.clips, clips, steps=40, batch=4)
    assert result["batch"] == 4 and result["parameters"] == R.Policy(out / "s").model.n_params()
    for key in ("batched_control_steps_per_s", "raw_mj_step_x6_per_s", "composer_one_episode_per_s"):
        assert result[key] > 0, key


@pytest.mark.parametrize("context", [32, 1])
def test_the_rollouts_policy_predicts_what_training_does_at_the_same_position(setup, tmp_path, context):
    """A recorded validation episode, its contexts built as the rollout builds them step by step, through
    the rollout's Policy: the action the training forward predicts at the same position of its windows."""
    paths, _, _ = setup
    run = tmp_path / "run"
    args = ["train", "scratch", "--scale", "smoke", "--runs", str(paths.root.parent), *FAST, "--steps", "6"]
    assert main([*args, "--context", str(context), "--out", str(run)]) == 0
    data = paths.dataset("large")
    windows = WindowDataset(build_cache(data, paths.cache, read_split(data, "val"), 1.0, progress=False))
    first = np.flatnonzero(windows.index["window_episode"] == windows.index["window_episode"][0])
    history = windows.obs[windows.obs_rows[first[0]] : windows.obs_rows[first[-1]] + 32]  # the episode's rows
    assert len(first) > 8 and np.array_equal(windows.batch(first[-1:])[0][0], history[-32:])

    policy = R.Policy(run / "best.pt")
    cfg = TrainConfig(**load_checkpoint(run / "best.pt")["train_config"])
    with torch.no_grad():
        trained = window_predictions(policy.model, cfg, torch.from_numpy(windows.batch(first)[0])).numpy()
    for t in range(len(history)):  # step t: the rollout has seen observations 0..t
        acted = policy.act(policy.context_of(list(history[: t + 1]))[None])[0]
        window, position = max(t - 31, 0), min(t, 31)  # the training window whose position `position` is step t
        np.testing.assert_allclose(acted, np.clip(trained[window, position], -1, 1), atol=1e-5, err_msg=f"step {t}")


def test_saved_records_are_made_once_per_config(tmp_path):
    """What the study and the calibration reuse: records made under the same config are read back, not made
    again; another config (a retrained model, another protocol) makes them again."""
    made = []

    def make(length=5):
        made.append(length)
        return [{"clip": "c", "length": length, "joints": np.zeros((length, 3), np.float32)}]

    made_by = {"model": "m", "run": "m", "training_seed": 0, "protocol": "train", "rollout_seed": 0}
    path = tmp_path / "m-train-r0.npz"
    first = saved_records(path, {"trained": 1}, made_by, make)
    again = saved_records(path, {"trained": 1}, made_by, lambda: make(7))
    assert made == [5] and again[0]["length"] == first[0]["length"] == 5
    other = saved_records(path, {"trained": 2}, made_by, lambda: make(7))
    assert made == [5, 7] and other[0]["length"] == 7 and load_meta(path)["config"] == {"trained": 2}
