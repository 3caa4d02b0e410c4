"""The study's steps as the notebooks run them. Each step reads a scale's parameters, skips work whose
outputs exist, and writes its tables and figures into the scale's figures directory."""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hmg.config import build_config, load_params
from hmg.layout import ACT_DIM, CONTROL_TIMESTEP, GPT_OBSERVABLES
from hmg.paths import RunPaths
from hmg.plots import save_figure
from hmg.report import save_table

# The paper's models and ours: name -> how it is trained (hmg.train's regime, data, fraction, context).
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


@dataclass(frozen=True)
class StudyConfig:
    """`params/<scale>.yaml` study: seeds, training parallelism, and the evaluation protocols."""
    seeds: tuple[int, ...] = (0,)
    """Training seeds of HMG, MoCapAct-Large and MoCapAct-Small (one pretraining run serves all)."""
    ablation_seeds: tuple[int, ...] = (0,)
    """Training seeds of HMG on 1/4 and 1/2 of Small and of the memoryless baseline."""
    jobs: int = 1
    """Training runs at once, each with train.threads torch threads."""
    train_prompts: int = 2
    """The paper's protocol: episodes per training behaviour and model (prompt start frames)."""
    val_prompts: int = 2
    """... per validation behaviour and model."""
    pushes: tuple[float, ...] = ()
    """Stress protocol: pelvis impulses (N·s) at the prompt's end; empty: no push protocol."""
    push_seconds: float = 3.0
    """Survival is counted this long after the push."""
    long_seconds: float = 0.0
    """Stress protocol: a long horizon (s, prompt included) with execution noise; 0: none."""
    long_noise: float = 0.1
    long_splits: tuple[str, ...] = ("val",)
    """Behaviours of the long-horizon condition (its episodes are long: validation behaviours only by default)."""
    stress_prompts: int = 1
    """Episodes per behaviour in the stress protocols (the pushes: every behaviour)."""
    continuation_seconds: float = 3.0
    """The continuation metric: joint error to the reference over this long after the prompt."""

    def seeds_of(self, name: str, seeds=None) -> tuple[int, ...]:
        if name in MAIN:
            return tuple(seeds) if seeds is not None else self.seeds
        return self.ablation_seeds


def study_config(scale: str) -> StudyConfig:
    params = load_params(scale)
    return build_config(StudyConfig, params.study, f"{params.path} study")


def rollout_config(scale: str, **overrides):
    """The scale's motion-completion settings (params rollout:), then `overrides`."""
    from hmg.rollout import RolloutConfig  # noqa: PLC0415

    params = load_params(scale)
    return build_config(RolloutConfig, {**params.rollout, **overrides}, f"{params.path} rollout")


def cap_seconds(scale: str) -> float:
    """The paper's protocol's episode cap in seconds, prompt included."""
    return rollout_config(scale).max_steps * CONTROL_TIMESTEP


def paths_of(scale: str, runs: str | None = None) -> RunPaths:
    return RunPaths.for_scale(load_params(scale).scale, runs)


def train_config(scale: str, spec: ModelSpec, seed: int, paths: RunPaths, **extra):
    """The hmg.train configuration of a model: the scale's parameters, then the model's own, then
    `extra` (TrainConfig fields, e.g. a calibration point's lr)."""
    from hmg.train import config_from_params  # noqa: PLC0415

    overrides = {"data": spec.data, "fraction": spec.fraction, "seed": seed, **extra}
    if spec.context is not None:
        overrides["context"] = spec.context
    if spec.regime == "finetune":
        overrides["init"] = str(run_dir(paths, PRETRAIN, 0))
    return config_from_params(spec.regime, scale, overrides)


def run_dir(paths: RunPaths, spec: ModelSpec, seed: int) -> Path:
    from hmg.train import run_name  # noqa: PLC0415

    return paths.models / run_name(spec.regime, spec.data, spec.fraction, spec.context, seed)


# -- 01 data --------------------------------------------------------------------------------------------
def build_data(scale: str, runs: str | None = None, progress: bool = True) -> pd.DataFrame:
    """Collect (or link) Small and Large; the expert-quality table; the dataset-size table."""
    from hmg import collect  # noqa: PLC0415
    from hmg.data import describe, summary  # noqa: PLC0415
    from hmg.report import expert_quality_table  # noqa: PLC0415

    params, paths = load_params(scale), paths_of(scale, runs)
    if params.data.mocapact_dir:
        collect.link_mocapact(params.data.mocapact_dir, paths)
    else:
        expert_quality_table(collect.collect(params.data, paths, progress), paths.figures, params)
    paper = {"small": 51_780, "large": 517_800}  # MoCapAct: 20 / 200 rollouts x 2589 snippets
    rows = []
    for name in ("small", "large"):
        s = summary(describe(paths.dataset(name), check_episodes=False))
        rows.append({"set": name, "clips": s["clips"], "snippets": s["snippets"], "episodes": s["episodes"],
                     "transitions": s["transitions"], "32-step windows": s["windows"],
                     "paper (MoCapAct) episodes": paper[name]})
    table = pd.DataFrame(rows)
    save_table(table, paths.figures, "datasets", f"Datasets of scale `{params.scale}` beside MoCapAct's.")
    return table


def observables_table(scale: str, runs: str | None = None) -> pd.DataFrame:
    """What the GPT sees and what it outputs (the paper's observation/action table)."""
    rows = [{"kind": "observation", "name": n, "dims": d} for n, d in GPT_OBSERVABLES]
    rows.append({"kind": "action", "name": "position targets of the 56 actuators, in [-1, 1]", "dims": ACT_DIM})
    table = pd.DataFrame(rows)
    save_table(table, paths_of(scale, runs).figures, "observables_actions",
               "The GPT's 206-dim observation (MoCapAct's order) and its 56-dim action.")
    return table


def humanoid_picture(scale: str, runs: str | None = None, width: int = 480, height: int = 480):
    """The CMU humanoid in its standing equilibrium (the paper's Fig. 3)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    from hmg.expert import build_standing  # noqa: PLC0415
    from hmg.humanoid import Humanoid  # noqa: PLC0415
    from hmg.render import Renderer  # noqa: PLC0415

    paths = paths_of(scale, runs)
    h = Humanoid()
    standing = build_standing(h, cache_dir=paths.clips)
    renderer = Renderer(h, width, height)
    renderer.camera.azimuth, renderer.camera.distance = 160.0, 3.2
    image = renderer.frame(standing.qpos, None, prompted=False)
    renderer.close()
    fig, ax = plt.subplots(figsize=(4, 4))
    ax.imshow(image)
    ax.axis("off")
    ax.set_title("CMU humanoid (dm_control, 56 actuators)", fontsize=9)
    save_figure(fig, paths.figures, "humanoid")
    return image


# -- 02, 03, 04 training ------------------------------------------------------------------------------------
def train_model(scale: str, spec: ModelSpec, seed: int = 0, runs: str | None = None, progress: bool = True) -> dict:
    """One run of hmg.train with the scale's parameters (resumes, or returns a finished run's record)."""
    from hmg.train import train  # noqa: PLC0415

    paths = paths_of(scale, runs)
    return train(train_config(scale, spec, seed, paths), run_dir(paths, spec, seed), paths, progress)


def train_models(scale: str, names, seeds=None, runs: str | None = None, progress: bool = True) -> list[dict]:
    """Every (model, seed) run of `names`, `study.jobs` at a time in separate processes (the pretraining
    run first where a fine-tuned model needs it). Finished runs are only read."""
    study = study_config(scale)
    jobs = [(n, s) for n in names for s in study.seeds_of(n, seeds)]
    if any(MODELS[n].regime == "finetune" for n, _ in jobs):
        train_model(scale, PRETRAIN, 0, runs, progress)
    run_bars = progress and study.jobs <= 1  # parallel runs: one bar over the runs instead
    results = in_parallel(train_model, [(scale, MODELS[n], s, runs, run_bars) for n, s in jobs], study.jobs,
                          f"training runs ({study.jobs} at a time)", progress)
    return [{"model": n, "seed": s, **r} for (n, s), r in zip(jobs, results)]


def in_parallel(fn, arg_tuples: list[tuple], jobs: int, desc: str, progress: bool = True) -> list:
    """fn(*args) for each args, `jobs` processes at a time (in this process for jobs <= 1), in order."""
    from tqdm.auto import tqdm  # noqa: PLC0415

    if jobs <= 1:
        return [fn(*args) for args in tqdm(arg_tuples, desc=desc, disable=not progress)]
    import multiprocessing as mp  # noqa: PLC0415

    # spawn, not fork: a forked child would inherit the parent's torch thread pool
    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(fn, *args) for args in arg_tuples]
        return [f.result() for f in tqdm(futures, desc=desc, disable=not progress)]


def models_table(scale: str, names, seeds=None, runs: str | None = None) -> pd.DataFrame:
    """The "Models used for evaluation" table, from the runs' own configurations and records."""
    import json  # noqa: PLC0415

    paths, study = paths_of(scale, runs), study_config(scale)
    rows = []
    for name, spec in [("pretrain", PRETRAIN), *((n, MODELS[n]) for n in names)]:
        for seed in ((0,) if name == "pretrain" else study.seeds_of(name, seeds)):
            d = run_dir(paths, spec, seed)
            config, record = json.loads((d / "config.json").read_text()), json.loads((d / "record.json").read_text())
            train = config["train"]
            rows.append({"model": name, "seed": seed, "regime": spec.regime, "data": f"{spec.data} x {spec.fraction:g}",
                         "context": config["model"]["block_size"], "lr": train["lr"],
                         "dropout": config["model"]["dropout"],
                         "training windows": config["train_windows"], "parameters": record["parameters"],
                         "steps": record["steps"], "best val MSE": record["best_val_mse"],
                         "training time (min)": record["wall_s"] / 60})
    table = pd.DataFrame(rows)
    save_table(table, paths.figures, "models",
               f"Models used for evaluation, scale `{load_params(scale).scale}` (the paper: 57 M parameters, "
               "52 h of pretraining and 12 h of fine-tuning on GPUs).")
    return table


def learning_curves_figure(scale: str, names, seed: int = 0, runs: str | None = None):
    from hmg.plots import learning_curves  # noqa: PLC0415

    paths = paths_of(scale, runs)
    runs_by_label = {"pretrain (Large observations)": run_dir(paths, PRETRAIN, 0),
                     **{n: run_dir(paths, MODELS[n], seed) for n in names}}
    fig = learning_curves(runs_by_label)
    save_figure(fig, paths.figures, "learning_curves")
    return fig


# -- 04, 05, 06 evaluation ------------------------------------------------------------------------------------
def _evaluate(scale: str, names, seeds, runs, progress, condition: str, clips_of_split, overrides: dict,
              keep=None) -> dict:
    """Records of the expert and of every (model, seed) under one protocol, keyed (name, seed, condition).
    Saved records are reused while their protocol and the model's training record are unchanged."""
    import json  # noqa: PLC0415

    from hmg import rollout as R  # noqa: PLC0415

    paths, study, cfg = paths_of(scale, runs), study_config(scale), rollout_config(scale, **overrides)
    jobs = [("expert", 0, None)] + [(n, s, run_dir(paths, MODELS[n], s)) for n in names for s in study.seeds_of(n, seeds)]
    out = {}
    for name, seed, model in jobs:
        path = paths.evaluation / f"{name}-s{seed}-{condition}.npz"
        config = {"protocol": asdict(cfg),
                  "trained": None if model is None else json.loads((model / "record.json").read_text())}
        if not (path.exists() and R.load_meta(path).get("config") == config):
            records = R.evaluate(model, clips_of_split, paths.clips, cfg, progress=progress,
                                 desc=f"{name} s{seed} {condition}")
            if keep is not None:
                records = [{k: v for k, v in r.items() if k not in R.RAGGED or k in keep} for r in records]
            R.save_records(records, path, {"model": name, "seed": seed, "condition": condition}, config)
        out[(name, seed, condition)] = R.load_records(path)[0]
    return out


def clips_of(scale: str, runs, splits) -> dict[str, int]:
    """Frame counts of the behaviours of `splits`."""
    from hmg.data import clip_frames, read_split  # noqa: PLC0415

    data_dir = paths_of(scale, runs).dataset("large")
    return clip_frames(data_dir, [c for split in splits for c in read_split(data_dir, split)])


def evaluate_models(scale: str, names, seeds=None, splits=("train", "val"), runs: str | None = None,
                    progress: bool = True) -> dict:
    """The paper's protocol: records of every (model, seed, split) and of the expert, keyed
    (name, seed, split); `study.train_prompts` / `val_prompts` episodes per behaviour."""
    study, out = study_config(scale), {}
    for split in splits:
        prompts = study.train_prompts if split == "train" else study.val_prompts
        out.update(_evaluate(scale, names, seeds, runs, progress, split, clips_of(scale, runs, [split]),
                             {"episodes_per_clip": prompts}))
    return out


def stress_conditions(scale: str) -> dict[str, dict]:
    """The stress protocol's conditions: name -> rollout overrides."""
    study = study_config(scale)
    prompt = rollout_config(scale).prompt_steps
    base = {"episodes_per_clip": study.stress_prompts}
    out = {f"push{p:g}": {**base, "push": float(p), "max_steps": prompt + round(study.push_seconds / CONTROL_TIMESTEP)}
           for p in study.pushes}
    if study.long_seconds:
        out["long"] = {**base, "noise": study.long_noise, "max_steps": round(study.long_seconds / CONTROL_TIMESTEP)}
    return out


def evaluate_stress(scale: str, names, seeds=None, runs: str | None = None, progress: bool = True) -> dict:
    """The stress protocol's records, keyed (name, seed, condition); only the joint angles are kept."""
    study, out = study_config(scale), {}
    for condition, overrides in stress_conditions(scale).items():
        clips = clips_of(scale, runs, study.long_splits if condition == "long" else ("train", "val"))
        out.update(_evaluate(scale, names, seeds, runs, progress, condition, clips, overrides, keep=("joints",)))
    return out


def pooled(records: dict, name: str, condition: str) -> list[dict]:
    """All seeds' episodes of a model under a condition (a split of the paper's protocol, or a stress one)."""
    return [r for (n, _, c), recs in records.items() if n == name and c == condition for r in recs]


def per_seed(records: dict, name: str, condition: str) -> list[list[dict]]:
    return [recs for (n, _, c), recs in sorted(records.items(), key=lambda kv: kv[0][1])
            if n == name and c == condition]


def dataset_size_figure(scale: str, records: dict, runs: str | None = None):
    """Mean episode length on validation behaviours against the share of Small (the paper's Fig. 4)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    def stats(name):
        mean, lo, hi = interval([np.array([r["length"] for r in recs]) * CONTROL_TIMESTEP
                                  for recs in per_seed(records, name, "val")])
        return mean, (lo, hi)

    fig, ax = plt.subplots(figsize=(5, 3.6))
    xs, names = [0.25, 0.5, 1.0], ["HMG-quarter", "HMG-half", "HMG"]
    means = [stats(n) for n in names]
    ax.errorbar(xs, [m for m, _ in means], yerr=np.array([[m - lo, hi - m] for m, (lo, hi) in means]).T,
                fmt="o-", capsize=3, label="HMG (pretrained, fine-tuned)")
    for name, style in (("MoCapAct-Large", "--"), ("MoCapAct-Small", ":")):
        m, (lo, hi) = stats(name)
        ax.axhline(m, ls=style, color="grey", label=f"{name} ({m:.2f} s)")
        ax.axhspan(lo, hi, color="grey", alpha=0.1)
    cap = cap_seconds(scale)
    ax.axhline(cap, color="k", lw=0.8, alpha=0.5)
    ax.set(xlabel="share of the Small set used for fine-tuning", ylabel="mean episode length (s)", xticks=xs,
           ylim=(0, cap * 1.05), title="Dataset size, validation behaviours (95 % CI over seeds and episodes)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    save_figure(fig, paths_of(scale, runs).figures, "dataset_size")
    return fig


def interval(groups) -> tuple[float, float, float]:
    """(mean over all values, 95 % interval resampling seeds then values) of per-seed value arrays."""
    from hmg.metrics import seed_bootstrap_ci  # noqa: PLC0415

    values = np.concatenate(groups) if groups else np.array([])
    return (float(np.nanmean(values)) if len(values) else np.nan, *seed_bootstrap_ci(groups))


def stress_tables(scale: str, records: dict, names) -> dict[str, pd.DataFrame]:
    """The stress protocol's tables (`push`, `long`), the expert first as the reference; intervals
    resample seeds, then episodes."""
    from hmg import metrics as M  # noqa: PLC0415

    study, models, out = study_config(scale), ["expert", *names], {}
    if study.pushes:
        rows = []
        for push in study.pushes:
            for m in models:
                groups = [M.survived(recs) for recs in per_seed(records, m, f"push{push:g}")]
                if not groups:
                    continue
                mean, lo, hi = interval(groups)
                rows.append({"model": m, "impulse (N·s)": push, "seeds": len(groups),
                             "episodes": sum(map(len, groups)), "survival": mean, "low": lo, "high": hi})
        out["push"] = pd.DataFrame(rows)
    if study.long_seconds:
        rows = []
        for m in models:
            by_seed = per_seed(records, m, "long")
            if not by_seed:
                continue
            mean, lo, hi = interval([M.survived(recs) for recs in by_seed])
            t_mean, t_lo, t_hi = interval([np.array([r["length"] for r in recs]) * CONTROL_TIMESTEP for recs in by_seed])
            rows.append({"model": m, "seeds": len(by_seed), "episodes": sum(map(len, by_seed)),
                         f"survived {study.long_seconds:g} s": mean, "low": lo, "high": hi,
                         "mean length (s)": t_mean, "length low": t_lo, "length high": t_hi})
        out["long"] = pd.DataFrame(rows)
    return out


def stress_figures(scale: str, records: dict, names, runs: str | None = None) -> dict[str, pd.DataFrame]:
    """The stress protocol's tables and figures: survival against push, and survival over the long
    horizon with execution noise (`stress_push.*`, `stress_long.*`)."""
    from hmg import metrics as M  # noqa: PLC0415
    from hmg.plots import survival_against_push, survival_curves  # noqa: PLC0415

    study, paths = study_config(scale), paths_of(scale, runs)
    tables = stress_tables(scale, records, names)
    if "push" in tables:
        save_table(tables["push"], paths.figures, "stress_push",
                   f"Stress protocol, scale `{scale}`: share of episodes still standing {study.push_seconds:g} s after "
                   "a horizontal push on the pelvis at the prompt's end, every behaviour, 95 % interval over "
                   "seeds and episodes (the paper has no such protocol).")
        save_figure(survival_against_push(tables["push"]), paths.figures, "stress_push")
    if "long" in tables:
        save_table(tables["long"], paths.figures, "stress_long",
                   f"Stress protocol, scale `{scale}`: {study.long_seconds:g}-s episodes with execution noise "
                   f"σ = {study.long_noise:g} after the prompt, {' and '.join(study.long_splits)} behaviours, 95 % "
                   "intervals over seeds and episodes.")
        max_steps = round(study.long_seconds / CONTROL_TIMESTEP)
        curves = {m: M.survival_curve(pooled(records, m, "long"), max_steps) for m in tables["long"]["model"]}
        save_figure(survival_curves(curves, f"Survival over {study.long_seconds:g} s, execution noise σ = "
                                    f"{study.long_noise:g}"), paths.figures, "stress_long")
    return tables


def continuation_table(scale: str, records: dict, names, split: str = "val", runs: str | None = None) -> pd.DataFrame:
    """Joint-angle error to the reference over the first seconds after the prompt, over all joints and per
    body part, per model with 95 % intervals over seeds and episodes: does the policy continue the
    prompted behaviour? The expert (Real) is the floor."""
    from hmg import metrics as M  # noqa: PLC0415
    from hmg.humanoid import Humanoid  # noqa: PLC0415

    study, paths = study_config(scale), paths_of(scale, runs)
    groups = M.joint_groups(Humanoid().joint_names)
    steps = round(study.continuation_seconds / CONTROL_TIMESTEP)
    rows = []
    for m in ["expert", *names]:
        errors = [M.continuation_error(recs, steps, groups) for recs in per_seed(records, m, split)]
        row = {"model": "Real (expert)" if m == "expert" else m, "seeds": len(errors),
               "episodes": sum(map(len, errors))}
        for j, part in enumerate(["all joints", *groups]):
            mean, lo, hi = interval([e[:, j] for e in errors])
            row[f"{part} (rad)"], row[f"{part} 95% CI"] = mean, f"[{lo:.4f}, {hi:.4f}]"
        rows.append(row)
    table = pd.DataFrame(rows)
    save_table(table, paths.figures, f"continuation_{split}",
               f"Continuation, scale `{scale}`: mean |q − q_ref| over the 56 joint angles and per body part in the "
               f"first {study.continuation_seconds:g} s after the prompt ({'validation' if split == 'val' else 'training'} "
               "behaviours), 95 % intervals over seeds and episodes. Memoryless-Large is the same GPT trained on "
               "Large with a context of one observation.")
    return table


# -- 07 qualitative ---------------------------------------------------------------------------------------------
def qualitative_figure(scale: str, records: dict, family: str, names, runs: str | None = None,
                       n_frames: int = 6, video_every: int = 2):
    """One behaviour of `family`, the same episode for each model (one row each), and an mp4 per model."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    from hmg.humanoid import Humanoid  # noqa: PLC0415
    from hmg.render import Renderer, reference_qpos, save_video  # noqa: PLC0415

    paths = paths_of(scale, runs)
    by_model = {n: {(r["clip"], r["episode"]): r for r in pooled(records, n, "val") if r["family"] == family}
                for n in names}
    common = sorted(set.intersection(*(set(v) for v in by_model.values())))
    if not common:
        print(f"no validation episode of family {family!r} at scale {scale!r}: skipped")
        return None
    key = common[0]
    renderer = Renderer(Humanoid(), 320, 240)
    horizon = min(len(by_model[n][key]["qpos"]) for n in names)
    times = np.linspace(0, horizon - 1, n_frames).astype(int)
    fig, axes = plt.subplots(len(names), n_frames, figsize=(2.0 * n_frames, 1.7 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        record = by_model[name][key]
        reference = reference_qpos(paths.clips, record)
        for col, t in enumerate(times):
            axes[row, col].imshow(renderer.frame(record["qpos"][t], None if reference is None else reference[t], t < 32))
            axes[row, col].set_title(f"{t * CONTROL_TIMESTEP:.1f} s", fontsize=7)
            axes[row, col].set_xticks([]), axes[row, col].set_yticks([])
        axes[row, 0].set_ylabel(name, fontsize=8)
        frames = renderer.episode(record["qpos"], reference, 32, every=video_every)
        save_video(frames, paths.figures / "videos" / f"{family}-{name}.mp4", every=video_every)
    renderer.close()
    fig.suptitle(f"{key[0]}, start frame {by_model[names[0]][key]['start']}: red = expert prompt, bronze = policy, "
                 "grey = reference", fontsize=8)
    fig.subplots_adjust(wspace=0.03, hspace=0.25)
    save_figure(fig, paths.figures, f"qualitative_{family}")
    return fig
