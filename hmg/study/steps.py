"""The study's steps as the notebooks run them. Each step takes the scale's `Study` (its parameters,
loaded once, and its run directories), skips work whose outputs exist, and writes its tables and
figures into the scale's figures directory."""

from __future__ import annotations

import functools
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from hmg.config import (
    LOCOMOTION_FAMILIES,
    Params,
    RolloutConfig,
    StudyConfig,
    TrainConfig,
    budget_steps,
    load_params,
    run_name,
)
from hmg.evaluate import metrics
from hmg.evaluate.records import RAGGED, load_meta, load_records, record_path, save_records
from hmg.evaluate.render import Renderer, reference_qpos, save_video
from hmg.evaluate.rollout import evaluate, plan_release
from hmg.io import reclaim_temporaries, save_figure, save_table
from hmg.learn.checkpoint import model_from_checkpoint
from hmg.learn.train import train
from hmg.mocapact import h5
from hmg.mocapact.cache import WindowDataset, build_cache
from hmg.mocapact.dataset import clip_files, clip_frames, describe, read_split, summary
from hmg.mocapact.layout import ACT_DIM, CONTEXT, CONTROL_TIMESTEP, GPT_OBSERVABLES
from hmg.paths import RunPaths, project_path
from hmg.processes import die_with_parent
from hmg.sim import collect
from hmg.sim.clips import family_of
from hmg.sim.expert import build_standing
from hmg.sim.humanoid import Humanoid
from hmg.sim.quality import expert_quality_table
from hmg.study import plots
from hmg.study.fingerprint import training_fingerprint, write_fingerprint


# The paper's models and ours: name -> how it is trained (hmg.learn.train's regime, data, fraction, context).
@dataclass(frozen=True)
class ModelSpec:
    regime: str
    data: str
    fraction: float = 1.0
    context: int | None = None
    """1: the memoryless baseline (the same GPT, one observation of context)."""


MODELS = {
    "HMG": ModelSpec("finetune", "small"),
    "MoCapAct-Large": ModelSpec("scratch", "large"),
    "MoCapAct-Small": ModelSpec("scratch", "small"),
    "HMG-quarter": ModelSpec("finetune", "small", 0.25),
    "HMG-half": ModelSpec("finetune", "small", 0.5),
    "Memoryless-Large": ModelSpec("scratch", "large", context=1),
}
MAIN = ("HMG", "MoCapAct-Large", "MoCapAct-Small")
PRETRAIN = ModelSpec("pretrain", "large")


@functools.lru_cache
def _files_rollouts(data_dir: Path) -> int:
    """S + R of a MoCapAct directory's first clip file, read once per directory (`Study.models` asks often)."""
    first = clip_files(data_dir)[0]
    with h5.open_clip(first) as f:
        return sum(h5.rollout_counts(f, first))


@dataclass(frozen=True)
class Study:
    """One scale's study: its parameters, loaded once, and where its runs and figures live."""

    params: Params
    paths: RunPaths

    @property
    def config(self) -> StudyConfig:
        return self.params.study

    @property
    def scale(self) -> str:
        return self.params.scale

    @property
    def figures(self) -> Path:
        return self.paths.figures

    @property
    def models(self) -> dict[str, ModelSpec]:
        """The named models (MODELS), then the scaling curve's other sizes (`Scratch-<r>`, `HMG-<r>`: r
        rollouts per snippet)."""
        out = dict(MODELS)
        for regime, sizes in (("scratch", self.config.scaling_rollouts), ("finetune", self.config.finetune_rollouts)):
            for r in sizes:
                spec = self.sized(regime, r)
                if spec not in out.values():
                    out[f"{'Scratch' if regime == 'scratch' else 'HMG'}-{r}"] = spec
        return out

    def sized(self, regime: str, rollouts: int) -> ModelSpec:
        """The model trained on the first `rollouts` rollouts per snippet (start and random-start ones in
        proportion): a share of Small where Small holds that many, else of Large (Small is nested in Large)."""
        small, large = (self.rollouts_per_snippet(s) for s in ("small", "large"))
        if not 0 < rollouts <= large:
            raise ValueError(f"study: {rollouts} rollouts per snippet, expected 1 to Large's {large}")
        return (
            ModelSpec(regime, "small", rollouts / small)
            if rollouts <= small
            else ModelSpec(regime, "large", rollouts / large)
        )

    @property
    def linked(self) -> bool:
        """Whether the data is linked MoCapAct data (or a stand-in of it): by data.mocapact_dir, or by
        `make data MOCAPACT=DIR`'s links."""
        return collect.is_linked(self.paths, self.params.data)

    def rollouts_of(self, spec: ModelSpec) -> int:
        """Rollouts per snippet of a model's training set."""
        return round(spec.fraction * self.rollouts_per_snippet(spec.data))

    def rollouts_per_snippet(self, name: str) -> int:
        """S + R of a set: the params' for the embedded data, the files' own for linked MoCapAct data (the
        release: 20 and 200)."""
        d = self.params.data
        if not self.linked:
            return 2 * (d.small_rollouts if name == "small" else d.large_rollouts)
        return _files_rollouts(self.paths.dataset(name).resolve())

    def scaling_names(self, regime: str) -> list[str]:
        """The scaling curve's models of a regime, smallest set first."""
        sizes = self.config.scaling_rollouts if regime == "scratch" else self.config.finetune_rollouts
        by_spec = {spec: name for name, spec in self.models.items()}
        return [by_spec[self.sized(regime, r)] for r in sorted(sizes)]

    def release_episodes(self, clips, cfg: RolloutConfig, whole: bool = False) -> dict:
        """`evaluate`'s plan on linked MoCapAct data (`plan_release`: MoCapAct's clip experts or replayed
        start-rollouts, the mocap file as the reference); {} on the embedded data."""
        if not self.linked:
            return {}
        return plan_release(self.paths.dataset("large"), list(clips), cfg, self.params.data, whole)

    def seeds_of(self, name: str, seeds=None) -> tuple[int, ...]:
        """The training seeds of a model: the main ones (or `seeds`), or the ablations'."""
        if name not in self.models:
            raise ValueError(f"model {name!r}: expected one of {', '.join(self.models)}")
        if seeds is not None and not (
            isinstance(seeds, (list, tuple))
            and seeds
            and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds)
        ):
            raise ValueError(f"seeds: {seeds!r}, expected a list of training seeds >= 0, e.g. -y 'seeds: [0, 1]'")
        if name in MAIN:
            return tuple(seeds) if seeds is not None else self.config.seeds
        return self.config.ablation_seeds

    def run_dir(self, spec: ModelSpec, seed: int) -> Path:
        return self.paths.models / run_name(spec.regime, spec.data, spec.fraction, spec.context, seed)

    def train_config(self, spec: ModelSpec, seed: int, **extra) -> TrainConfig:
        """A model's training configuration: the scale's parameters, then the model's own, then `extra`
        (TrainConfig fields, e.g. a calibration point's lr)."""
        overrides = {"data": spec.data, "fraction": spec.fraction, "seed": seed, **extra}
        if spec.context is not None:
            overrides["context"] = spec.context
        if spec.regime == "finetune":
            overrides["init"] = str(self.run_dir(PRETRAIN, 0))
        return self.params.train_config(spec.regime, **overrides)

    def clips(self, splits) -> dict[str, int]:
        """Frame counts of the behaviours of `splits`."""
        data_dir = self.paths.dataset("large")
        return clip_frames(data_dir, [c for split in splits for c in read_split(data_dir, split)])


def open_study(scale: str, runs: str | None = None) -> Study:
    """The study of a scale (or of a params file), its runs under `runs` (default: runs/)."""
    if runs is not None and not isinstance(runs, (str, Path)):
        raise ValueError(f"runs: {runs!r}, expected a directory (None: runs/)")
    params = load_params(scale)
    paths = RunPaths.for_scale(params.scale, runs)
    reclaim_temporaries(paths.root, recursive=True)  # what a killed run left, before anything reads the tree
    return Study(params, paths)


# -- 01 data --------------------------------------------------------------------------------------------
def build_data(study: Study, progress: bool = True) -> pd.DataFrame:
    """Collect (or link) Small and Large; the expert-quality table; the dataset-size table."""
    params, paths = study.params, study.paths
    if params.data.mocapact_dir:
        collect.link_mocapact(params.data.mocapact_dir, paths)
    if study.linked:
        release_expert_quality(study)
    elif params.scale == "paper":
        raise ValueError(
            "the paper scale reads the real MoCapAct data: set data.mocapact_dir in params/paper.yaml, or "
            "link it first (make data SCALE=paper MOCAPACT=DIR, with DIR/small and DIR/large)"
        )
    else:
        expert_quality_table(collect.collect(params.data, paths, progress), paths.figures, params)
        write_fingerprint(paths, paths.figures)  # where another machine's rerun parts from this one
    paper = {"small": 51_780, "large": 517_800}  # MoCapAct: 20 / 200 rollouts x 2589 snippets
    rows = []
    for name in ("small", "large"):
        infos = describe(paths.dataset(name), check_episodes=False)
        s = summary(infos)
        stepping = summary([c for c in infos if family_of(c.clip_id) in LOCOMOTION_FAMILIES])
        rows.append(
            {
                "set": name,
                "clips": s["clips"],
                "stepping clips": stepping["clips"],
                "snippets": s["snippets"],
                "episodes": s["episodes"],
                "transitions": s["transitions"],
                "stepping share of transitions": stepping["transitions"] / max(s["transitions"], 1),
                "32-step windows": s["windows"],
                "paper (MoCapAct) episodes": paper[name],
            }
        )
    table = pd.DataFrame(rows)
    caption = f"Datasets of scale `{params.scale}` beside MoCapAct's."
    if not study.linked:
        d = params.data
        moving = [f for f in d.families if f in LOCOMOTION_FAMILIES]
        still = [f for f in d.families if f not in LOCOMOTION_FAMILIES]
        counts = {f: d.per_family(f) for f in d.families}
        caption += (
            f" The mix: stepping families {_listed(moving, counts)}; in-place families {_listed(still, counts)}"
            f" (training + validation behaviours). Small holds the first {d.small_rollouts} start- and"
            f" {d.small_rollouts} random-start rollouts of each of Large's snippets ({d.large_rollouts} of each),"
            " a nested subset drawn by the same experts with the same noise. MoCapAct's clips are mostly locomotion."
        )
    save_table(table, paths.figures, "datasets", caption)
    return table


def release_expert_quality(study: Study) -> pd.DataFrame:
    """The clip experts' quality as linked MoCapAct data records it (`expert_quality.*`): per split, the
    share of episodes that ended early (tracking error > 0.3) and the mean normalised episode length and
    return of the start- and random-start rollouts (`*_metrics`), where the files hold them."""
    data_dir = study.paths.dataset("large")
    rows = []
    mean = lambda parts: float(np.concatenate(parts).mean()) if parts else float("nan")  # noqa: E731
    for split in ("train", "val"):
        early, lengths, returns = [], {"start_metrics": [], "rsi_metrics": []}, []
        for clip in read_split(data_dir, split):
            path = data_dir / f"{clip}.hdf5"
            with h5.open_clip(path) as f:
                for snippet in h5.snippet_names(f, path):
                    early.append(h5.read(f, path, f"{snippet}/early_termination", (None,), "b", "(S+R,) bool"))
                    for group, parts in lengths.items():
                        for key, into in (("norm_episode_lengths", parts), ("norm_episode_returns", returns)):
                            if f"{snippet}/{group}/{key}" in f:
                                into.append(f[f"{snippet}/{group}/{key}"][()])
        rows.append(
            {
                "split": split,
                "episodes": int(sum(len(e) for e in early)),
                "ended early": mean(early),
                "norm. length, start-rollouts": mean(lengths["start_metrics"]),
                "norm. length, random-start": mean(lengths["rsi_metrics"]),
                "norm. return": mean(returns),
            }
        )
    table = pd.DataFrame(rows)
    caption = (
        f"Expert quality, scale `{study.scale}`, from the Large set's per-snippet metrics (the clip experts' "
        "rollouts with action noise σ = 0.1): ended early = tracking error above 0.3 before the snippet's end; "
        "normalised length and return as MoCapAct defines them (nan: not in the files)."
    )
    save_table(table, study.figures, "expert_quality", caption)
    return table


def _listed(families: list[str], counts: dict) -> str:
    return ", ".join(f"{f} {counts[f][0]} + {counts[f][1]}" for f in families) or "none"


def observables_table(study: Study) -> pd.DataFrame:
    """What the GPT sees and what it outputs (the paper's observation/action table)."""
    rows = [{"kind": "observation", "name": n, "dims": d} for n, d in GPT_OBSERVABLES]
    rows.append({"kind": "action", "name": "position targets of the 56 actuators, in [-1, 1]", "dims": ACT_DIM})
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "observables_actions",
        "The GPT's 206-dim observation (MoCapAct's order) and its 56-dim action.",
    )
    return table


def humanoid_picture(study: Study, width: int = 480, height: int = 480):
    """The CMU humanoid in its standing equilibrium (the paper's Fig. 3)."""
    h = Humanoid()
    standing = build_standing(h, cache_dir=study.paths.clips)
    renderer = Renderer(h, width, height)
    renderer.camera.azimuth, renderer.camera.distance = 160.0, 3.2
    image = renderer.frame(standing.qpos, None, prompted=False)
    renderer.close()
    fig, ax = plt.subplots(figsize=(4, 4))
    ax.imshow(image)
    ax.axis("off")
    ax.set_title("CMU humanoid (dm_control, 56 actuators)", fontsize=9)
    save_figure(fig, study.figures, "humanoid")
    return image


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


# -- 04, 05, 06 evaluation ------------------------------------------------------------------------------------
def _evaluate(study: Study, names, seeds, progress, condition: str, clips, cfg: RolloutConfig, keep=None) -> dict:
    """Records of the expert and of every (model, seed) under one protocol, keyed (name, seed, condition).
    Saved records are reused while their protocol and the model's training record are unchanged."""
    paths = study.paths
    jobs = [("expert", 0, None)] + [
        (n, s, study.run_dir(study.models[n], s)) for n in names for s in study.seeds_of(n, seeds)
    ]
    out, plans = {}, {}  # the plan on MoCapAct data: one for the expert, one shared by every model
    for name, seed, model in jobs:
        run = "expert" if model is None else model.name
        path = record_path(paths.evaluation, run, condition, cfg.seed)
        made_by = {"model": name, "run": run, "training_seed": None if model is None else seed}
        made_by |= {"protocol": condition, "rollout_seed": cfg.seed}
        config = {
            "protocol": asdict(cfg),
            "trained": None if model is None else json.loads((model / "record.json").read_text()),
        }
        if not (path.exists() and load_meta(path).get("config") == config):
            if (model is None) not in plans:
                plans[model is None] = study.release_episodes(clips, cfg, whole=model is None)
            records = evaluate(
                model,
                clips,
                paths.clips,
                cfg,
                progress=progress,
                desc=f"{name} s{seed} {condition}",
                **plans[model is None],
            )
            if keep is not None:
                records = [{k: v for k, v in r.items() if k not in RAGGED or k in keep} for r in records]
            save_records(records, path, made_by, config)
        out[(name, seed, condition)] = load_records(path)[0]
    return out


def evaluate_models(study: Study, names, seeds=None, splits=("train", "val"), progress: bool = True) -> dict:
    """The paper's protocol: records of every (model, seed, split) and of the expert, keyed
    (name, seed, split); `study.train_prompts` / `val_prompts` episodes per behaviour."""
    out = {}
    for split in splits:
        prompts = study.config.train_prompts if split == "train" else study.config.val_prompts
        out.update(
            _evaluate(
                study,
                names,
                seeds,
                progress,
                split,
                study.clips([split]),
                study.params.rollout_config(episodes_per_clip=prompts),
            )
        )
    return out


