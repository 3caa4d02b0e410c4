"""The data-scaling curve and the data worth of pretraining.

Every size is a nested subset of Large: its first r rollouts per snippet (start- and random-start ones in
proportion; below one, the first rollout of a share of the snippets), trained from scratch or fine-tuned
from the pretraining runs.
The data worth of pretraining is the from-scratch data that reaches the fine-tuned model's mean episode
length, read off the scratch curve (linear in log transitions), as a multiple of the fine-tuning set.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.ticker import NullFormatter

from hmg.evaluate import inference
from hmg.io import save_figure, save_table
from hmg.mocapact.dataset import describe, kept_episodes, read_split
from hmg.study.evaluation import interval, seed_groups
from hmg.study.study import RIVAL, ModelSpec, Study

REGIMES = ("scratch", "finetune")
PSEUDO_REGIME = "pseudo-labels"
"""The rival's regime on the curve: trained on Large's observations, its action data Small's (hmg.study.pseudo)."""
RESAMPLES = 2000


def transitions(study: Study, spec: ModelSpec) -> int:
    """Transitions (control steps) of a model's training set."""
    data_dir = study.paths.dataset(spec.data)
    infos = describe(data_dir, read_split(data_dir, "train"), check_episodes=False)
    snippets = [s for c in infos for s in c.snippets]
    return sum(s.lengths[i] for s, kept in zip(snippets, kept_episodes(snippets, spec.fraction)) for i in kept)


def scaling_names(study: Study) -> list[str]:
    """Every model of the curve, scratch sizes first, the rival last (where study.extras includes it)."""
    return [n for regime in REGIMES for n in study.scaling_names(regime)] + [RIVAL] * study.config.includes("rival")


def action_data(study: Study, name: str) -> ModelSpec:
    """The set with the expert's actions that a model learnt from: its training set, and for the rival Small,
    on which its inverse-dynamics model was trained."""
    return study.models["MoCapAct-Small" if name == RIVAL else name]


def action_transitions(study: Study, name: str) -> int:
    return transitions(study, action_data(study, name))


def regime_of(study: Study, name: str) -> str:
    return PSEUDO_REGIME if name == RIVAL else study.models[name].regime


def protocols(study: Study) -> dict[str, tuple[str, list[str], str]]:
    """The curve's protocols: id -> (split, the record conditions pooled, title)."""
    cfg = study.config
    out = {"paper": ("val", ["val"], "the paper's protocol, validation behaviours")}
    if not cfg.scaling_stress:
        return out
    if cfg.pushes:
        out["push"] = ("all", [f"push{p:g}" for p in cfg.pushes], "pushes, every behaviour")
    if cfg.long_seconds:
        out["noise"] = ("val", ["long"], "long horizon with execution noise")
    return out


