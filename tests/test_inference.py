"""The study's inference (hmg.evaluate.inference): the run is the replicate. Simulated studies with the study's
run and episode counts check the run-level test's size and power against the episode-pooled test."""

import numpy as np
import pytest
from scipy import stats

from hmg.evaluate import inference
from hmg.study.claims import Claims

EPISODES, EPISODE_SPREAD = 48, 1.6  # a run's validation episodes and their spread (s), as in the default study


def studies(n_a, n_b, difference, between, n=400, seed=0):
    """Episodes of `n` simulated studies: (studies, runs, episodes) per arm, runs drawn with a between-run spread."""
    rng = np.random.default_rng(seed)
    run_a = 5.5 + difference + between * rng.standard_normal((n, n_a, 1))
    run_b = 5.5 + between * rng.standard_normal((n, n_b, 1))
    return (
        run_a + EPISODE_SPREAD * rng.standard_normal((n, n_a, EPISODES)),
        run_b + EPISODE_SPREAD * rng.standard_normal((n, n_b, EPISODES)),
    )


def rejections(a, b):
    """Shares of studies rejected at 0.05 by the run-level test and by a test that pools episodes (Welch's t over
    episodes, as good as their permutation at these counts)."""
    runs = inference.run_test(a.mean(-1), b.mean(-1)) < 0.05
    pooled = stats.ttest_ind(a.reshape(len(a), -1), b.reshape(len(b), -1), axis=-1, equal_var=False).pvalue < 0.05
    return runs.mean(), pooled.mean()


@pytest.mark.parametrize("between", [0.3, 0.5, 0.8])
def test_run_level_test_keeps_its_size_where_pooling_episodes_does_not(between):
    # The premise's counts: MoCapAct-Large's 3 runs against MoCapAct-Small's 5, 48 episodes each.
    run_level, pooled = rejections(*studies(3, 5, 0.0, between))
    assert run_level <= 0.07
    assert pooled > 0.15 and pooled > 3 * run_level


@pytest.mark.parametrize(("n_a", "n_b", "power"), [(3, 5, 0.35), (5, 5, 0.6)])
def test_run_level_test_detects_a_second(n_a, n_b, power):
    # A true difference of 1 s (a sixth of the mean episode), between-run spread 0.5 s.
    run_level, _ = rejections(*studies(n_a, n_b, 1.0, 0.5, seed=1))
    assert run_level >= power


def test_detectable_difference_is_detected_with_its_power():
    spread = np.sqrt(0.5**2 + EPISODE_SPREAD**2 / EPISODES)  # the spread of run means
    mde = inference.detectable(5, 5, spread)
    assert 0.5 < mde < 2.5
    a, b = studies(5, 5, mde, 0.5, seed=2)
    assert 0.7 <= rejections(a, b)[0] <= 0.92
    assert inference.detectable(3, 2, spread) == np.inf  # 10 arrangements: p >= 0.2


def test_smallest_p_and_testable():
    assert inference.smallest_p(3, 5) == pytest.approx(2 / 56)
    assert inference.testable(3, 5) and inference.testable(5, 5)
    assert not inference.testable(2, 3) and not inference.testable(1, 20) and not inference.testable(0, 5)


def test_interval_is_the_test_inverted():
    rng = np.random.default_rng(3)
    for _ in range(5):
        a, b = rng.normal(1.0, 1.0, 5), rng.normal(0.0, 1.0, 4)
        low, high = inference.difference_interval(a, b)
        assert low < a.mean() - b.mean() < high
        p = inference.run_test(a, b)
        assert (p < 0.05) == (low > 0 or high < 0)
    # Separated runs: the exact interval's ends are the extreme pairs' differences.
    low, high = inference.difference_interval(np.array([5.2, 5.5, 6.0, 6.2, 7.0]), np.array([5.1, 5.9, 6.2]))
    assert (low, high) == pytest.approx((5.2 - 6.2, 7.0 - 5.1), abs=1e-9)
    assert inference.difference_interval(np.ones(2), np.zeros(3)) == (-np.inf, np.inf)


def test_paired_test_and_recovered_share():
    rng = np.random.default_rng(4)
    assert inference.paired_test(rng.normal(1.0, 1.0, 48)) < 0.01
    assert inference.paired_test(rng.normal(0.0, 1.0, 48)) > 0.05
    small, large = np.array([5.0, 5.2, 5.4]), np.array([6.0, 6.2, 6.4])
    share, low, high = inference.recovered_share(small + 0.5, small, large)
    assert share == pytest.approx(0.5) and low < 0.5 < high
    assert inference.recovered_share(large, small, large)[0] == pytest.approx(1.0)
    assert np.isnan(inference.recovered_share(large[:1], small, large)[1])


def test_contrast_test():
    rng = np.random.default_rng(5)
    arms = [rng.normal(m, 0.2, 4) for m in (1.0, 0.0, 0.0, 0.0)]
    estimate, p, low = inference.contrast_test(arms, [1, -1, -1, 1])
    assert estimate == pytest.approx(sum(w * a.mean() for w, a in zip([1, -1, -1, 1], arms)))
    assert p < 0.05 and low > 0
    assert np.isnan(inference.contrast_test([arms[0], arms[1][:1]], [1, -1])[1])


def _records(means_by_run: dict, episodes=12, seed=0):
    """Evaluation records keyed (name, seed, "val"): per run, `episodes` prompts around its mean."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, means in means_by_run.items():
        for s, m in enumerate(means):
            lengths = np.maximum(1, np.round((m + 0.3 * rng.standard_normal(episodes)) / 0.03)).astype(int)
            out[(name, s, "val")] = [
                {"clip": f"c{i % 4}", "episode": i // 4, "length": n} for i, n in enumerate(lengths)
            ]
    return out


def _row(claims, **kw):
    claims.compare("premise", "paper", "val", "A", "B", "val", inference_seconds, "s", **kw)
    return claims.rows[-1]


def inference_seconds(records):
    return np.array([r["length"] for r in records]) * 0.03


def test_claims_rows_give_unit_runs_and_margin():
    far = _records({"A": [7.0, 7.1, 7.2], "B": [5.0, 5.1, 5.2, 5.3, 5.4]})
    row = _row(Claims(far))
    assert row["verdict"] == "supported" and row["runs a"] == 3 and row["runs b"] == 5
    assert row["test"].startswith("runs") and row["p"] == pytest.approx(2 / 56)
    assert row["low"] > 0 and np.isfinite(row["detectable"]) and row["p (paired prompts)"] < 0.05
    few = _records({"A": [7.0, 7.1], "B": [5.0, 5.1, 5.2]})
    row = _row(Claims(few))
    assert row["verdict"] == "untestable" and row["reason"].startswith("too few runs")
    # Non-inferiority: level runs are as long, a second shorter is not shown, three shorter contradict.
    level = _records({"A": [6.0, 6.05, 6.1, 6.15, 6.2], "B": [6.0, 6.05, 6.1, 6.15, 6.2]})
    row = _row(Claims(level), kind="as good")
    assert row["verdict"] == "supported" and row["margin"] == pytest.approx(0.61, abs=0.02)
    noisy = _records({"A": [5.0, 6.5, 5.2, 6.8, 5.9], "B": [6.0, 6.05, 6.1, 6.15, 6.2]})
    assert _row(Claims(noisy), kind="as good")["verdict"] == "not shown"
    worse = _records({"A": [3.0, 3.05, 3.1, 3.15, 3.2], "B": [6.0, 6.05, 6.1, 6.15, 6.2]})
    assert _row(Claims(worse), kind="as good")["verdict"] == "contradicted"
