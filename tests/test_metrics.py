"""Metrics against closed forms and hand-made arrays."""

import numpy as np
import pytest
import torch

from hmg.evaluate import inference
from hmg.evaluate import metrics as M
from hmg.learn.model import GPT, preset


def test_frechet_distance_closed_forms():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0.5, 2.0, 5), rng.uniform(0.5, 2.0, 5)
    mu1, mu2 = rng.normal(size=5), rng.normal(size=5)
    expected = np.sum((mu1 - mu2) ** 2) + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)
    assert M.frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(expected, rel=1e-9)
    x = rng.normal(size=(500, 4)) @ rng.normal(size=(4, 4))
    assert abs(M.fid(x, x)) < 1e-6
    assert M.fid(x, x + 1.0) == pytest.approx(4.0, rel=1e-6)  # a pure shift of the mean
    # A singular product still gives a finite answer (the ε retry).
    assert np.isfinite(M.frechet_distance(np.zeros(3), np.zeros((3, 3)), np.ones(3), np.eye(3)))
    with pytest.raises(M.MetricError, match="do not match"):
        M.frechet_distance(np.zeros(3), np.eye(3), np.zeros(2), np.eye(2))
    with pytest.raises(M.MetricError, match="more feature vectors than dimensions"):
        M.gaussian(rng.normal(size=(4, 4)))


def test_diversity():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(300, 8))
    d = M.diversity(f, n=200, seed=3)
    assert d == M.diversity(f, n=200, seed=3) and d > 0
    assert M.diversity(3.0 * f + 5.0, n=200, seed=3) == pytest.approx(3.0 * d)  # scale, not location
    assert M.diversity(np.ones((250, 8)), n=200) == 0.0
    assert 3.0 < d < 4.8  # E‖x − y‖ for 8-dim standard normals ≈ 3.9
    with pytest.raises(M.MetricError, match="at least n = 200"):
        M.diversity(f[:150])


def test_displacement_errors():
    ref = np.zeros((51, 56))
    joints = ref.copy()
    joints[33:, 0] = 0.5  # after the prompt the pose is off by 0.5 rad in one joint
    assert M.displacement(joints, ref, prompt=32) == (0.5, 0.5)
    ramp = ref.copy()
    ramp[:, 1] = np.arange(51) * 0.01
    ade, fde = M.displacement(ramp, ref, prompt=32)
    assert ade == pytest.approx(np.mean(np.arange(33, 51) * 0.01)) and fde == pytest.approx(0.5)
    assert M.displacement(ramp, ref, prompt=32, horizon=40)[1] == pytest.approx(0.4)
    long = {"clip": "c", "episode": 0, "joints": ramp, "reference_joints": ref}
    short = {"clip": "c", "episode": 0, "joints": ramp[:41], "reference_joints": ref[:41]}
    out = M.aligned_displacement({"A": [long], "B": [short]})
    np.testing.assert_allclose(out["A"], out["B"])  # compared over the steps both have
    assert out["A"][0, 1] == pytest.approx(0.4)


def test_durability_counts_both_directions():
    rec = lambda clip, seconds: {"clip": clip, "length": round(seconds / 0.03)}  # noqa: E731
    a = [rec("x", 15.0), rec("y", 3.0), rec("z", 10.0), rec("w", 8.0)]
    b = [rec("x", 5.0), rec("y", 12.0), rec("z", 9.0), rec("w", 1.0)]
    out = M.durability(a, b, margin_s=6.0)
    assert out["behaviours"] == 4 and out["a_longer"] == 2 and out["b_longer"] == 1
    assert out["a_longer_mean_s"] == pytest.approx(8.5, abs=0.02) and out["b_longer_mean_s"] == pytest.approx(9.0)


def test_intervals():
    rng = np.random.default_rng(0)
    x = rng.normal(10.0, 1.0, 400)
    lo, hi = inference.bootstrap_ci(x, seed=1)
    assert lo < x.mean() < hi and hi - lo == pytest.approx(2 * 1.96 / 20, rel=0.2)
    assert inference.bootstrap_ci(x, seed=1) == (lo, hi)
    assert inference.bootstrap_ci([3.0]) == (3.0, 3.0) and inference.bootstrap_ci([15.0] * 5) == (15.0, 15.0)
    mean, half = inference.mean_and_interval_over_seeds([1.0, 2.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(4.303 * 1.0 / np.sqrt(3), rel=1e-3)


def test_gpt_features_pick_a_block():
    torch.manual_seed(0)
    model = GPT(preset("nano"), "observation")
    windows = np.random.default_rng(0).normal(size=(10, 32, 206)).astype(np.float32)
    f1, f2 = M.gpt_features(model, windows, layer=1), M.gpt_features(model, windows, layer=2)
    assert f1.shape == f2.shape == (10, 32) and not np.allclose(f1, f2)
    np.testing.assert_allclose(M.gpt_features(model, windows), f1)  # the middle block of 2 is the first
    with pytest.raises(M.MetricError, match="out of range"):
        M.gpt_features(model, windows, layer=3)
    with pytest.raises(M.MetricError, match="observation model"):
        M.gpt_features(GPT(preset("nano"), "action"), windows)
    records = [{"observations": np.zeros((100, 206), np.float32)}]
    assert M.observation_windows(records).shape == (3, 32, 206)  # 68 steps after the prompt, stride 16


def test_continuation_error_per_body_part():
    names = ["headrx", "lfemurrx", "lowerbackrx", "lhumerusrx"]
    groups = M.joint_groups(names)
    assert {g: list(v) for g, v in groups.items()} == {"legs": [1], "spine": [2], "neck and head": [0], "arms": [3]}
    joints = np.zeros((40, 4))
    reference = np.zeros((40, 4))
    reference[33:, 1] = 0.4  # only the leg is off, from the first step after the prompt
    out = M.continuation_error([{"joints": joints, "reference_joints": reference}], steps=5, groups=groups)
    np.testing.assert_allclose(out, [[0.1, 0.4, 0.0, 0.0, 0.0]])
    short = M.continuation_error([{"joints": joints[:20], "reference_joints": reference[:20]}], 5, groups)
    assert np.isnan(short).all()  # ended during the prompt
    with pytest.raises(M.MetricError, match="cover 1 of 2"):
        M.joint_groups(["headrx", "mystery"])


def test_seed_bootstrap_and_survival():
    rng = np.random.default_rng(0)
    # Two seeds far apart: the two-level interval is wider than the one over pooled episodes.
    seeds = [rng.normal(0.0, 0.1, 100), rng.normal(1.0, 0.1, 100)]
    lo, hi = inference.seed_bootstrap_ci(seeds)
    plo, phi = inference.bootstrap_ci(np.concatenate(seeds))
    assert lo < plo and hi > phi and lo <= 0.5 <= hi
    curve_t, alive = M.survival_curve([{"length": 3, "fell": True}, {"length": 5, "fell": False}], 5)
    np.testing.assert_allclose(alive, [1, 1, 1, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(curve_t[-1], 0.15)
