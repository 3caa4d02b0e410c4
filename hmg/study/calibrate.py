"""`make calibrate`: the sweep that picks the default scale's training recipe.

    python -m hmg calibrate --scale default

Each point of `params/<scale>.yaml` calibration.points is one training run (the scale's train
parameters for its regime and data, then the point's own: lr, warmup, fraction, ...) at the calibration
seed, which the study does not use, trained `calibration.jobs` at a time, then measured three ways: the
offline validation MSE (best, and where it stopped), motion completion on the validation behaviours (the
paper's protocol, 15 s), and the share still standing after a push on the pelvis. Fine-tuning points start
from the calibration's own pretraining run (the study's recipe, the calibration seed). The table and
figure go to the scale's figures (`calibration.*`); the chosen recipe is then written into the params file
by hand, and the report quotes the table.

The sizes and the budget N (`calibration_budget.*`): Small is sized so that MoCapAct-Small from scratch runs
out of data (stops by patience while its training MSE still falls) well inside its cap; MoCapAct-Large's point
trains to the largest candidate N, and each N reads its validation MSE and whether it still improved there.
N is the largest candidate whose study (every run on Large at N, the runs on Small at the calibration
points' steps, at their pace) fits calibration.minutes.
"""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hmg.evaluate import metrics
from hmg.evaluate.rollout import evaluate
from hmg.io import read_jsonl, save_figure, save_table
from hmg.learn.train import train
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.study.study import PRETRAIN, ModelSpec, Study
from hmg.study.training import in_parallel


def point_name(point: dict) -> str:
    return "-".join(f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in sorted(point.items()))


def train_point(study: Study, point: dict | None) -> dict:
    """One point's run: the study's recipe for its regime and data, then the point's own settings, at the
    calibration seed; MoCapAct-Large's at the largest candidate N (a constant rate after warm-up makes a
    shorter budget a prefix of it). None: the calibration's own pretraining run."""
    if point is None:
        cfg = study.train_config(PRETRAIN, study.params.calibration.seed)
        return train(cfg, pretraining_run(study), study.paths, progress=False)
    spec = ModelSpec(point["regime"], point["data"], point.get("fraction", 1.0))
    extra = {k: v for k, v in point.items() if k not in ("regime", "data", "fraction")}
    if spec.data == "large" and study.params.calibration.budgets and "steps" not in extra:
        extra["steps"] = max(study.params.calibration.budgets)
    if spec.regime == "finetune":
        extra["init"] = str(pretraining_run(study))
    cfg = study.train_config(spec, study.params.calibration.seed, **extra)
    return train(cfg, study.paths.calibration / point_name(point), study.paths, progress=False)


def calibrate(study: Study, progress: bool = True) -> pd.DataFrame:
    section, paths = study.params.calibration, study.paths
    points, push = section.points, section.push
    if not points and not section.budgets:
        raise ValueError(f"{study.params.path}: calibration.points and budgets are empty; nothing to sweep")
    # The fine-tuning points wait for the pretraining they start from, which trains beside the other points.
    tuned = [i for i, p in enumerate(points) if p.get("regime") == "finetune"]
    first = [None] * bool(tuned) + [p for i, p in enumerate(points) if i not in tuned]
    done = in_parallel(train_point, [(study, p) for p in first], section.jobs, "calibration runs", progress)
    done += in_parallel(train_point, [(study, points[i]) for i in tuned], section.jobs, "fine-tuning points", progress)
    order = [i for i in range(len(points)) if i not in tuned] + tuned
    by_point = dict(zip(order, done[bool(tuned) :]))
    records = [by_point[i] for i in range(len(points))]
    if section.budgets and all(any(_is(p, *key) for p in points) for key in _BUDGET_RUNS):
        budget_table(study, points)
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
                "warmup": config["train"]["warmup"],
                "step cap": config["train"]["steps"],
                "steps": record["steps"],
                "stopped": record.get("stopped", "cap"),
                "best val MSE": record["best_val_mse"],
                "at step": record["best_step"],
                "val MSE where it stopped": [entry["val_mse"] for entry in log if "val_mse" in entry][-1],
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
        f"Calibration sweep, scale `{study.scale}` (`make calibrate`), one seed per point "
        f"({study.params.calibration.seed}, which the study does not use), each run stopped by patience or at its "
        "cap: offline "
        "validation MSE of the normalised target, motion completion on the validation behaviours "
        f"({paper.episodes_per_clip} prompts each, {paper.max_steps * CONTROL_TIMESTEP:g}-s cap), and the share of "
        "all behaviours still "
        f"standing 3 s after a {push:g} N·s push on the pelvis. The paper: lr 3e-6 from scratch and 3e-7 to "
        "fine-tune (57 M parameters, constant, no warm-up).",
    )
    save_figure(_figure(table, push), paths.figures, "calibration")
    return table


def _figure(table: pd.DataFrame, push: float):
    fig, (mse_ax, push_ax) = plt.subplots(1, 2, figsize=(10, 3.8))
    for regime_data, rows in table.groupby(["regime", "data"], sort=False):
        labels = [
            f"lr {r.lr:g}, warm-up {r.warmup}, drop {r.dropout:g}, {r.steps} st" + ("" if r[2] == 1 else f", x{r[2]:g}")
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


def study_runs(study: Study) -> dict[str, int]:
    """Runs that the study trains, by kind: on Large (pretraining included), from scratch on Small or a share
    of it, fine-tuned."""
    counts = {"large": len(study.pretraining_runs(list(study.models))), "small scratch": 0, "finetune": 0}
    for name, spec in study.models.items():
        kind = "finetune" if spec.regime == "finetune" else "small scratch" if spec.data == "small" else "large"
        counts[kind] += len(study.seeds_of(name))
    return counts


def _read(run) -> tuple[dict, dict, list[dict]]:
    return (
        json.loads((run / "config.json").read_text()),
        json.loads((run / "record.json").read_text()),
        read_jsonl(run / "log.jsonl"),
    )


def pretraining_run(study: Study):
    """The calibration's own pretraining run (the study's recipe, the calibration seed), which its
    fine-tuning points start from."""
    return study.paths.calibration / f"pretrain-s{study.params.calibration.seed}"


def budget_table(study: Study, points: list[dict]) -> pd.DataFrame:
    """`calibration_budget.*`: per candidate N, Large's validation MSE by N and whether it still improved there
    (its best within the patience window before N), whether Small ran out of data (stopped by patience, its
    training MSE still falling), and the study's estimated training time; N is the largest that fits."""
    section, paths = study.params.calibration, study.paths
    jobs = max(1, study.config.jobs)
    runs = {point_name(p): paths.calibration / point_name(p) for p in points}
    by = {key: next(runs[point_name(p)] for p in points if _is(p, *key)) for key in _BUDGET_RUNS}
    (_, large, large_log), (small_config, small, small_log) = (
        _read(by[("scratch", "large")]),
        _read(by[("scratch", "small")]),
    )
    finetunes = [_read(runs[point_name(p)])[1] for p in points if p["regime"] == "finetune"]
    fine_steps = min((r["steps"] for r in finetunes), default=small["steps"])
    pace = min(r["wall_s"] / r["steps"] for r in (large, small))  # s per step, two runs at a time
    train_mse = [e["train_mse"] for e in small_log]
    falling = np.mean(train_mse[-5:]) < np.mean(
        [e["train_mse"] for e in small_log if e["step"] <= small["best_step"]][-5:]
    )
    counts = study_runs(study)
    patience = small_config["train"]["patience"] * small_config["train"]["val_interval"]
    rows = []
    for n in sorted(section.budgets):
        val = [(e["step"], e["val_mse"]) for e in large_log if "val_mse" in e and e["step"] <= n]
        best_step, best = min(val, key=lambda sv: sv[1]) if val else (0, np.nan)
        steps = counts["large"] * n + counts["small scratch"] * small["steps"] + counts["finetune"] * fine_steps
        rows.append(
            {
                "N": n,
                "large: best val MSE by N": best,
                "large: at step": best_step,
                "large: still improving at N": n - best_step < patience,
                "small: stopped": small.get("stopped", "cap"),
                "small: steps": small["steps"],
                "small: best val MSE": small["best_val_mse"],
                "small: at step": small["best_step"],
                "small: training MSE still falling": bool(falling),
                "study training (min, est.)": pace * steps / jobs / 60,
            }
        )
    table = pd.DataFrame(rows)
    table["fits the time budget"] = not section.minutes or table["study training (min, est.)"] <= section.minutes
    fits = table[table["fits the time budget"]]
    chosen = fits["N"].max() if len(fits) else table["N"].min()
    table["chosen"] = table["N"] == chosen
    ran_out = small.get("stopped") == "patience" and bool(falling)
    save_table(
        table,
        paths.figures,
        "calibration_budget",
        f"The budget N and the sizes, scale `{study.scale}` (`make calibrate`, seed {section.seed}): MoCapAct-Small "
        "and MoCapAct-Large from scratch with the study's recipe (early stopping). Small "
        + (
            "runs out of data: it stopped by patience while its training MSE still fell"
            if ran_out
            else "does NOT run out of data here: it did not stop by patience with its training MSE falling"
        )
        + f". The study trains {counts['large']} runs on Large (N steps at most), {counts['small scratch']} from "
        f"scratch on Small or a share of it and {counts['finetune']} fine-tuned ({jobs} at a time), estimated at "
        f"{pace:.3f} s per step with Small's and the quickest fine-tuning point's steps, against "
        f"{section.minutes:g} min; "
        + (
            f"N = {chosen} is the largest that fits"
            if len(fits)
            else f"no candidate fits, so N = {chosen}, the smallest, and the study runs over its time"
        )
        + f". params/{study.scale}.yaml has train.budget = {study.params.budget}.",
    )
    save_figure(_budget_figure(large_log, small_log, chosen), paths.figures, "calibration_budget")
    return table


_BUDGET_RUNS = (("scratch", "large"), ("scratch", "small"))


def _is(point: dict, regime: str, data: str) -> bool:
    return point["regime"] == regime and point["data"] == data and point.get("fraction", 1.0) == 1.0


def _budget_figure(large_log: list[dict], small_log: list[dict], chosen: int):
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for log, name, style in ((small_log, "small", ":"), (large_log, "large", "-")):
        val = [(e["step"], e["val_mse"]) for e in log if "val_mse" in e]
        ax.plot(*zip(*val), style, marker="o", ms=3, label=f"{name}: validation")
        ax.plot([e["step"] for e in log], [e["train_mse"] for e in log], style, alpha=0.35, label=f"{name}: training")
    ax.axvline(chosen, color="grey", lw=0.8, label=f"N = {chosen}")
    ax.set(xlabel="optimiser step", ylabel="MSE (from scratch)", yscale="log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