def stress_conditions(study: Study) -> dict[str, RolloutConfig]:
    """The stress protocol's conditions: name -> its motion-completion settings."""
    cfg, params = study.config, study.params
    prompt = params.rollout.prompt_steps
    base = {"episodes_per_clip": cfg.stress_prompts}
    out = {
        f"push{p:g}": params.rollout_config(
            **base, push=float(p), max_steps=prompt + round(cfg.push_seconds / CONTROL_TIMESTEP)
        )
        for p in cfg.pushes
    }
    if cfg.long_seconds:
        out["long"] = params.rollout_config(
            **base, noise=cfg.long_noise, max_steps=round(cfg.long_seconds / CONTROL_TIMESTEP)
        )
    return out


def evaluate_stress(study: Study, names, seeds=None, progress: bool = True) -> dict:
    """The stress protocol's records, keyed (name, seed, condition); only the joint angles are kept."""
    out = {}
    for condition, cfg in stress_conditions(study).items():
        clips = study.clips(study.config.long_splits if condition == "long" else ("train", "val"))
        out.update(_evaluate(study, names, seeds, progress, condition, clips, cfg, keep=("joints",)))
    return out


def pooled(records: dict, name: str, condition: str) -> list[dict]:
    """All seeds' episodes of a model under a condition (a split of the paper's protocol, or a stress one)."""
    return [r for (n, _, c), recs in records.items() if n == name and c == condition for r in recs]


def per_seed(records: dict, name: str, condition: str) -> list[list[dict]]:
    return [
        recs for (n, _, c), recs in sorted(records.items(), key=lambda kv: kv[0][1]) if n == name and c == condition
    ]


def seed_groups(records: dict, name: str, conditions, value=metrics.seconds) -> list[np.ndarray]:
    """Per training seed, `value` of its episodes under one condition or several pooled."""
    conditions = [conditions] if isinstance(conditions, str) else conditions
    by_condition = [per_seed(records, name, c) for c in conditions]
    return [
        np.concatenate([np.asarray(value(recs), dtype=np.float64) for recs in seed_records])
        for seed_records in zip(*by_condition)
    ]


def interval(groups) -> tuple[float, float, float]:
    """(mean over all values, 95 % interval resampling seeds then values) of per-seed value arrays."""
    values = np.concatenate(groups) if groups else np.array([])
    return (float(np.nanmean(values)) if len(values) else np.nan, *metrics.seed_bootstrap_ci(groups))


def dataset_size_figure(study: Study, records: dict):
    """Mean episode length on validation behaviours against the share of Small (the paper's Fig. 4)."""

    def stats(name):
        mean, lo, hi = interval([metrics.seconds(recs) for recs in per_seed(records, name, "val")])
        return mean, (lo, hi)

    fig, ax = plt.subplots(figsize=(5, 3.6))
    names = [n for n in study.scaling_names("finetune") if per_seed(records, n, "val")]
    small = study.rollouts_of(MODELS["MoCapAct-Small"])
    xs = [study.rollouts_of(study.models[n]) / small for n in names]
    means = [stats(n) for n in names]
    ax.errorbar(
        xs,
        [m for m, _ in means],
        yerr=np.array([[m - lo, hi - m] for m, (lo, hi) in means]).T,
        fmt="o-",
        capsize=3,
        label="HMG (pretrained, fine-tuned)",
    )
    for name, style in (("MoCapAct-Large", "--"), ("MoCapAct-Small", ":")):
        m, (lo, hi) = stats(name)
        ax.axhline(m, ls=style, color="grey", label=f"{name} ({m:.2f} s)")
        ax.axhspan(lo, hi, color="grey", alpha=0.1)
    cap = study.params.cap_seconds
    ax.axhline(cap, color="k", lw=0.8, alpha=0.5)
    ax.set(
        xlabel="share of the Small set used for fine-tuning",
        ylabel="mean episode length (s)",
        xticks=xs,
        ylim=(0, cap * 1.05),
        title="Dataset size, validation behaviours (95 % CI over seeds and episodes)",
    )
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    save_figure(fig, study.figures, "dataset_size")
    return fig


def episode_length_tables(study: Study, records: dict, names) -> dict[str, pd.DataFrame]:
    """Per split: the episode-length box plot and table, and the paper's durability table."""
    out = {}
    for split, where in (("train", "training"), ("val", "validation")):
        by_model = {n: pooled(records, n, split) for n in ["expert", *names]}
        save_figure(
            plots.episode_lengths(by_model, f"Episode length on {where} behaviours", cap_s=study.params.cap_seconds),
            study.figures,
            f"episode_lengths_{split}",
        )
        save_table(
            metrics.length_summary(by_model),
            study.figures,
            f"episode_lengths_{split}",
            f"Episode lengths on {where} behaviours, scale `{study.scale}`, all seeds pooled (bootstrap 95 % "
            "CI over episodes).",
        )
        out[split] = metrics.durability_table(by_model, list(metrics.PAPER_PAIRS))
        save_table(
            out[split],
            study.figures,
            f"durability_{split}",
            f"Motion generation durability on {where} behaviours, scale `{study.scale}`.",
        )
    return out


def stress_tables(study: Study, records: dict, names) -> dict[str, pd.DataFrame]:
    """The stress protocol's tables (`push`, `long`), the expert first as the reference; intervals
    resample seeds, then episodes."""
    cfg, models, out = study.config, ["expert", *names], {}
    if cfg.pushes:
        rows = []
        for push in cfg.pushes:
            for m in models:
                groups = [metrics.survived(recs) for recs in per_seed(records, m, f"push{push:g}")]
                if not groups:
                    continue
                mean, lo, hi = interval(groups)
                rows.append(
                    {
                        "model": m,
                        "impulse (N·s)": push,
                        "seeds": len(groups),
                        "episodes": sum(map(len, groups)),
                        "survival": mean,
                        "low": lo,
                        "high": hi,
                    }
                )
        out["push"] = pd.DataFrame(rows)
    if cfg.long_seconds:
        rows = []
        for m in models:
            by_seed = per_seed(records, m, "long")
            if not by_seed:
                continue
            mean, lo, hi = interval([metrics.survived(recs) for recs in by_seed])
            t_mean, t_lo, t_hi = interval([metrics.seconds(recs) for recs in by_seed])
            rows.append(
                {
                    "model": m,
                    "seeds": len(by_seed),
                    "episodes": sum(map(len, by_seed)),
                    f"survived {cfg.long_seconds:g} s": mean,
                    "low": lo,
                    "high": hi,
                    "mean length (s)": t_mean,
                    "length low": t_lo,
                    "length high": t_hi,
                }
            )
        out["long"] = pd.DataFrame(rows)
    return out


def stress_figures(study: Study, records: dict, names) -> dict[str, pd.DataFrame]:
    """The stress protocol's tables and figures: survival against push, and survival over the long
    horizon with execution noise (`stress_push.*`, `stress_long.*`)."""
    cfg, figures = study.config, study.figures
    tables = stress_tables(study, records, names)
    if "push" in tables:
        save_table(
            tables["push"],
            figures,
            "stress_push",
            f"Stress protocol, scale `{study.scale}`: share of episodes still standing {cfg.push_seconds:g} s "
            "after a horizontal push on the pelvis at the prompt's end, every behaviour, 95 % interval over "
            "seeds and episodes (the paper has no such protocol).",
        )
        save_figure(plots.survival_against_push(tables["push"]), figures, "stress_push")
    if "long" in tables:
        save_table(
            tables["long"],
            figures,
            "stress_long",
            f"Stress protocol, scale `{study.scale}`: {cfg.long_seconds:g}-s episodes with execution noise "
            f"σ = {cfg.long_noise:g} after the prompt, {' and '.join(cfg.long_splits)} behaviours, 95 % "
            "intervals over seeds and episodes.",
        )
        max_steps = round(cfg.long_seconds / CONTROL_TIMESTEP)
        curves = {m: metrics.survival_curve(pooled(records, m, "long"), max_steps) for m in tables["long"]["model"]}
        save_figure(
            plots.survival_curves(
                curves, f"Survival over {cfg.long_seconds:g} s, execution noise σ = {cfg.long_noise:g}"
            ),
            figures,
            "stress_long",
        )
    return tables


def prediction_scores_table(study: Study, records: dict) -> pd.DataFrame:
    """FID, ADE, FDE and DIV of the main models against the expert (Real) on the validation behaviours,
    with FID's features from the pretrained observation GPT (`prediction_scores_val.*`)."""
    features = model_from_checkpoint(study.run_dir(PRETRAIN, 0))
    scores = metrics.prediction_scores(
        {n: pooled(records, n, "val") for n in MAIN}, pooled(records, "expert", "val"), features
    )
    save_table(
        scores,
        study.figures,
        "prediction_scores_val",
        f"Motion prediction scores on validation behaviours, scale `{study.scale}`, all seeds pooled. "
        f"{metrics.CONVENTIONS}",
    )
    return scores


def continuation_table(study: Study, records: dict, names, split: str = "val") -> pd.DataFrame:
    """Joint-angle error to the reference over the first seconds after the prompt, over all joints and per
    body part, per model with 95 % intervals over seeds and episodes: does the policy continue the
    prompted behaviour? The expert (Real) is the floor."""
    cfg = study.config
    groups = metrics.joint_groups(Humanoid().joint_names)
    steps = round(cfg.continuation_seconds / CONTROL_TIMESTEP)
    rows = []
    for m in ["expert", *names]:
        errors = [metrics.continuation_error(recs, steps, groups) for recs in per_seed(records, m, split)]
        row = {
            "model": "Real (expert)" if m == "expert" else m,
            "seeds": len(errors),
            "episodes": sum(map(len, errors)),
        }
        for j, part in enumerate(["all joints", *groups]):
            mean, lo, hi = interval([e[:, j] for e in errors])
            row[f"{part} (rad)"], row[f"{part} 95% CI"] = mean, f"[{lo:.4f}, {hi:.4f}]"
        rows.append(row)
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        f"continuation_{split}",
        f"Continuation, scale `{study.scale}`: mean |q − q_ref| over the 56 joint angles and per body part in "
        f"the first {cfg.continuation_seconds:g} s after the prompt ({'validation' if split == 'val' else 'training'} "
        "behaviours), 95 % intervals over seeds and episodes. Memoryless-Large is the same GPT trained on "
        "Large with a context of one observation.",
    )
    return table


# -- 07 qualitative ---------------------------------------------------------------------------------------------
def qualitative_groups(study: Study) -> list[str]:
    """What 07_qualitative renders: three in-place and three stepping families of the embedded data, or the
    first three validation clips of MoCapAct data (whose clips have no family)."""
    if study.linked:
        return read_split(study.paths.dataset("large"), "val")[:3]
    return ["wave", "squat", "combo", "march", "turn", "walk"]


