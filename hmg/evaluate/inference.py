"""The study's inference, in one place. The replicate is the training run: two models are compared on their runs'
mean episodes, not on pooled episodes, since most of the variance lies between runs (docs/protocols.md,
"Inference").

* Intervals of one model's mean: a two-level bootstrap (runs, then episodes within each picked run).
* The test of a difference: the exact permutation test of run labels over per-run means (scipy.stats'
  permutation_test; seeded random arrangements where there are more than RESAMPLES), two-sided; its interval
  is the test inverted: the shifts of A that the one-sided tests at (1 − level) / 2 do not reject.
* "As long as" / "no worse": non-inferiority, shown where that interval lies above −margin.
* The second reading: the paired-prompts test (every model sees the same prompts): a sign-flip permutation
  test over prompts of the difference of the two models' mean episode on each prompt.
* What a design could have seen: the smallest true difference its run-level test detects with 80 % power, by
  simulating normal runs with the observed between-run spread.
* The share of a lead recovered, (model − low) / (high − low), with a bootstrap interval over runs stratified
  by model (scipy.stats.bootstrap).
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from math import comb

import numpy as np
from scipy import stats

ALPHA = 0.05
POWER = 0.8
RESAMPLES = 9999
"""Random arrangements of run labels where there are more than this many (otherwise all of them)."""
MARGIN = 0.10
"""Non-inferiority margin: a tenth of the reference model's mean (fixed before the runs, docs/protocols.md)."""
SIMULATED_STUDIES = 400
"""Studies simulated to find the smallest detectable difference."""


def _mean_difference(x, y, axis=-1):
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


# -- descriptive intervals -----------------------------------------------------------------------------------
def bootstrap_ci(values, statistic=np.mean, n_resamples: int = 2000, level: float = 0.95, seed: int = 0):
    """Percentile bootstrap interval over the given values (e.g. episodes); a single value is its own interval."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return float("nan"), float("nan")
    if len(values) == 1 or np.ptp(values) == 0:
        return float(statistic(values)), float(statistic(values))
    result = stats.bootstrap(
        (values,), statistic, n_resamples=n_resamples, confidence_level=level, method="percentile", rng=seed
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def seed_bootstrap_ci(per_seed, statistic=np.mean, n_resamples: int = 2000, level: float = 0.95, seed: int = 0):
    """Two-level bootstrap: resample training runs, then episodes within each, so that the interval carries the
    spread between runs as well as between episodes (a hierarchy that scipy's bootstrap does not resample)."""
    groups = [np.asarray(g, dtype=np.float64)[np.isfinite(g)] for g in per_seed]
    groups = [g for g in groups if len(g)]
    if not groups:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    draws = [statistic(seed_resample(groups, rng)) for _ in range(n_resamples)]
    alpha = (1 - level) / 2
    return float(np.quantile(draws, alpha)), float(np.quantile(draws, 1 - alpha))


def seed_resample(groups: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """One two-level resample: training runs with replacement, then values within each picked run."""
    picked = [groups[i] for i in rng.integers(0, len(groups), len(groups))]
    return np.concatenate([g[rng.integers(0, len(g), len(g))] for g in picked])


def mean_and_interval_over_seeds(per_seed, level: float = 0.95) -> tuple[float, float]:
    """Mean over runs and the half-width of its t interval (nan for a single run)."""
    x = np.asarray(per_seed, dtype=np.float64)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))


# -- the run-level test --------------------------------------------------------------------------------------
def run_means(groups) -> np.ndarray:
    """Each run's mean over its finite values; runs without one are left out."""
    means = [np.nanmean(g) for g in (np.asarray(g, dtype=np.float64) for g in groups) if np.isfinite(g).any()]
    return np.array(means, dtype=np.float64)


def smallest_p(n_a: int, n_b: int) -> float:
    """The smallest two-sided p-value that the permutation of run labels can reach with these run counts."""
    if n_a < 1 or n_b < 1:
        return 1.0
    return min(1.0, 2 / comb(n_a + n_b, n_a))


def testable(n_a: int, n_b: int, alpha: float = ALPHA) -> bool:
    """Whether the run-level test can reject at `alpha` at all."""
    return smallest_p(n_a, n_b) < alpha


def run_test(a, b, alternative: str = "two-sided") -> np.ndarray | float:
    """p-value of mean(a) − mean(b) under the permutation of run labels. a, b: per-run means; a leading batch
    axis tests many studies at once. nan where a side has a single run (no test: too few runs)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if min(a.shape[-1], b.shape[-1]) < 2:
        return np.full(a.shape[:-1], np.nan) if a.ndim > 1 else np.nan
    if np.ptp(np.concatenate([a, b], axis=-1), axis=-1).max() == 0:
        return np.ones(a.shape[:-1]) if a.ndim > 1 else 1.0
    result = stats.permutation_test(
        (a, b),
        _mean_difference,
        permutation_type="independent",
        vectorized=True,
        n_resamples=RESAMPLES,
        alternative=alternative,
        axis=-1,
        rng=0,
    )
    return result.pvalue if a.ndim > 1 else float(result.pvalue)


def difference_interval(a, b, level: float = 0.95) -> tuple[float, float]:
    """The run-level interval of mean(a) − mean(b): the permutation test inverted (its p-value is monotone in a
    shift of a), by bisection; (−inf, inf) where the run counts cannot reject at (1 − level) / 2."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    tail = (1 - level) / 2
    if len(a) < 1 or len(b) < 1 or 1 / comb(len(a) + len(b), len(a)) >= tail:
        return -np.inf, np.inf
    diff = float(a.mean() - b.mean())
    scale = float(np.ptp(a) + np.ptp(b)) + 1e-9

    def bisect(alternative: str, outside: float) -> float:
        # `outside`: a shift the one-sided test rejects; `diff`: one it does not.
        inside = diff
        for _ in range(60):
            mid = (inside + outside) / 2
            (inside, outside) = (inside, mid) if run_test(a - mid, b, alternative) < tail else (mid, outside)
        return inside

    return bisect("greater", diff - 4 * scale), bisect("less", diff + 4 * scale)


def detectable(n_a: int, n_b: int, spread: float, power: float = POWER, alpha: float = ALPHA, seed: int = 0) -> float:
    """The smallest true difference that the run-level test detects (p < alpha) in `power` of simulated studies:
    n_a and n_b normal runs with standard deviation `spread` (the observed between-run spread of run means);
    inf where the run counts cannot reject."""
    if not testable(n_a, n_b, alpha) or not np.isfinite(spread):
        return np.inf
    return 0.0 if spread == 0 else float(_detectable_in_spreads(n_a, n_b, power, alpha, seed) * spread)


@functools.lru_cache
def _detectable_in_spreads(n_a: int, n_b: int, power: float, alpha: float, seed: int) -> float:
    """`detectable` in units of the between-run spread: the test is scale-free, so one simulation serves every
    claim with the same run counts."""
    rng = np.random.default_rng(seed)
    z_a, z_b = rng.standard_normal((SIMULATED_STUDIES, n_a)), rng.standard_normal((SIMULATED_STUDIES, n_b))
    hit = lambda delta: np.mean(run_test(delta + z_a, z_b) < alpha) >= power  # noqa: E731
    high = 1.0
    while not hit(high):
        high *= 2
        if high > 1e3:
            return np.inf
    low = 0.0
    for _ in range(12):
        mid = (low + high) / 2
        low, high = (low, mid) if hit(mid) else (mid, high)
    return high


def pooled_spread(a, b) -> float:
    """The between-run standard deviation of run means, pooled over two models (nan with fewer than 3 runs)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    dof = len(a) + len(b) - 2
    if dof < 1:
        return np.nan
    ss = ((a - a.mean()) ** 2).sum() + ((b - b.mean()) ** 2).sum()
    return float(np.sqrt(ss / dof))


def paired_test(differences) -> float:
    """The second reading: two-sided sign-flip permutation p of the mean paired difference (one per prompt)."""
    d = np.asarray(differences, dtype=np.float64)
    d = d[np.isfinite(d)]
    if len(d) == 0 or not d.any():
        return 1.0
    result = stats.permutation_test(
        (d,), np.mean, permutation_type="samples", vectorized=True, n_resamples=RESAMPLES, rng=0
    )
    return float(result.pvalue)


@dataclass
class Comparison:
    """Two models compared on their runs: A − B, its interval, the tests and what the design could have seen."""

    mean_a: float
    mean_b: float
    runs_a: int
    runs_b: int
    p: float
    low: float
    high: float
    detectable: float
    margin: float = np.nan
    p_paired: float = np.nan

    @property
    def difference(self) -> float:
        return self.mean_a - self.mean_b

    @property
    def testable(self) -> bool:
        return testable(self.runs_a, self.runs_b)

    def non_inferior(self, higher_is_better: bool = True) -> bool:
        """A no worse than B by more than the margin: the interval's worse end inside the margin."""
        return self.low > -self.margin if higher_is_better else self.high < self.margin

    def inferior(self, higher_is_better: bool = True) -> bool:
        """A worse than B by more than the margin: the whole interval beyond it."""
        return self.high < -self.margin if higher_is_better else self.low > self.margin


def compare_runs(a_groups, b_groups, margin: float = np.nan, paired=None) -> Comparison:
    """A against B from per-run values (a list of arrays each): means of run means, the run-level test and
    interval, the smallest detectable difference; `paired`: the per-prompt differences for the second reading."""
    a, b = run_means(a_groups), run_means(b_groups)
    low, high = difference_interval(a, b)
    return Comparison(
        mean_a=float(a.mean()),
        mean_b=float(b.mean()),
        runs_a=len(a),
        runs_b=len(b),
        p=run_test(a, b) if len(a) and len(b) else np.nan,
        low=low,
        high=high,
        detectable=detectable(len(a), len(b), pooled_spread(a, b)),
        margin=margin,
        p_paired=paired_test(paired) if paired is not None else np.nan,
    )


def contrast_test(arms: list[np.ndarray], weights: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """A linear contrast Σ w·mean of several models' run means: (estimate, two-sided p, lower end of its
    interval), Welch's t with Satterthwaite's degrees of freedom; nan where a model has fewer than 2 runs."""
    arms = [np.asarray(x, dtype=np.float64) for x in arms]
    estimate = float(sum(w * x.mean() for w, x in zip(weights, arms)))
    if any(len(x) < 2 for x in arms):
        return estimate, np.nan, np.nan
    terms = np.array([w**2 * x.var(ddof=1) / len(x) for w, x in zip(weights, arms)])
    se = float(np.sqrt(terms.sum()))
    if se == 0:
        return estimate, 1.0 if estimate == 0 else 0.0, estimate
    dof = terms.sum() ** 2 / sum(t**2 / (len(x) - 1) for t, x in zip(terms, arms))
    p = float(2 * stats.t.sf(abs(estimate) / se, dof))
    return estimate, p, float(estimate - stats.t.ppf(0.5 + level / 2, dof) * se)


def recovered_share(model, low, high, level: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """(model − low) / (high − low) of run means, with a percentile bootstrap interval that resamples each
    model's runs (stratified); nan interval where a model has fewer than 2 runs."""
    arms = [np.asarray(x, dtype=np.float64) for x in (model, low, high)]

    def share(m, lo, hi, axis=-1):
        return (np.mean(m, axis=axis) - np.mean(lo, axis=axis)) / (np.mean(hi, axis=axis) - np.mean(lo, axis=axis))

    point = float(share(*arms))
    if any(len(x) < 2 for x in arms):
        return point, np.nan, np.nan
    # Resamples in which Large's runs do not lead Small's give an infinite or undefined share: the interval says so.
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        result = stats.bootstrap(
            arms, share, n_resamples=RESAMPLES, confidence_level=level, method="percentile", vectorized=True, rng=seed
        )
    return point, float(result.confidence_interval.low), float(result.confidence_interval.high)
