"""The data-scaling curve and the data worth of pretraining.

Every size is a nested subset of Large: its first r rollouts per snippet (start- and random-start ones in
proportion), trained from scratch at the budget N, or fine-tuned from the one pretraining run at N/5.
The data worth of pretraining is the from-scratch data that reaches the fine-tuned model's mean episode
length, read off the scratch curve (linear in log transitions), as a multiple of the fine-tuning set.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.ticker import NullFormatter

from hmg.evaluate import metrics
from hmg.io import save_figure, save_table
from hmg.mocapact.dataset import describe, read_split
from hmg.study.steps import ModelSpec, Study, per_seed, stress_conditions

REGIMES = ("scratch", "finetune")
# A protocol of the curve: (its split, its conditions in the records, what it measures).
PROTOCOLS = {
    "paper": ("val", lambda study: ["val"], "the paper's protocol, validation behaviours"),
    "push": (
        "all",
        lambda study: [c for c in stress_conditions(study) if c.startswith("push")],
        "pushes, every behaviour",
    ),
    "noise": ("val", lambda study: ["long"] if study.config.long_seconds else [], "long horizon with execution noise"),
}
RESAMPLES = 2000


def transitions(study: Study, spec: ModelSpec) -> int:
    """Transitions (control steps) of a model's training set."""
    data_dir = study.paths.dataset(spec.data)
    infos = describe(data_dir, read_split(data_dir, "train"), check_episodes=False)
    return sum(s.lengths[i] for c in infos for s in c.snippets for i in s.episodes(spec.fraction))


def scaling_names(study: Study) -> list[str]:
    """Every model of the curve, scratch sizes first."""
    return [n for regime in REGIMES for n in study.scaling_names(regime)]


def _groups(records: dict, name: str, conditions: list[str]) -> list[np.ndarray]:
    """Per training seed, the episode lengths (s) of all `conditions` pooled."""
    by_condition = [per_seed(records, name, c) for c in conditions]
    return [np.concatenate([metrics.seconds(r) for r in seed]) for seed in zip(*by_condition)]


def scaling_table(study: Study, records: dict) -> pd.DataFrame:
    """`scaling.csv`: one row per regime, size and protocol, with 95 % intervals (seeds, then episodes)."""
    sizes = {n: (study.models[n], transitions(study, study.models[n])) for n in scaling_names(study)}
    rows = []
    for protocol, (split, conditions, _) in PROTOCOLS.items():
        conditions = conditions(study)
        if not conditions:
            continue
        for name, (spec, n) in sizes.items():
            groups = _groups(records, name, conditions)
            if not groups:
                continue
            mean = float(np.concatenate(groups).mean())
            low, high = metrics.seed_bootstrap_ci(groups)
            rows.append(
                {
                    "regime": spec.regime,
                    "model": name,
                    "rollouts_per_snippet": study.rollouts_of(spec),
                    "transitions": n,
                    "seeds": len(groups),
                    "episodes": sum(map(len, groups)),
                    "protocol": protocol,
                    "split": split,
                    "mean_length_s": mean,
                    "low": low,
                    "high": high,
                }
            )
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "scaling",
        f"Data scaling, scale `{study.scale}`: mean episode length (s) against the training set, nested subsets of "
        "Large by rollouts per snippet, from scratch at the budget N and fine-tuned from the pretraining run at "
        "N/5; 95 % intervals over training seeds, then episodes. The paper has three points (Small, Large, HMG).",
    )
    save_figure(scaling_figure(study, table), study.figures, "scaling")
    return table


