"""The history study's parts: observation sets end to end (cache, checkpoint, policy, refusal on another
set), history dropout, and a policy's history cut without training."""

import json

import numpy as np
import pytest
import torch

from hmg.__main__ import main
from hmg.config import load_params, run_name
from hmg.evaluate.rollout import Policy
from hmg.learn.checkpoint import TrainingError, load_checkpoint
from hmg.learn.model import GPT, preset
from hmg.learn.train import train
from hmg.mocapact import observations as obs_sets
from hmg.mocapact.cache import WindowDataset, build_cache, normalisation_stats
from hmg.mocapact.layout import OBS_DIM

TINY = "--preset nano --batch-size 8 --val-interval 10 --val-windows 64 --log-interval 5 --warmup 5 --quiet".split()


def run(paths, regime, *args):
    return main(["train", regime, "--scale", "smoke", "--runs", str(paths.root.parent), *TINY, *args])


def test_observation_sets_are_columns_of_the_gpt_observation():
    assert list(obs_sets.columns("full")) == list(range(OBS_DIM))
    no_act = obs_sets.columns("no_activation")
    assert obs_sets.dim("no_activation") == len(no_act) == 150 and not set(range(133, 189)) & set(no_act)
    assert obs_sets.dim("robot") == 56 + 56 + 3 + 3 + 3 and "actuator_activation" not in obs_sets.groups("robot")
    with pytest.raises(ValueError, match="'nonsense', expected an observation set: full, no_activation, robot"):
        obs_sets.columns("nonsense")


def test_a_reduced_set_trains_is_recorded_and_refused_on_another(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    out = tmp_path / "models"
    large = paths.dataset("large")
    full = build_cache(large, paths.cache, progress=False)
    reduced = build_cache(large, paths.cache, progress=False, observations="no_activation")
    assert full != reduced and json.loads((reduced / "meta.json").read_text())["observations"] == "no_activation"
    windows = WindowDataset(reduced)
    obs, _ = windows.batch(np.arange(4))
    full_obs, _ = WindowDataset(full).batch(np.arange(4))
    np.testing.assert_array_equal(obs, full_obs[..., obs_sets.columns("no_activation")])
    mean, _ = normalisation_stats(large, observations="no_activation")
    np.testing.assert_array_equal(mean, normalisation_stats(large)[0][obs_sets.columns("no_activation")])
    with pytest.raises(obs_sets.ObservationSetMismatch, match="set 'full', but .*windows-.* holds 'no_activation'"):
        obs_sets.check_same_set("full", windows.observations, "a model", str(reduced))

    common = ("--steps", "10", "--data", "large")
    assert run(paths, "pretrain", *common, "--observations", "no_activation", "--out", str(out / "pre")) == 0
    assert run(paths, "scratch", *common, "--observations", "no_activation", "--out", str(out / "s")) == 0
    ckpt = load_checkpoint(out / "s")
    assert ckpt["model_config"]["observations"] == "no_activation" and ckpt["model_config"]["obs_dim"] == 150
    assert ckpt["train_config"]["observations"] == "no_activation"
    # The policy reads its set's columns out of the humanoid's full observation.
    policy = Policy(out / "s")
    contexts = np.random.default_rng(0).standard_normal((3, 32, OBS_DIM)).astype(np.float32)
    with torch.no_grad():
        expected = policy.model.forward_last(torch.from_numpy(contexts[..., obs_sets.columns("no_activation")]))
    np.testing.assert_allclose(policy.act(contexts), np.clip(expected.numpy(), -1, 1), rtol=1e-6)
    # Fine-tuning a full-set run from the reduced pretraining is refused, naming both sets.
    with pytest.raises(TrainingError, match="reads the observation set 'no_activation'.*observations: full"):
        cfg = load_params("smoke").train_config("finetune", data="small", init=str(out / "pre"), steps=5)
        train(cfg, out / "ft", paths, progress=False)
    assert not (out / "ft" / "last.pt").exists()
    assert run(paths, "finetune", "--steps", "10", "--data", "small", "--observations", "no_activation",
               "--init", str(out / "pre"), "--out", str(out / "ft")) == 0  # fmt: skip


def test_history_dropout_masks_the_past_of_the_chosen_positions_only():
    torch.manual_seed(0)
    model = GPT(preset("nano"), "action").eval()
    obs = torch.randn(2, 32, OBS_DIM)
    changed = obs.clone()
    changed[:, :10] += 1.0  # a different past for positions 10 and later
    blind = torch.zeros(2, 32, dtype=torch.bool)
    blind[:, 20] = True
    with torch.no_grad():
        plain, masked, masked_changed = model(obs), model(obs, blind), model(changed, blind)
        torch.testing.assert_close(model(obs, torch.zeros_like(blind)), plain)  # no position blind: causal
    torch.testing.assert_close(masked[:, 20], masked_changed[:, 20])  # position 20 sees only itself
    assert not torch.allclose(masked_changed[:, 21], masked[:, 21])  # position 21 still sees the past
    torch.testing.assert_close(masked[:, :20], plain[:, :20])


def test_history_dropout_trains_and_is_reproducible(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    for name in ("a", "b"):
        args = ("--steps", "10", "--data", "small", "--history-dropout", "0.5", "--out", str(tmp_path / name))
        assert run(paths, "scratch", *args) == 0
    a, b = (load_checkpoint(tmp_path / n)["model"] for n in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert run(paths, "scratch", "--steps", "10", "--data", "small", "--out", str(tmp_path / "c")) == 0
    c = load_checkpoint(tmp_path / "c")["model"]
    assert not torch.equal(a["head.weight"], c["head.weight"])
    assert json.loads((tmp_path / "a" / "config.json").read_text())["train"]["history_dropout"] == 0.5
    assert run_name("scratch", "large", history_dropout=0.5) == "scratch-large-hd0.5-s0"
    assert run_name("scratch", "large", 1.0, 1, 2, "no_activation") == "scratch-large-c1-ono_activation-s2"


def test_a_policys_history_is_cut_without_training(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    assert run(paths, "scratch", "--steps", "5", "--data", "small", "--out", str(tmp_path / "s")) == 0
    cut = Policy(tmp_path / "s", context=4)
    history = list(np.random.default_rng(1).standard_normal((40, OBS_DIM)).astype(np.float32))
    assert cut.context_of(history).shape == (4, OBS_DIM)
    np.testing.assert_array_equal(cut.context_of(history), np.stack(history[-4:]))
    with pytest.raises(ValueError, match="context 64, expected 1 to the model's block size 32"):
        Policy(tmp_path / "s", context=64)