def qualitative_figure(study: Study, records: dict, group: str, names, n_frames: int = 6, video_every: int = 2):
    """One behaviour of `group` (a family, or a clip), the same episode for each model (one row each), and an
    mp4 per model."""
    by_model = {
        n: {(r["clip"], r["episode"]): r for r in pooled(records, n, "val") if group in (r["family"], r["clip"])}
        for n in names
    }
    common = sorted(set.intersection(*(set(v) for v in by_model.values())))
    if not common:
        print(f"no validation episode of {group!r} at scale {study.scale!r}: skipped")
        return None
    key = common[0]
    h = Humanoid()
    renderer = Renderer(h, 320, 240)
    mocap = study.params.data.mocap_file and project_path(study.params.data.mocap_file)  # the ghost's reference
    horizon = min(len(by_model[n][key]["qpos"]) for n in names)
    times = np.linspace(0, horizon - 1, n_frames).astype(int)
    fig, axes = plt.subplots(len(names), n_frames, figsize=(2.0 * n_frames, 1.7 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        record = by_model[name][key]
        reference = reference_qpos(study.paths.clips, record, h, mocap)
        for col, t in enumerate(times):
            axes[row, col].imshow(
                renderer.frame(record["qpos"][t], None if reference is None else reference[t], t < CONTEXT)
            )
            axes[row, col].set_title(f"{t * CONTROL_TIMESTEP:.1f} s", fontsize=7)
            axes[row, col].set_xticks([]), axes[row, col].set_yticks([])
        axes[row, 0].set_ylabel(name, fontsize=8)
        frames = renderer.episode(record["qpos"], reference, CONTEXT, every=video_every)
        save_video(frames, study.figures / "videos" / f"{group}-{name}.mp4", every=video_every)
    renderer.close()
    fig.suptitle(
        f"{key[0]}, start frame {by_model[names[0]][key]['start']}: red = expert prompt, bronze = policy, "
        "grey = reference",
        fontsize=8,
    )
    fig.subplots_adjust(wspace=0.03, hspace=0.25)
    save_figure(fig, study.figures, f"qualitative_{group}")
    return fig


# -- 05 why the stress protocol ranks the models as it does ----------------------------------------------------
def feedback_gains(study: Study, names, seeds=None) -> pd.DataFrame:
    """How strongly each policy's action answers its current observation: the Frobenius norm of
    ∂a_t/∂o_t at the last position of validation windows (the same windows for every model), o in units of
    each dimension's normalisation std, over all of it and per observable group; mean and 95 % interval over
    windows, seeds pooled (`feedback_gains.*`). A policy of higher gain amplifies execution noise more."""
    data_dir = study.paths.dataset("large")
    val = WindowDataset(build_cache(data_dir, study.paths.cache, read_split(data_dir, "val"), 1.0, progress=False))
    idx = np.random.default_rng(0).choice(len(val), min(study.config.gain_windows, len(val)), replace=False)
    obs = torch.from_numpy(val.batch(np.sort(idx))[0])
    offsets = np.cumsum([0, *(d for _, d in GPT_OBSERVABLES)])
    groups = {
        name: slice(start, end)
        for (name, _), start, end in zip(GPT_OBSERVABLES, offsets, offsets[1:])
        if name in ("joints_pos", "joints_vel")
    }
    rows = []
    for name in names:
        per_window = []
        for seed in study.seeds_of(name, seeds):
            model = model_from_checkpoint(study.run_dir(study.models[name], seed)).eval()
            x = obs.clone().requires_grad_(True)
            actions = model.forward_last(x[:, -model.config.block_size :])
            jacobian = torch.stack(
                [torch.autograd.grad(actions[:, i].sum(), x, retain_graph=True)[0][:, -1] for i in range(ACT_DIM)], 1
            )  # (windows, actions, observation dims): each window's action depends on its own observations only
            jacobian = jacobian * torch.sqrt(model.obs_var + 1e-8)
            per_window.append(
                np.stack(
                    [jacobian.flatten(1).norm(dim=1).numpy()]
                    + [jacobian[:, :, s].flatten(1).norm(dim=1).numpy() for s in groups.values()],
                    1,
                )
            )
        values = np.concatenate(per_window)
        row = {"model": name, "seeds": len(per_window), "windows": len(values)}
        for j, part in enumerate(["all", *groups]):
            lo, hi = metrics.bootstrap_ci(values[:, j])
            row[f"gain ({part})"], row[f"{part} 95% CI"] = float(values[:, j].mean()), f"[{lo:.3g}, {hi:.3g}]"
        rows.append(row)
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "feedback_gains",
        f"Feedback gains, scale `{study.scale}`: ‖∂a_t/∂o_t‖ (Frobenius; o per normalisation std) at the last step of "
        f"{len(obs)} validation windows, over the whole observation and over the joint angles and velocities, "
        "seeds pooled, 95 % interval over windows.",
    )
    return table
