"""`make calibrate`: the sweep that picks the default scale's training recipe.

    python -m hmg calibrate --scale default

Each point of `params/<scale>.yaml` calibration.points is one training run (the scale's train
parameters, then the point's own: regime, data, lr, dropout, steps, ...), trained `calibration.jobs`
at a time, then measured three ways: the offline validation MSE (best and at the end), motion completion
on the validation behaviours (the paper's protocol, 15 s), and the share still standing after a push on
the pelvis (the stress protocol, where the paper's protocol saturates). Fine-tuning points start from the
study's own pretraining run. The table and figure go to the scale's figures (`calibration.*`); the
chosen recipe is then written into the params file by hand, and the report quotes the table.

The budget N (train.budget) is chosen from calibration.budgets by the paper's regime: Small and Large
trained from scratch for N steps, N is the smallest budget at which Small's validation MSE has stopped
improving over the last third of its run while Large's still improves, among the budgets whose study
(every training run at N and N/5, estimated from these runs' pace) fits calibration.minutes. Where no
budget meets the rule, the largest that fits is chosen and the table says the rule is not met
(`calibration_budget.*`).
"""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hmg.config import budget_steps
from hmg.evaluate import metrics
from hmg.evaluate.rollout import evaluate
from hmg.io import read_jsonl, save_figure, save_table
from hmg.learn.train import train
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.study.study import PRETRAIN, ModelSpec, Study
from hmg.study.training import in_parallel, train_model


def point_name(point: dict) -> str:
    return "-".join(f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in sorted(point.items()))


def train_point(study: Study, point: dict) -> dict:
    spec = ModelSpec(point["regime"], point["data"], point.get("fraction", 1.0))
    extra = {k: v for k, v in point.items() if k not in ("regime", "data", "fraction", "seed")}
    cfg = study.train_config(spec, point.get("seed", 0), **extra)
    return train(cfg, study.paths.calibration / point_name(point), study.paths, progress=False)


