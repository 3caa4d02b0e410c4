"""`make calibrate`: the sweep that picks the default scale's training recipe.

    python -m hmg.calibrate --scale default

Each point of `params/<scale>.yaml` calibration.points is one training run (the scale's train
parameters, then the point's own: regime, data, lr, dropout, steps, ...), trained `calibration.jobs`
at a time, then measured three ways: the offline validation MSE (best and at the end), motion completion
on the validation behaviours (the paper's protocol, 15 s), and the share still standing after a push on
the pelvis (the stress protocol, where the paper's protocol saturates). Fine-tuning points start from the
study's own pretraining run. The table and figure go to the scale's figures (`calibration.*`); the
chosen recipe is then written into the params file by hand, and the report quotes the table.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import pandas as pd

from hmg import study as S
from hmg.config import load_params
from hmg.layout import CONTROL_TIMESTEP


def point_name(point: dict) -> str:
    return "-".join(f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in sorted(point.items()))


def train_point(scale: str, point: dict, runs: str | None) -> dict:
    from hmg.train import train  # noqa: PLC0415

    paths = S.paths_of(scale, runs)
    spec = S.ModelSpec(point["regime"], point["data"], point.get("fraction", 1.0))
    extra = {k: v for k, v in point.items() if k not in ("regime", "data", "fraction", "seed")}
    cfg = S.train_config(scale, spec, point.get("seed", 0), paths, **extra)
    return train(cfg, paths.calibration / point_name(point), paths, progress=False)


def calibrate(scale: str, runs: str | None = None, progress: bool = True) -> pd.DataFrame:
    from hmg import rollout as R  # noqa: PLC0415
    from hmg.plots import save_figure  # noqa: PLC0415
    from hmg.report import save_table  # noqa: PLC0415

    params, paths = load_params(scale), S.paths_of(scale, runs)
    section = params.calibration
    unknown = sorted(set(section) - {"jobs", "push", "prompts", "points"})
    if unknown:
        raise ValueError(f"{params.path} calibration: unknown keys {unknown}; expected jobs, push, prompts, points")
    points, jobs, push = section.get("points", []), section.get("jobs", 1), section.get("push", 20.0)
    if not points:
        raise ValueError(f"{params.path}: calibration.points is empty; nothing to sweep")
    incomplete = [p for p in points if not {"regime", "data"} <= set(p)]
    if incomplete:
        raise ValueError(f"{params.path}: calibration points {incomplete} need a regime and a data set")
    if any(p.get("regime") == "finetune" for p in points):
        S.train_model(scale, S.PRETRAIN, 0, runs, progress)
    records = S.in_parallel(train_point, [(scale, p, runs) for p in points], jobs, "calibration runs", progress)
    paper = S.rollout_config(scale, episodes_per_clip=section.get("prompts", 2))
    pushed = S.rollout_config(scale, episodes_per_clip=1, push=float(push),
                              max_steps=paper.prompt_steps + round(3.0 / CONTROL_TIMESTEP))
    val = S.clips_of(scale, runs, ["val"])
    every = S.clips_of(scale, runs, ["train", "val"])
    rows = []
    for point, record in zip(points, records):
        run = paths.calibration / point_name(point)
        log = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines() if l]
        config = json.loads((run / "config.json").read_text())
        completion = R.evaluate(run, val, paths.clips, paper, progress=False)
        standing = R.evaluate(run, every, paths.clips, pushed, progress=False)
        seconds = np.array([r["length"] for r in completion]) * CONTROL_TIMESTEP
        rows.append({"regime": point["regime"], "data": config["train"]["data"],
                     "share of the set": config["train"]["fraction"], "lr": config["train"]["lr"],
                     "dropout": config["model"]["dropout"], "steps": config["train"]["steps"],
                     "best val MSE": record["best_val_mse"], "at step": record["best_step"],
                     "final val MSE": [l["val_mse"] for l in log if "val_mse" in l][-1],
                     "final train MSE": float(np.mean([l["train_mse"] for l in log[-5:]])),
                     "val episodes": len(completion), "mean length (s)": seconds.mean(),
                     f"reached {paper.max_steps * CONTROL_TIMESTEP:g} s": float(np.mean([r["capped"] for r in completion])),
                     f"standing after {push:g} N·s": float(np.mean([not r["fell"] for r in standing])),
                     "training time (min)": record["wall_s"] / 60})
    table = pd.DataFrame(rows)
    save_table(table, paths.figures, "calibration",
               f"Calibration sweep, scale `{params.scale}` (`make calibrate`), one seed per point: offline "
               "validation MSE of the normalised target, motion completion on the validation behaviours "
               f"({paper.episodes_per_clip} prompts each, {paper.max_steps * CONTROL_TIMESTEP:g}-s cap), and the share of "
               "all behaviours still "
               f"standing 3 s after a {push:g} N·s push on the pelvis.")
    save_figure(_figure(table, push), paths.figures, "calibration")
    return table


def _figure(table: pd.DataFrame, push: float):
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (mse_ax, push_ax) = plt.subplots(1, 2, figsize=(10, 3.8))
    for regime_data, rows in table.groupby(["regime", "data"], sort=False):
        labels = [f"lr {r.lr:g}, drop {r.dropout:g}, {r.steps} st" + ("" if r[2] == 1 else f", x{r[2]:g}")
                  for r in rows.itertuples(index=False)]
        mse_ax.scatter(labels, rows["best val MSE"], label=" on ".join(regime_data))
        push_ax.scatter(labels, rows[f"standing after {push:g} N·s"], label=" on ".join(regime_data))
    mse_ax.set(yscale="log", ylabel="best validation MSE", title="offline")
    push_ax.set(ylabel=f"standing after {push:g} N·s", ylim=(-0.02, 1.02), title="closed loop, pushed")
    for ax in (mse_ax, push_ax):
        ax.tick_params(axis="x", rotation=70, labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return fig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hmg.calibrate", description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="smoke")
    p.add_argument("--runs", default=None)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        table = calibrate(args.scale, args.runs, progress=not args.quiet)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table.to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