def scaling_figure(study: Study, table: pd.DataFrame):
    protocols = list(dict.fromkeys(table["protocol"]))
    fig, axes = plt.subplots(1, len(protocols), figsize=(4.2 * len(protocols), 3.6), squeeze=False)
    for ax, protocol in zip(axes[0], protocols):
        for regime, style in (("scratch", "o-"), ("finetune", "s--")):
            rows = table[(table.protocol == protocol) & (table.regime == regime)].sort_values("transitions")
            if rows.empty:
                continue
            ax.errorbar(
                rows.transitions,
                rows.mean_length_s,
                yerr=[rows.mean_length_s - rows.low, rows.high - rows.mean_length_s],
                fmt=style,
                capsize=3,
                label="from scratch (N steps)" if regime == "scratch" else "pretrained, fine-tuned (N/5)",
            )
            for r in rows.itertuples():
                ax.annotate(
                    r.model, (r.transitions, r.mean_length_s), fontsize=6, xytext=(3, 3), textcoords="offset points"
                )
        ax.set(xscale="log", xlabel="training transitions", title=PROTOCOLS[protocol][2])
        ax.xaxis.set_minor_formatter(NullFormatter())  # label the decades only
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].set_ylabel("mean episode length (s)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=7)
    fig.suptitle(f"Data scaling, scale `{study.scale}` (95 % CI over seeds and episodes)", fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig


def crossing(log_n: np.ndarray, lengths: np.ndarray, target: float) -> tuple[float, str]:
    """(log transitions, relation) where the scratch curve, linear between its sizes (smallest first),
    first reaches `target`; beyond its ends the nearest end with relation '>' or '<'."""
    if target < lengths[0]:
        return log_n[0], "<"
    for i in range(len(lengths) - 1):
        lo, hi = lengths[i], lengths[i + 1]
        if min(lo, hi) <= target <= max(lo, hi) and hi != lo:
            return log_n[i] + (target - lo) / (hi - lo) * (log_n[i + 1] - log_n[i]), "="
        if target == lo:
            return log_n[i], "="
    return (log_n[-1], "=") if target == lengths[-1] else (log_n[-1], ">")


def _resampled_mean(groups: list[np.ndarray], rng: np.random.Generator) -> float:
    picked = [groups[i] for i in rng.integers(0, len(groups), len(groups))]
    return float(np.concatenate([g[rng.integers(0, len(g), len(g))] for g in picked]).mean())


def data_worth(study: Study, records: dict) -> pd.DataFrame:
    """`data_worth.csv`: for each fine-tuned size, the from-scratch data of the same mean validation episode
    as a multiple of its fine-tuning set, with a 95 % bootstrap interval (seeds, then episodes, of every model
    of the comparison). relation '>' (or '<'): the fine-tuned model outlasts the largest scratch size (or
    falls short of the smallest), and the multiplier is that bound."""
    scratch = study.scaling_names("scratch")
    sizes = {n: transitions(study, study.models[n]) for n in scratch}
    log_n = np.log(np.array([sizes[n] for n in scratch], dtype=float))
    scratch_groups = [_groups(records, n, ["val"]) for n in scratch]
    small = study.rollouts_of(study.models["MoCapAct-Small"])
    rng = np.random.default_rng(0)
    rows = []
    for name in study.scaling_names("finetune"):
        groups = _groups(records, name, ["val"])
        if not groups or not all(scratch_groups):
            continue
        n_ft = transitions(study, study.models[name])
        lengths = np.array([np.concatenate(g).mean() for g in scratch_groups])
        at, relation = crossing(log_n, lengths, float(np.concatenate(groups).mean()))
        draws = []
        for _ in range(RESAMPLES):
            curve = np.array([_resampled_mean(g, rng) for g in scratch_groups])
            draws.append(np.exp(crossing(log_n, curve, _resampled_mean(groups, rng))[0]) / n_ft)
        low, high = np.percentile(draws, [2.5, 97.5])
        rows.append(
            {
                "model": name,
                "fraction": study.rollouts_of(study.models[name]) / small,
                "transitions": n_ft,
                "relation": relation,
                "multiplier": float(np.exp(at) / n_ft),
                "low": float(low),
                "high": float(high),
            }
        )
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "data_worth",
        f"The data worth of pretraining, scale `{study.scale}`: the from-scratch training set that lasts as long as "
        "each fine-tuned model on the validation behaviours (the paper's protocol), interpolated on the scratch "
        "curve in log transitions, as a multiple of the fine-tuning set (`fraction`: its share of Small). "
        "relation `>`: the fine-tuned model outlasts the largest scratch size, so the multiplier is a lower bound; "
        "`<`: it falls short of the smallest. 95 % bootstrap over seeds, then episodes.",
    )
    return table
