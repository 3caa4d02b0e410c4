"""The study's figures (matplotlib); `hmg.io.save_figure` writes them."""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from hmg.evaluate import metrics
from hmg.io import read_jsonl

matplotlib.use("Agg")  # the study writes its figures headless, in a notebook too


def learning_curves(runs: dict[str, str | os.PathLike]):
    """Training and validation MSE against step, a panel for pretraining (next observation) and one for the
    action models, each where `runs` (a label to a run directory) holds such runs."""
    logs = {}
    for label, run_dir in runs.items():
        regime = json.loads((Path(run_dir) / "config.json").read_text())["train"]["regime"]
        kind = "pretrain" if regime == "pretrain" else "action"
        logs.setdefault(kind, {})[label] = read_jsonl(Path(run_dir) / "log.jsonl")
    titles = {
        "pretrain": "pretraining: next-observation MSE (normalised)",
        "action": "action MSE (train faint, validation dots)",
    }
    kinds = [k for k in titles if k in logs]
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.5 * len(kinds), 4), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        for label, log in logs[kind].items():
            (line,) = ax.plot([e["step"] for e in log], [e["train_mse"] for e in log], alpha=0.5, lw=1)
            val = [(e["step"], e["val_mse"]) for e in log if "val_mse" in e]
            ax.plot(*zip(*val), "o-", color=line.get_color(), ms=3, label=f"{label} (val)")
        ax.set(title=titles[kind], xlabel="optimiser step", yscale="log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return fig


def episode_lengths(records_by_model: dict[str, list[dict]], title: str, cap_s: float | None = None):
    """Box plots of episode length (s) per model, with every episode as a dot (the paper's Figs. 5-6)."""
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(records_by_model), 4))
    names = list(records_by_model)
    seconds = [metrics.seconds(records_by_model[m]) for m in names]
    ax.boxplot(seconds, showmeans=True, widths=0.5)
    ax.set_xticks(range(1, len(names) + 1), names)
    rng = np.random.default_rng(0)
    for i, s in enumerate(seconds, start=1):
        ax.scatter(i + rng.uniform(-0.15, 0.15, len(s)), s, s=6, alpha=0.4, color="k", zorder=3)
    if cap_s is not None:
        ax.axhline(cap_s, ls="--", color="grey", lw=1, label=f"cap {cap_s:g} s")
        ax.legend(loc="lower right", fontsize=8)
    ax.set(ylabel="episode length (s), prompt included", title=title)
    ax.grid(axis="y", alpha=0.3)
    return fig


def survival_against_push(table, expert: str = "expert"):
    """Survival after a push against its impulse, one line per model with its 95 % interval band."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for model, rows in table.groupby("model", sort=False):
        style = {"color": "k", "ls": "--"} if model == expert else {}
        (line,) = ax.plot(rows["impulse (N·s)"], rows["survival"], "o-", ms=3, label=model, **style)
        ax.fill_between(rows["impulse (N·s)"], rows["low"], rows["high"], color=line.get_color(), alpha=0.12)
    ax.set(
        xlabel="push on the pelvis at the prompt's end (N·s)",
        ylabel="share of episodes standing",
        ylim=(-0.02, 1.02),
        title="Survival against push (95 % CI over seeds and episodes)",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def survival_curves(curves: dict, title: str, expert: str = "expert"):
    """Share of episodes not yet fallen against time; `curves` maps a model to (seconds, share)."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for model, (t, alive) in curves.items():
        ax.plot(t, alive, label=model, **({"color": "k", "ls": "--"} if model == expert else {}))
    ax.set(xlabel="time (s), prompt included", ylabel="share of episodes not fallen", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig
