"""The study's steps as the notebooks run them. Each step reads a scale's parameters, skips work whose
outputs exist, and writes its tables and figures into the scale's figures directory."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from hmg.config import build_config, load_params
from hmg.layout import ACT_DIM, CONTROL_TIMESTEP, GPT_OBSERVABLES
from hmg.paths import RunPaths
from hmg.plots import save_figure
from hmg.report import save_table

# The paper's models: name -> (regime, training set, fraction of the set).
MODELS = {
    "HMG": ("finetune", "small", 1.0),
    "MoCapAct-Large": ("scratch", "large", 1.0),
    "MoCapAct-Small": ("scratch", "small", 1.0),
    "HMG-quarter": ("finetune", "small", 0.25),
    "HMG-half": ("finetune", "small", 0.5),
}
PRETRAIN = ("pretrain", "large", 1.0)


def paths_of(scale: str, runs: str | None = None) -> RunPaths:
    return RunPaths.for_scale(load_params(scale).scale, runs)


def run_dir(paths: RunPaths, regime: str, data: str, fraction: float, seed: int) -> Path:
    frac = "" if fraction == 1 else f"-f{fraction:g}"
    return paths.root / "models" / f"{regime}-{data}{frac}-s{seed}"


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
def train_model(scale: str, regime: str, data: str, fraction: float = 1.0, seed: int = 0,
                runs: str | None = None, progress: bool = True) -> dict:
    """One run of hmg.train with the scale's parameters (resumes, or returns a finished run's record)."""
    from hmg.train import config_from_params, train  # noqa: PLC0415

    paths = paths_of(scale, runs)
    overrides = {"data": data, "fraction": fraction, "seed": seed}
    if regime == "finetune":
        overrides["init"] = str(run_dir(paths, *PRETRAIN, seed=0))
    cfg = config_from_params(regime, scale, overrides)
    return train(cfg, run_dir(paths, regime, data, fraction, seed), paths, progress)


def train_models(scale: str, names, seeds, runs: str | None = None, progress: bool = True) -> list[dict]:
    return [{"model": n, "seed": s, **train_model(scale, *MODELS[n], seed=s, runs=runs, progress=progress)}
            for n in names for s in seeds]


def models_table(scale: str, names, seeds, runs: str | None = None) -> pd.DataFrame:
    """The "Models used for evaluation" table, from the runs' own configurations and records."""
    import json  # noqa: PLC0415

    paths = paths_of(scale, runs)
    rows = []
    for name, (regime, data, fraction) in [("pretrain", PRETRAIN), *((n, MODELS[n]) for n in names)]:
        for seed in ([0] if name == "pretrain" else seeds):
            d = run_dir(paths, regime, data, fraction, seed)
            config, record = json.loads((d / "config.json").read_text()), json.loads((d / "record.json").read_text())
            rows.append({"model": name, "seed": seed, "regime": regime, "data": f"{data} x {fraction:g}",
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
    runs_by_label = {"pretrain (Large observations)": run_dir(paths, *PRETRAIN, seed=0),
                     **{n: run_dir(paths, *MODELS[n], seed=seed) for n in names}}
    fig = learning_curves(runs_by_label)
    save_figure(fig, paths.figures, "learning_curves")
    return fig


# -- 04, 05, 06 evaluation ------------------------------------------------------------------------------------
def evaluate_models(scale: str, names, seeds, splits=("train", "val"), runs: str | None = None,
                    progress: bool = True) -> dict:
    """Motion-completion records of every (model, seed, split) and of the expert, reusing saved ones."""
    from hmg import rollout as R  # noqa: PLC0415
    from hmg.data import clip_frames, read_split  # noqa: PLC0415

    params, paths = load_params(scale), paths_of(scale, runs)
    cfg = build_config(R.RolloutConfig, params.rollout, f"params/{params.scale}.yaml rollout")
    data_dir = paths.dataset("large")
    out = {}
    for split in splits:
        names_in_split = read_split(data_dir, split)
        clips = clip_frames(data_dir, names_in_split)
        jobs = [("expert", 0, None)] + [(n, s, run_dir(paths, *MODELS[n], seed=s)) for n in names for s in seeds]
        for name, seed, model in jobs:
            path = paths.root / "evaluation" / f"{name}-s{seed}-{split}.npz"
            if not path.exists():
                records = R.evaluate(model, clips, paths.clips, cfg, progress=progress)
                R.save_records(records, path, {"model": name, "split": split, "seed": seed})
            out[(name, seed, split)] = R.load_records(path)[0]
    return out


def pooled(records: dict, name: str, split: str) -> list[dict]:
    """All seeds' episodes of a model on a split."""
    return [r for (n, _, s), recs in records.items() if n == name and s == split for r in recs]


def dataset_size_figure(scale: str, records: dict, seeds, runs: str | None = None):
    """Mean episode length on validation behaviours against the share of Small (the paper's Fig. 4)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    from hmg.metrics import bootstrap_ci  # noqa: PLC0415

    def stats(name):
        seconds = np.array([r["length"] for r in pooled(records, name, "val")]) * CONTROL_TIMESTEP
        return seconds.mean(), bootstrap_ci(seconds)

    fig, ax = plt.subplots(figsize=(5, 3.6))
    xs, names = [0.25, 0.5, 1.0], ["HMG-quarter", "HMG-half", "HMG"]
    means = [stats(n) for n in names]
    ax.errorbar(xs, [m for m, _ in means], yerr=np.array([[m - lo, hi - m] for m, (lo, hi) in means]).T,
                fmt="o-", capsize=3, label="HMG (pretrained, fine-tuned)")
    for name, style in (("MoCapAct-Large", "--"), ("MoCapAct-Small", ":")):
        m, (lo, hi) = stats(name)
        ax.axhline(m, ls=style, color="grey", label=f"{name} ({m:.2f} s)")
        ax.axhspan(lo, hi, color="grey", alpha=0.1)
    cap = load_params(scale).rollout.get("max_steps", 500) * CONTROL_TIMESTEP
    ax.axhline(cap, color="k", lw=0.8, alpha=0.5)
    ax.set(xlabel="share of the Small set used for fine-tuning", ylabel="mean episode length (s)", xticks=xs,
           ylim=(0, cap * 1.05), title=f"Dataset size, validation behaviours ({len(list(seeds))} seed(s), 95 % CI)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    save_figure(fig, paths_of(scale, runs).figures, "dataset_size")
    return fig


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
