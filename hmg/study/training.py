"""Steps 02 to 04: the training runs, `study.jobs` at a time, their table and their learning curves."""

from __future__ import annotations

import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import pandas as pd
from tqdm.auto import tqdm

from hmg.config import (
    budget_steps,
)
from hmg.io import save_figure, save_table
from hmg.learn.train import train
from hmg.processes import die_with_parent
from hmg.study import plots
from hmg.study.fingerprint import training_fingerprint
from hmg.study.study import PRETRAIN, ModelSpec, Study


# -- 02, 03, 04 training ------------------------------------------------------------------------------------
def train_model(study: Study, spec: ModelSpec, seed: int = 0, progress: bool = True) -> dict:
    """One training run with the scale's parameters (resumes, or returns a finished run's record)."""
    return train(study.train_config(spec, seed), study.run_dir(spec, seed), study.paths, progress)


def train_models(study: Study, names, seeds=None, progress: bool = True) -> list[dict]:
    """Every (model, seed) run of `names`, `study.jobs` at a time in separate processes (the pretraining
    run first where a fine-tuned model needs it). Finished runs are only read."""
    jobs = [(n, s) for n in names for s in study.seeds_of(n, seeds)]
    if any(study.models[n].regime == "finetune" for n, _ in jobs):
        train_model(study, PRETRAIN, 0, progress)
    parallel = study.config.jobs
    run_bars = progress and parallel <= 1  # parallel runs: one bar over the runs instead
    results = in_parallel(
        train_model,
        [(study, study.models[n], s, run_bars) for n, s in jobs],
        parallel,
        f"training runs ({parallel} at a time)",
        progress,
    )
    return [{"model": n, "seed": s, **r} for (n, s), r in zip(jobs, results)]


def in_parallel(fn, arg_tuples: list[tuple], jobs: int, desc: str, progress: bool = True) -> list:
    """fn(*args) for each args, `jobs` processes at a time (in this process for jobs <= 1), in order."""
    if jobs <= 1:
        return [fn(*args) for args in tqdm(arg_tuples, desc=desc, disable=not progress)]
    # spawn, not fork: a forked child would inherit the parent's torch thread pool
    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn"), **die_with_parent()) as pool:
        futures = [pool.submit(fn, *args) for args in arg_tuples]
        return [f.result() for f in tqdm(futures, desc=desc, disable=not progress)]


def models_table(study: Study, names, seeds=None, table_name: str = "models") -> pd.DataFrame:
    """The "Models used for evaluation" table (`<table_name>.*`), from the runs' own configurations and records."""
    rows, runs = [], {}
    for name, spec in [("pretrain", PRETRAIN), *((n, study.models[n]) for n in names)]:
        for seed in (0,) if name == "pretrain" else study.seeds_of(name, seeds):
            d = study.run_dir(spec, seed)
            runs[d.name] = d
            config, record = json.loads((d / "config.json").read_text()), json.loads((d / "record.json").read_text())
            train_config = config["train"]
            rows.append(
                {
                    "model": name,
                    "seed": seed,
                    "regime": spec.regime,
                    "data": f"{spec.data} x {spec.fraction:g}",
                    "context": config["model"]["block_size"],
                    "lr": train_config["lr"],
                    "dropout": config["model"]["dropout"],
                    "rollouts per snippet": study.rollouts_of(spec),
                    "training windows": config["train_windows"],
                    "parameters": record["parameters"],
                    "steps": record["steps"],
                    "epochs": record["steps"] * train_config["batch_size"] / config["train_windows"],
                    "best val MSE": record["best_val_mse"],
                    "training time (min)": record["wall_s"] / 60,
                }
            )
    table = pd.DataFrame(rows)
    budget = study.params.budget
    rule = (
        f"The budget rule: pretraining and every from-scratch run take N = {budget} optimiser steps, fine-tuning "
        f"N/5 = {budget_steps(budget, 'finetune')}; epochs are passes over each run's own training windows. "
        if budget is not None
        else ""
    )
    save_table(
        table,
        study.figures,
        table_name,
        f"Models used for evaluation, scale `{study.scale}`. {rule}The paper: 57 M parameters, N = 2 M steps of "
        "batch 256 (52 h of pretraining) and 400 K of fine-tuning (12 h) on GPUs.",
    )
    save_table(
        training_fingerprint(runs),
        study.figures,
        f"{table_name}_fingerprint",
        "Each run's training loss at log-spaced logged steps: where another machine's training parts from this one.",
    )
    return table


def pretraining_curve(study: Study):
    """The pretraining run's learning curve (`pretraining_curve.png`)."""
    fig = plots.learning_curves({"pretrain (Large observations)": study.run_dir(PRETRAIN, 0)})
    save_figure(fig, study.figures, "pretraining_curve")
    return fig


def learning_curves_figure(study: Study, names, seed: int = 0):
    runs_by_label = {
        "pretrain (Large observations)": study.run_dir(PRETRAIN, 0),
        **{n: study.run_dir(study.models[n], seed) for n in names},
    }
    fig = plots.learning_curves(runs_by_label)
    save_figure(fig, study.figures, "learning_curves")
    return fig
