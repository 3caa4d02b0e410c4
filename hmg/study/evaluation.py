"""Steps 04 to 06: motion completion on every protocol, and the tables and figures made of its records."""

from __future__ import annotations

import json
from dataclasses import asdict

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hmg.config import (
    RolloutConfig,
)
from hmg.evaluate import inference, metrics
from hmg.evaluate.records import RAGGED, record_path, saved_records
from hmg.evaluate.rollout import evaluate
from hmg.io import save_figure, save_table
from hmg.learn.checkpoint import model_from_checkpoint
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.sim.humanoid import Humanoid
from hmg.study import plots
from hmg.study.study import MAIN, MODELS, Study
from hmg.study.watch import EvaluationClock


# -- 04, 05, 06 evaluation ------------------------------------------------------------------------------------
def _evaluate(
    study: Study, names, seeds, progress, condition: str, clips, cfg: RolloutConfig, keep=None, context=None
) -> dict:
    """Records of the expert and of every (model, seed) under one protocol, keyed (name, seed, condition).
    Saved records are reused while their protocol and the model's training record are unchanged. `context`:
    the models' history cut to their last observations (`cut_name`), the expert's records as they are."""
    paths = study.paths
    jobs = [("expert", 0, None)] + [(n, s, study.trained_run(n, s)) for n in names for s in study.seeds_of(n, seeds)]
    out, plans = {}, {}  # the plan on MoCapAct data: one for the expert, one shared by every model
    clock = None if progress else EvaluationClock(len(jobs), f"evaluation ({condition})")
    for name, seed, model in jobs:
        run = "expert" if model is None else model.name if context is None else f"{model.name}-cut{context}"
        path = record_path(paths.evaluation, run, condition, cfg.seed)
        name = name if model is None or context is None else cut_name(name, context)
        made_by = {"model": name, "run": run, "training_seed": None if model is None else seed}
        made_by |= {"protocol": condition, "rollout_seed": cfg.seed}
        config = {
            "protocol": asdict(cfg),
            "trained": None if model is None else json.loads((model / "record.json").read_text()),
            **({} if model is None or context is None else {"context": context}),
        }

        def make(name=name, seed=seed, model=model):
            if clock:
                clock.next(f"{name} s{seed}")
            if (model is None) not in plans:
                plans[model is None] = study.release_episodes(clips, cfg, whole=model is None)
            records = evaluate(
                model,
                clips,
                paths.clips,
                cfg,
                progress=progress,
                desc=f"{name} s{seed} {condition}",
                context=None if model is None else context,
                **plans[model is None],
            )
            if keep is None:
                return records
            return [{k: v for k, v in r.items() if k not in RAGGED or k in keep} for r in records]

        out[(name, seed, condition)] = saved_records(path, config, made_by, make)
    return out


def cut_name(name: str, context: int) -> str:
    """A model evaluated with its history cut to its last `context` observations (no training)."""
    return f"{name} cut to {context}"


def evaluate_models(
    study: Study, names, seeds=None, splits=("train", "val"), progress: bool = True, context: int | None = None
) -> dict:
    """The paper's protocol: records of every (model, seed, split) and of the expert, keyed
    (name, seed, split); `study.train_prompts` / `val_prompts` episodes per behaviour. `context`: each
    model's history cut to that many observations, keyed `cut_name(name, context)`."""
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
                context=context,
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


def evaluate_scaling(study: Study, names, seeds=None, progress: bool = True) -> dict:
    """The scaling curve's records: the paper's protocol on validation behaviours, and the stress protocol
    where `study.scaling_stress` asks for it on every size."""
    records = evaluate_models(study, names, seeds, ("val",), progress)
    if study.config.scaling_stress:
        records.update(evaluate_stress(study, names, seeds, progress))
    return records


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
    return (float(np.nanmean(values)) if len(values) else np.nan, *inference.seed_bootstrap_ci(groups))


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
    features = model_from_checkpoint(study.trained_run("pretrain", 0))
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
