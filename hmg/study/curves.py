"""Closed-loop learning curves (the paper's "quicker" claim): the paper's protocol on the validation
behaviours at each run's log-spaced snapshots and its best checkpoint, for HMG, MoCapAct-Small and
MoCapAct-Large, every seed.

A model's curve at step k pools its seeds, each at its latest checkpoint at or before k: a run that
stopped early keeps its best model from then on, as the study would use it. HMG reaches MoCapAct-Small's
best mean episode length at the first step where its curve does; counted as the paper counts (fine-tuning
steps only) and with the pretraining steps added.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hmg.evaluate import inference, metrics
from hmg.evaluate.records import RAGGED, record_path, saved_records
from hmg.evaluate.rollout import evaluate
from hmg.io import read_jsonl, save_figure, save_table
from hmg.learn.checkpoint import snapshots
from hmg.study.study import PRETRAIN, Study
from hmg.study.watch import EvaluationClock

CURVE_MODELS = ("HMG", "MoCapAct-Small", "MoCapAct-Large")
RESAMPLES = 2000


def curve_points(run: Path) -> dict[int, Path]:
    """step -> checkpoint of a finished run: its snapshots up to its last step, and its best checkpoint."""
    record = json.loads((run / "record.json").read_text())
    points = {step: path for step, path in snapshots(run).items() if step <= record["steps"]}
    points[record["best_step"]] = run / "best.pt"
    return dict(sorted(points.items()))


def evaluate_curves(study: Study, names=CURVE_MODELS, seeds=None, progress: bool = True) -> dict:
    """Records keyed (name, seed, step) at every curve point (`study.curve_prompts` per validation behaviour);
    saved records are reused while the protocol and the run's record are unchanged."""
    cfg = study.params.rollout_config(episodes_per_clip=study.config.curve_prompts)
    clips, paths = study.clips(["val"]), study.paths
    jobs = [
        (name, seed, step, checkpoint, study.trained_run(name, seed))
        for name in names
        for seed in study.seeds_of(name, seeds)
        for step, checkpoint in curve_points(study.trained_run(name, seed)).items()
    ]
    clock = None if progress else EvaluationClock(len(jobs), "closed-loop curves")
    plan, out = None, {}
    for name, seed, step, checkpoint, run in jobs:
        path = record_path(paths.evaluation, f"{run.name}-step{step}", "curve", cfg.seed)
        config = {"protocol": asdict(cfg), "trained": json.loads((run / "record.json").read_text()), "step": step}

        def make(name=name, seed=seed, step=step, checkpoint=checkpoint):
            nonlocal plan
            if clock:
                clock.next(f"{name} s{seed} at step {step}")
            if plan is None:
                plan = study.release_episodes(clips, cfg)
            records = evaluate(
                checkpoint, clips, paths.clips, cfg, progress=progress, desc=f"{name} s{seed} step {step}", **plan
            )
            return [{k: v for k, v in r.items() if k not in RAGGED or k == "joints"} for r in records]

        made_by = {"model": name, "run": run.name, "training_seed": seed, "protocol": "curve", "rollout_seed": cfg.seed}
        out[(name, seed, step)] = metrics.seconds(saved_records(path, config, made_by, make))
    return out


def _val_mse(run: Path) -> dict[int, float]:
    return {e["step"]: e["val_mse"] for e in read_jsonl(run / "log.jsonl") if "val_mse" in e}


def curves_table(study: Study, lengths: dict) -> pd.DataFrame:
    """`closed_loop_curves.{csv,png}`: one row per (model, seed, step) with its 95 % interval over episodes."""
    rows, runs = [], {}
    for (name, seed, step), values in sorted(
        lengths.items(), key=lambda kv: (CURVE_MODELS.index(kv[0][0]), *kv[0][1:])
    ):
        run = study.run_dir(study.models[name], seed)
        if run not in runs:  # each run's log and configuration read once
            runs[run] = (_val_mse(run), json.loads((run / "config.json").read_text()))
        val_mse, config = runs[run]
        batch = config["train"]["batch_size"]
        low, high = inference.bootstrap_ci(values)
        rows.append(
            {
                "model": name,
                "seed": seed,
                "step": step,
                "samples": step * batch,
                "epochs": step * batch / config["train_windows"],
                "val_mse": val_mse.get(step, np.nan),
                "mean_length_s": float(values.mean()),
                "low": low,
                "high": high,
            }
        )
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "closed_loop_curves",
        f"Closed-loop learning curves, scale `{study.scale}`: the paper's protocol on the validation behaviours "
        f"({study.config.curve_prompts} prompts each) at each run's log-spaced snapshots and its best checkpoint; "
        "steps are the run's own optimiser steps (HMG: fine-tuning only); 95 % bootstrap over episodes.",
    )
    save_figure(curves_figure(study, lengths), study.figures, "closed_loop_curves")
    return table


def grid(lengths: dict, name: str) -> tuple[list[int], dict[int, list[np.ndarray]]]:
    """(steps, step -> per-seed episode lengths): every seed at its latest point at or before each step."""
    by_seed: dict[int, dict[int, np.ndarray]] = {}
    for (n, seed, step), values in lengths.items():
        if n == name:
            by_seed.setdefault(seed, {})[step] = values
    steps = sorted({step for points in by_seed.values() for step in points})
    out = {}
    for step in steps:
        groups = [points[max(s for s in points if s <= step)] for points in by_seed.values() if min(points) <= step]
        if len(groups) == len(by_seed):
            out[step] = groups
    return [s for s in steps if s in out], out


def quicker(lengths: dict, pretraining_steps: int, seed: int = 0) -> dict | None:
    """HMG against MoCapAct-Small: the step where Small's pooled curve peaks, the first step where HMG's
    reaches that peak (None: never), and the shares of two-level bootstrap resamples in which HMG gets
    there in fewer steps, and in more (fine-tuning only, and with the pretraining added)."""
    (small_steps, small), (hmg_steps, hmg) = grid(lengths, "MoCapAct-Small"), grid(lengths, "HMG")
    if not small_steps or not hmg_steps:
        return None

    def race(small_mean: np.ndarray, hmg_mean: np.ndarray) -> tuple[float, int, int | None]:
        best = int(np.argmax(small_mean))
        reached = [s for s, m in zip(hmg_steps, hmg_mean) if m >= small_mean[best]]
        return float(small_mean[best]), small_steps[best], reached[0] if reached else None

    mean = lambda curve, steps: np.array([np.concatenate(curve[s]).mean() for s in steps])  # noqa: E731
    target, small_at, hmg_at = race(mean(small, small_steps), mean(hmg, hmg_steps))
    rng = np.random.default_rng(seed)
    wins = {"fine-tuning": 0, "with pretraining": 0}
    later = dict(wins)
    for _ in range(RESAMPLES):
        resampled = [
            np.array([inference.seed_resample(curve[s], rng).mean() for s in steps])
            for curve, steps in ((small, small_steps), (hmg, hmg_steps))
        ]
        _, s_at, h_at = race(*resampled)
        for counted, shift in (("fine-tuning", 0), ("with pretraining", pretraining_steps)):
            wins[counted] += h_at is not None and h_at + shift < s_at
            later[counted] += h_at is not None and h_at + shift > s_at
    return {
        "target_s": target,
        "small_steps": small_at,
        "hmg_steps": hmg_at,
        "pretraining_steps": pretraining_steps,
        "share_quicker": {k: v / RESAMPLES for k, v in wins.items()},
        "share_later": {k: v / RESAMPLES for k, v in later.items()},
        "hmg_final_s": float(np.concatenate(hmg[hmg_steps[-1]]).mean()),
    }


def at_step(lengths: dict, name: str, step: int) -> tuple[int, float] | None:
    """(the curve point at or before `step`, its pooled mean length) of a model, or None."""
    steps, curve = grid(lengths, name)
    before = [s for s in steps if s <= step]
    return (before[-1], float(np.concatenate(curve[before[-1]]).mean())) if before else None


def pretraining_steps(study: Study) -> int:
    """The pretraining's optimiser steps (its runs' mean), which HMG's fine-tuning adds to."""
    records = [json.loads((study.run_dir(PRETRAIN, s) / "record.json").read_text()) for s in study.pretraining_seeds()]
    return round(np.mean([r["steps"] for r in records]))


def curves_figure(study: Study, lengths: dict):
    shift = pretraining_steps(study)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, with_pretraining in zip(axes, (False, True)):
        for name, style in zip(CURVE_MODELS, ("s-", "o:", "^--")):
            steps, curve = grid(lengths, name)
            if not steps:
                continue
            stats = [(np.concatenate(curve[s]).mean(), *inference.seed_bootstrap_ci(curve[s])) for s in steps]
            x = np.array(steps) + (shift if with_pretraining and name == "HMG" else 0)
            m, lo, hi = (np.array(v) for v in zip(*stats))
            ax.plot(x, m, style, label=f"{name} ({len(curve[steps[0]])} seeds)")
            ax.fill_between(x, lo, hi, alpha=0.15)
        ax.set(
            xscale="log",
            xlabel="optimiser steps"
            + (" (HMG: pretraining + fine-tuning)" if with_pretraining else " (HMG: fine-tuning)"),
        )
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("mean episode length (s), validation")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Closed-loop learning curves, scale `{study.scale}` (95 % CI over seeds and episodes)", fontsize=9)
    fig.tight_layout()
    return fig
