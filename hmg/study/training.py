"""Steps 02 to 04: the training runs, `study.jobs` at a time, their table and their learning curves."""

from __future__ import annotations

import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from hmg.config import (
    budget_steps,
)
from hmg.io import read_jsonl, save_figure, save_table
from hmg.learn.train import stopping_rule, train
from hmg.processes import die_with_parent
from hmg.study import plots
from hmg.study.fingerprint import training_fingerprint
from hmg.study.labels import pseudo_labels
from hmg.study.study import PRETRAIN, PSEUDO_LABELLED, ModelSpec, Study
from hmg.study.watch import watch_training


# -- 02, 03, 04 training ------------------------------------------------------------------------------------
def train_model(study: Study, spec: ModelSpec, seed: int = 0, progress: bool = True) -> dict:
    """One training run with the scale's parameters (resumes, or returns a finished run's record)."""
    return train(study.train_config(spec, seed), study.run_dir(spec, seed), study.paths, progress)


def train_pretraining(study: Study, seeds=None, progress: bool = True) -> list[dict]:
    """The pretraining runs (`study.pretrain_seeds`, or `seeds`), `study.jobs` at a time."""
    study.paths.require_data()
    seeds = study.pretraining_seeds() if seeds is None else tuple(seeds)
    runs = [(PRETRAIN, s) for s in seeds]
    return _train_runs(study, runs, progress, "pretraining runs")


def train_models(study: Study, names, seeds=None, progress: bool = True) -> list[dict]:
    """Every (model, seed) run of `names`, `study.jobs` at a time in separate processes (first the
    pretraining runs that the fine-tuned models start from, and the labelled set that the rival trains on).
    Finished runs are only read."""
    jobs = [(n, s) for n in names for s in study.seeds_of(n, seeds)]  # bad seeds are named before missing data
    study.paths.require_data()
    pretraining = study.pretraining_runs(names, seeds)
    if pretraining:
        _train_runs(study, pretraining, progress, "pretraining runs")
    if any(study.models[n].data == PSEUDO_LABELLED for n in names):
        pseudo_labels(study, progress)
    results = _train_runs(study, [(study.models[n], s) for n, s in jobs], progress, "training runs")
    return [{"model": n, "seed": s, **r} for (n, s), r in zip(jobs, results)]


def _train_runs(study: Study, runs: list[tuple[ModelSpec, int]], progress: bool, desc: str) -> list[dict]:
    """The runs, `study.jobs` at a time, the longest first (so that the last minutes are not one run on one core
    while the others idle); their records in the order given."""
    parallel = study.config.jobs
    order = sorted(range(len(runs)), key=lambda i: -expected_length(runs[i][0]))
    configs = {study.run_dir(spec, s): study.train_config(spec, s) for spec, s in runs}
    done = in_parallel(
        train_model,
        [(study, *runs[i], progress and parallel <= 1) for i in order],  # parallel: one bar over the runs
        parallel,
        f"{desc} ({parallel} at a time)",
        progress,
        watch=configs,
    )
    by_run = dict(zip(order, done))
    return [by_run[i] for i in range(len(runs))]


def expected_length(spec: ModelSpec) -> float:
    """A run's length relative to one on Small: pretraining (the slowest steps, on Large) first, then the runs on
    Large (its labels or its pseudo-labels), then the rest by their share of the data."""
    if spec.regime == "pretrain":
        return 4.0
    return 2.0 if spec.data in ("large", PSEUDO_LABELLED) else spec.fraction


def in_parallel(fn, arg_tuples: list[tuple], jobs: int, desc: str, progress: bool = True, watch=None) -> list:
    """fn(*args) for each args, `jobs` processes at a time (in this process for jobs <= 1), in order.
    `watch` (training run directory -> its TrainConfig): status lines while they train (hmg.study.watch)."""
    if jobs <= 1:
        return [fn(*args) for args in tqdm(arg_tuples, desc=desc, disable=not progress)]
    # spawn, not fork: a forked child would inherit the parent's torch thread pool
    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn"), **die_with_parent()) as pool:
        futures = [pool.submit(fn, *args) for args in arg_tuples]
        if watch and not progress:
            watch_training(futures, watch, jobs)
        return [f.result() for f in tqdm(futures, desc=desc, disable=not progress)]


def models_table(study: Study, names, seeds=None, table_name: str = "models") -> pd.DataFrame:
    """The "Models used for evaluation" table (`<table_name>.*`), from the runs' own configurations and records."""
    rows, runs = [], {}
    pretraining = [  # the runs that the fine-tuned models of `names` start from, each observation set's
        ("pretrain" if spec == PRETRAIN else f"pretrain ({spec.observations})", spec, s)
        for spec, s in study.pretraining_runs(names, seeds)
    ]
    for name, spec, seed in [*pretraining, *((n, study.models[n], s) for n in names for s in study.seeds_of(n, seeds))]:
        d = study.trained_run(name, seed) if name in study.models or spec == PRETRAIN else study.run_dir(spec, seed)
        runs[d.name] = d
        config, record = json.loads((d / "config.json").read_text()), json.loads((d / "record.json").read_text())
        train_config, windows = config["train"], config["train_windows"]
        epochs = lambda steps: steps * train_config["batch_size"] / windows  # noqa: E731 - passes over its own windows
        log = read_jsonl(d / "log.jsonl")
        rows.append(
            {
                "model": name,
                "seed": seed,
                "regime": spec.regime,
                "data": f"{spec.data} x {spec.fraction:g}",
                "pretraining": f"s{study.pretraining_of(seed)}" if spec.regime == "finetune" else "",
                "context": config["model"]["block_size"],
                "lr": train_config["lr"],
                "warmup": train_config["warmup"],
                "schedule": train_config["schedule"],
                "rollouts per snippet": study.rollouts_of(spec),
                "training windows": windows,
                "parameters": record["parameters"],
                "step cap": train_config["steps"],
                "steps": record["steps"],
                "steps to best": record["best_step"],
                "epochs to best": epochs(record["best_step"]),
                "stopped": record.get("stopped", "cap"),
                "best val MSE": record["best_val_mse"],
                "train MSE at the end": float(np.mean([e["train_mse"] for e in log[-5:]])),
                "training time (min)": record["wall_s"] / 60,
            }
        )
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        table_name,
        f"Models used for evaluation, scale `{study.scale}`. {training_rule(study)} `stopped`: `patience` where the "
        "validation MSE stopped improving before the step cap, `cap` where the run ran to its cap; the best "
        "checkpoint (`steps to best`) is the one evaluated. Epochs are passes over each run's own training windows. "
        "The paper: 57 M parameters, N = 2 M steps of batch 256 (52 h of pretraining) and 400 K of fine-tuning "
        "(12 h) on GPUs, lr 3e-6 from scratch and 3e-7 to fine-tune, constant.",
    )
    save_table(
        training_fingerprint(runs),
        study.figures,
        f"{table_name}_fingerprint",
        "Each run's training loss at log-spaced logged steps: where another machine's training parts from this one.",
    )
    return table


def training_rule(study: Study) -> str:
    """The scale's step rule in words."""
    params, budget = study.params, study.params.budget
    small = params.train_config("scratch", data="small")
    rule = stopping_rule(small).name
    if budget is None:
        large = params.train_config("scratch", data="large")
        caps = {params.train_config("pretrain").steps, large.steps, small.steps}
        cap = f"a cap of {caps.pop()} steps" if len(caps) == 1 else "its regime's step cap"
        return f"Every run stops by early stopping ({rule}, counted in validations after its best) under {cap}."
    if params.train.get("small_data"):
        return (
            f"Pretraining and the runs on Large take at most N = {budget} optimiser steps; every run on Small or a "
            f"share of it at most {small.steps}, stopped by early stopping ({rule})."
        )
    return (
        f"The paper's budget rule: pretraining and every from-scratch run take N = {budget} optimiser steps, "
        f"fine-tuning N/5 = {budget_steps(budget, 'finetune')}."
    )


def pretraining_curve(study: Study):
    """The pretraining run's learning curve (`pretraining_curve.png`)."""
    fig = plots.learning_curves(
        {f"pretrain s{s} (Large observations)": study.run_dir(PRETRAIN, s) for s in study.pretraining_seeds()}
    )
    save_figure(fig, study.figures, "pretraining_curve")
    return fig


def learning_curves_figure(study: Study, names, seed: int = 0):
    runs_by_label = {
        "pretrain (Large observations)": study.run_dir(PRETRAIN, study.pretraining_of(seed)),
        **{n: study.run_dir(study.models[n], seed) for n in names},
    }
    fig = plots.learning_curves(runs_by_label)
    save_figure(fig, study.figures, "learning_curves")
    return fig