def scaling_table(study: Study, records: dict) -> pd.DataFrame:
    """`scaling.csv`: one row per regime, size and protocol, with 95 % intervals (seeds, then episodes)."""
    sizes = {n: (study.models[n], action_transitions(study, n)) for n in scaling_names(study)}
    rows = []
    for protocol, (split, conditions, _) in protocols(study).items():
        for name, (spec, n) in sizes.items():
            groups = seed_groups(records, name, conditions)
            if not groups:
                continue
            mean, low, high = interval(groups)
            rows.append(
                {
                    "regime": regime_of(study, name),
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
        "Large by rollouts per snippet, from scratch and fine-tuned from the pretraining runs (steps: the models "
        f"table), and {RIVAL}, trained on Large's observations labelled by an inverse-dynamics model trained on Small "
        "(regime `pseudo-labels`). `transitions`: those with the expert's actions that each model learnt from (for "
        f"{RIVAL}, Small's). 95 % intervals over training seeds, then episodes. The paper has three points (Small, "
        "Large, HMG).",
    )
    save_figure(scaling_figure(study, table), study.figures, "scaling")
    return table


def scaling_figure(study: Study, table: pd.DataFrame):
    titles = {protocol: title for protocol, (_, _, title) in protocols(study).items()}
    shown = list(dict.fromkeys(table["protocol"]))
    fig, axes = plt.subplots(1, len(shown), figsize=(4.2 * len(shown), 3.6), squeeze=False)
    for ax, protocol in zip(axes[0], shown):
        for regime, style, label, dodge in (
            ("scratch", "o-", "from scratch", 1.0),
            ("finetune", "s--", "pretrained, fine-tuned", 1.0),
            (PSEUDO_REGIME, "^", "pseudo-labels (IDM on Small; Large's observations), drawn right of Small", 1.12),
        ):
            rows = table[(table.protocol == protocol) & (table.regime == regime)].sort_values("transitions")
            if rows.empty:
                continue
            ax.errorbar(
                rows.transitions * dodge,
                rows.mean_length_s,
                yerr=[rows.mean_length_s - rows.low, rows.high - rows.mean_length_s],
                fmt=style,
                capsize=3,
                label=label,
            )
            for r in rows.itertuples():
                at = (r.transitions * dodge, r.mean_length_s)
                ax.annotate(r.model, at, fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set(xscale="log", xlabel="training transitions with the expert's actions", title=titles[protocol])
        ax.xaxis.set_minor_formatter(NullFormatter())  # label the decades only
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].set_ylabel("mean episode length (s)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=7)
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


def data_worth(study: Study, records: dict) -> pd.DataFrame:
    """`data_worth.csv`: for each fine-tuned size, the from-scratch data of the same mean validation episode
    as a multiple of its fine-tuning set, with a 95 % bootstrap interval (seeds, then episodes, of every model
    of the comparison). relation '>' (or '<'): the fine-tuned model outlasts the largest scratch size (or
    falls short of the smallest), and the multiplier is that bound."""
    scratch = study.scaling_names("scratch")
    sizes = {n: transitions(study, study.models[n]) for n in scratch}
    log_n = np.log(np.array([sizes[n] for n in scratch], dtype=float))
    scratch_groups = [seed_groups(records, n, "val") for n in scratch]
    small = study.rollouts_of(study.models["MoCapAct-Small"])
    rng = np.random.default_rng(0)
    rows = []
    for name in [*study.scaling_names("finetune"), RIVAL]:
        groups = seed_groups(records, name, "val")
        if not groups or not all(scratch_groups):
            continue
        n_ft = action_transitions(study, name)
        lengths = np.array([np.concatenate(g).mean() for g in scratch_groups])
        at, relation = crossing(log_n, lengths, float(np.concatenate(groups).mean()))
        draws = []
        for _ in range(RESAMPLES):
            curve = np.array([inference.seed_resample(g, rng).mean() for g in scratch_groups])
            draws.append(np.exp(crossing(log_n, curve, inference.seed_resample(groups, rng).mean())[0]) / n_ft)
        # beyond the curve's ends the multiplier is a bound, the end of the curve, with no interval
        low, high = np.percentile(draws, [2.5, 97.5]) if relation == "=" else (np.nan, np.nan)
        multiplier = float(np.exp(at) / n_ft)
        rows.append(
            {
                "model": name,
                "fraction": study.rollouts_of(action_data(study, name)) / small,
                "transitions": n_ft,
                "relation": relation,
                "multiplier": multiplier,
                "low": float(low),
                "high": float(high),
                "reads": f"{multiplier:.3g}x [{low:.3g}, {high:.3g}]"
                if relation == "="
                else f"{relation} {multiplier:.3g}x",
            }
        )
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "data_worth",
        f"The data worth of pretraining, scale `{study.scale}`: the from-scratch training set that lasts as long as "
        f"each fine-tuned model (and {RIVAL}, whose action data is Small) on the validation behaviours (the paper's "
        "protocol), interpolated on the scratch curve in log transitions, as a multiple of the fine-tuning set "
        "(`fraction`: its share of Small). "
        "relation `>`: the fine-tuned model outlasts the largest scratch size, so the multiplier is a lower bound "
        "(the largest size over the fine-tuning set), with no interval; `<`: it falls short of the smallest, an "
        "upper bound. `=`: inside the curve, with a 95 % bootstrap interval of the crossing (seeds, then episodes, "
        "of every model of the comparison).",
    )
    return table