def budget_point(data: str, steps: int) -> dict:
    """A budget run: from scratch for `steps`, validated 24 times (the rule reads its last third)."""
    return {"regime": "scratch", "data": data, "steps": steps, "val_interval": max(1, steps // 24)}


def budget_points(study: Study) -> list[dict]:
    return [budget_point(d, n) for n in study.params.calibration.budgets for d in SETS]


def calibrate(study: Study, progress: bool = True) -> pd.DataFrame:
    section, paths = study.params.calibration, study.paths
    points, push = section.points, section.push
    if not points and not section.budgets:
        raise ValueError(f"{study.params.path}: calibration.points and budgets are empty; nothing to sweep")
    budget = [p for p in budget_points(study) if p not in points]
    in_parallel(train_point, [(study, p) for p in budget], section.jobs, "budget runs", progress)
    if section.budgets:
        budget_table(study)
    if any(p.get("regime") == "finetune" for p in points):
        train_model(study, PRETRAIN, 0, progress)
    records = in_parallel(train_point, [(study, p) for p in points], section.jobs, "calibration runs", progress)
    paper = study.params.rollout_config(episodes_per_clip=section.prompts)
    pushed = study.params.rollout_config(
        episodes_per_clip=1, push=float(push), max_steps=paper.prompt_steps + round(3.0 / CONTROL_TIMESTEP)
    )
    val = study.clips(["val"])
    every = study.clips(["train", "val"])
    rows = []
    for point, record in zip(points, records):
        run = paths.calibration / point_name(point)
        log = read_jsonl(run / "log.jsonl")
        config = json.loads((run / "config.json").read_text())
        completion = evaluate(run, val, paths.clips, paper, progress=False)
        standing = evaluate(run, every, paths.clips, pushed, progress=False)
        rows.append(
            {
                "regime": point["regime"],
                "data": config["train"]["data"],
                "share of the set": config["train"]["fraction"],
                "lr": config["train"]["lr"],
                "dropout": config["model"]["dropout"],
                "steps": config["train"]["steps"],
                "best val MSE": record["best_val_mse"],
                "at step": record["best_step"],
                "final val MSE": [entry["val_mse"] for entry in log if "val_mse" in entry][-1],
                "final train MSE": float(np.mean([entry["train_mse"] for entry in log[-5:]])),
                "val episodes": len(completion),
                "mean length (s)": metrics.seconds(completion).mean(),
                f"reached {paper.max_steps * CONTROL_TIMESTEP:g} s": float(np.mean([r["capped"] for r in completion])),
                f"standing after {push:g} N·s": float(np.mean([not r["fell"] for r in standing])),
                "training time (min)": record["wall_s"] / 60,
            }
        )
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    save_table(
        table,
        paths.figures,
        "calibration",
        f"Calibration sweep, scale `{study.scale}` (`make calibrate`), one seed per point: offline "
        "validation MSE of the normalised target, motion completion on the validation behaviours "
        f"({paper.episodes_per_clip} prompts each, {paper.max_steps * CONTROL_TIMESTEP:g}-s cap), and the share of "
        "all behaviours still "
        f"standing 3 s after a {push:g} N·s push on the pelvis.",
    )
    save_figure(_figure(table, push), paths.figures, "calibration")
    return table


def _figure(table: pd.DataFrame, push: float):
    fig, (mse_ax, push_ax) = plt.subplots(1, 2, figsize=(10, 3.8))
    for regime_data, rows in table.groupby(["regime", "data"], sort=False):
        labels = [
            f"lr {r.lr:g}, drop {r.dropout:g}, {r.steps} st" + ("" if r[2] == 1 else f", x{r[2]:g}")
            for r in rows.itertuples(index=False)
        ]
        mse_ax.scatter(labels, rows["best val MSE"], label=" on ".join(regime_data))
        push_ax.scatter(labels, rows[f"standing after {push:g} N·s"], label=" on ".join(regime_data))
    mse_ax.set(yscale="log", ylabel="best validation MSE", title="offline")
    push_ax.set(ylabel=f"standing after {push:g} N·s", ylim=(-0.02, 1.02), title="closed loop, pushed")
    for ax in (mse_ax, push_ax):
        ax.tick_params(axis="x", rotation=70, labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return fig


SETS = ("small", "large")


def last_third_gain(log: list[dict], steps: int) -> float:
    """How much the last third of a run lowered its best validation MSE, as a share of the best before."""
    val = [(e["step"], e["val_mse"]) for e in log if "val_mse" in e]
    before = min((v for step, v in val if step <= 2 * steps / 3), default=np.nan)
    after = min((v for step, v in val if step > 2 * steps / 3), default=np.nan)
    return float((before - min(before, after)) / before)


def study_runs(study: Study) -> tuple[int, int]:
    """(runs of N steps, runs of N/5 steps) that the study trains, pretraining included."""
    counts = {"scratch": 1, "finetune": 0}
    for name, spec in study.models.items():
        counts[spec.regime] += len(study.seeds_of(name))
    return counts["scratch"], counts["finetune"]


def budget_table(study: Study) -> pd.DataFrame:
    """`calibration_budget.*`: per candidate N, how Small's and Large's validation MSE move over the last third
    of their runs, the study's estimated training time, and the chosen N."""
    section, paths, params = study.params.calibration, study.paths, study.params
    full, short = study_runs(study)
    jobs = max(1, study.config.jobs)
    rows, logs, paces = [], {}, []
    for n in sorted(section.budgets):
        row = {"N": n, "fine-tuning N/5": budget_steps(n, "finetune")}
        for data in SETS:
            run = paths.calibration / point_name(budget_point(data, n))
            log, record = read_jsonl(run / "log.jsonl"), json.loads((run / "record.json").read_text())
            logs[(data, n)] = log
            config = json.loads((run / "config.json").read_text())
            row[f"{data}: best val MSE"] = record["best_val_mse"]
            row[f"{data}: at step"] = record["best_step"]
            row[f"{data}: epochs"] = n * config["train"]["batch_size"] / config["train_windows"]
            row[f"{data}: last-third gain"] = last_third_gain(log, n)
            paces.append(record["wall_s"] / n)
        row["small stopped"] = row["small: last-third gain"] <= section.tolerance
        row["large improves"] = row["large: last-third gain"] > section.tolerance
        rows.append(row)
    table = pd.DataFrame(rows)
    pace = min(paces)  # s per step: the least slowed run (another job on the machine only slows a run)
    table["study training (min, est.)"] = pace * (full * table["N"] + short * table["fine-tuning N/5"]) / jobs / 60
    table["fits the time budget"] = not section.minutes or table["study training (min, est.)"] <= section.minutes
    fits = table[table["fits the time budget"]]
    meets = fits[fits["small stopped"] & fits["large improves"]]
    chosen = meets["N"].min() if len(meets) else (fits["N"].max() if len(fits) else table["N"].min())
    table["chosen"] = table["N"] == chosen
    rule_met = bool(len(meets))
    verdict = (
        f"N = {chosen} meets the rule."
        if rule_met
        else f"No budget meets the rule within the time budget: N = {chosen}, the largest that fits, is chosen, and "
        "Small's validation MSE still improves at its end there, so Small is not yet past its data."
    )
    save_table(
        table,
        paths.figures,
        "calibration_budget",
        f"The budget N, scale `{study.scale}` (`make calibrate`): MoCapAct-Small and MoCapAct-Large from scratch for N "
        f"steps each (one seed). The paper's regime: Small's validation MSE has stopped improving over the last third "
        f"of its run (gain <= {section.tolerance:.0%}) while Large's still improves; the study trains {full} runs of "
        f"N steps and {short} of N/5 ({jobs} at a time), estimated at these runs' best pace ({pace:.3f} s per step) "
        f"against a time budget of {section.minutes:g} min. {verdict} "
        f"params/{study.scale}.yaml has train.budget = {params.budget}.",
    )
    save_figure(_budget_figure(logs, sorted(section.budgets), chosen), paths.figures, "calibration_budget")
    return table


def _budget_figure(logs: dict, budgets: list[int], chosen: int):
    fig, axes = plt.subplots(1, len(budgets), figsize=(3.6 * len(budgets), 3.4), squeeze=False, sharey=True)
    for ax, n in zip(axes[0], budgets):
        for data, style in zip(SETS, (":", "-")):
            val = [(e["step"], e["val_mse"]) for e in logs[(data, n)] if "val_mse" in e]
            ax.plot(*zip(*val), style, marker="o", ms=3, label=f"{data}")
        ax.axvspan(2 * n / 3, n, color="grey", alpha=0.12, label="last third")
        ax.set(title=f"N = {n}" + (" (chosen)" if n == chosen else ""), xlabel="optimiser step", yscale="log")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].set_ylabel("validation MSE (from scratch)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig
