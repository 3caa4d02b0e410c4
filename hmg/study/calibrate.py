"""`make calibrate`: the sweep that picks the default scale's training recipe.

    python -m hmg calibrate --scale default

Each point of `params/<scale>.yaml` calibration.points is one training run (the scale's train
parameters, then the point's own: regime, data, lr, dropout, steps, ...), trained `calibration.jobs`
at a time, then measured three ways: the offline validation MSE (best and at the end), motion completion
on the validation behaviours (the paper's protocol, 15 s), and the share still standing after a push on
the pelvis (the stress protocol, where the paper's protocol saturates). Fine-tuning points start from the
study's own pretraining run. The table and figure go to the scale's figures (`calibration.*`); the
chosen recipe is then written into the params file by hand, and the report quotes the table.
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
from hmg.study.steps import PRETRAIN, ModelSpec, Study, in_parallel, train_model


def point_name(point: dict) -> str:
    return "-".join(f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in sorted(point.items()))


def train_point(study: Study, point: dict) -> dict:
    spec = ModelSpec(point["regime"], point["data"], point.get("fraction", 1.0))
    extra = {k: v for k, v in point.items() if k not in ("regime", "data", "fraction", "seed")}
    cfg = study.train_config(spec, point.get("seed", 0), **extra)
    return train(cfg, study.paths.calibration / point_name(point), study.paths, progress=False)


def calibrate(study: Study, progress: bool = True) -> pd.DataFrame:
    section, paths = study.params.calibration, study.paths
    points, push = section.points, section.push
    if not points:
        raise ValueError(f"{study.params.path}: calibration.points is empty; nothing to sweep")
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
