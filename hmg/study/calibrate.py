"""`make calibrate`: the sweep that chose the scale's training recipe and its stopping rule.

    python -m hmg calibrate --scale default

Every point of `params/<scale>.yaml` calibration.points is a candidate: the scale's train parameters for its
regime and data, then the point's own (lr, freeze, head_first, ...), trained once per calibration seed (seeds
the study does not use), `calibration.jobs` at a time, beside the calibration's own pretraining runs, which the
fine-tuning points start from (seed seeds[i] from pretraining run pretrain_seeds[i mod their number]). The
pretraining runs and the runs from scratch train under `calibration.watch`, a patience generous enough that they
go on well past their best, so that their validation curves show what each candidate stopping rule
(`calibration.stopping`) would have done; the fine-tuning candidates train under the scale's own rule, as the
study's runs do:

- `calibration_stopping.*`: each rule replayed on every curve (hmg.learn.stopping.replay): where it stops, and
  by how much the best validation MSE fell when the run went on for half as many steps again. The rule chosen
  is the one with the fewest steps in all whose every covered check stays within `calibration.tolerance`.
- `calibration.*`: every run, measured offline (best validation MSE) and in closed loop on the calibration
  seeds' *training* behaviours (motion completion, the paper's protocol), which is what the recipe is chosen on;
  `calibration_candidates.*`: the candidates over their seeds, and the fine-tuning recipe chosen: the highest
  mean episode length over the seeds' runs. Validation behaviours and the study's seeds play no part.

The choice is then written into the params file by hand, and the report quotes the tables.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hmg.evaluate import metrics
from hmg.evaluate.records import record_path, saved_records
from hmg.evaluate.rollout import evaluate
from hmg.io import read_jsonl, save_figure, save_table
from hmg.learn.stopping import StoppingRule, replay
from hmg.learn.train import train
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.study.study import PRETRAIN, ModelSpec, Study
from hmg.study.training import in_parallel

PRETRAINING = {"regime": "pretrain", "data": "large"}


def point_name(point: dict) -> str:
    own = sorted((k, v) for k, v in point.items() if k != "seeds")
    return "-".join(f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in own)


def seeds_of(study: Study, point: dict) -> tuple[int, ...]:
    """A point's calibration seeds: its own `seeds`, else calibration.seeds (pretraining: pretrain_seeds)."""
    section = study.params.calibration
    if point == PRETRAINING:
        return section.pretrain_seeds or section.seeds
    return tuple(point.get("seeds", section.seeds))


def run_dir(study: Study, point: dict, seed: int):
    """A calibration run's directory (the pretraining runs: pretrain-s<seed>)."""
    name = "pretrain" if point == PRETRAINING else point_name(point)
    return study.paths.calibration / f"{name}-s{seed}"


def pretraining_seed(study: Study, seed: int) -> int:
    """The calibration pretraining run that fine-tuning seed `seed` starts from."""
    runs, seeds = seeds_of(study, PRETRAINING), study.params.calibration.seeds
    if seed not in seeds:
        raise ValueError(
            f"{study.params.path}: a fine-tuning point's seed {seed} is not in calibration.seeds {list(seeds)}, "
            "which say which pretraining run each seed starts from"
        )
    return runs[seeds.index(seed) % len(runs)]


def train_point(study: Study, point: dict, seed: int) -> dict:
    """One candidate's run at one calibration seed: the study's recipe for its regime and data, then the
    point's own settings, then the watch rule; a fine-tuning point starts from its seed's pretraining_seed."""
    out = run_dir(study, point, seed)
    watch = study.params.calibration.watch if point["regime"] != "finetune" else {}
    if point == PRETRAINING:
        watch = watch | study.params.calibration.pretrain_watch
        return train(study.train_config(PRETRAIN, seed, **watch), out, study.paths, progress=False)
    spec = ModelSpec(point["regime"], point["data"], point.get("fraction", 1.0))
    extra = watch | {k: v for k, v in point.items() if k not in ("regime", "data", "fraction", "seeds")}
    if spec.regime == "finetune":
        extra["init"] = str(run_dir(study, PRETRAINING, pretraining_seed(study, seed)))
    return train(study.train_config(spec, seed, **extra), out, study.paths, progress=False)


def calibrate(study: Study, progress: bool = True) -> pd.DataFrame:
    section = study.params.calibration
    if not section.points:
        raise ValueError(f"{study.params.path}: calibration.points is empty; nothing to sweep")
    tuned = [p for p in section.points if p["regime"] == "finetune"]
    first = [PRETRAINING] * bool(tuned) + [p for p in section.points if p not in tuned]
    # The longest runs first (pretraining, then the runs on Large), so that the last minutes are not one run alone.
    first.sort(key=lambda p: (p["regime"] != "pretrain", p["data"] != "large"))
    runs = [(p, s) for p in first for s in seeds_of(study, p)]
    in_parallel(train_point, [(study, p, s) for p, s in runs], section.jobs, "calibration runs", progress)
    later = [(study, p, s) for p in tuned for s in seeds_of(study, p)]
    in_parallel(train_point, later, section.jobs, "fine-tuning points", progress)
    summary = candidates_table(study, [(p, s) for p, s in runs + [(p, s) for _, p, s in later] if p != PRETRAINING])
    if section.stopping:  # the curves: pretraining and the runs from scratch, trained on past their best
        passed_over = set(summary.candidate[(summary.regime == "scratch") & summary.rated & ~summary.chosen])
        stopping_table(study, runs, passed_over)
    return summary


def _read(run) -> tuple[dict, dict, list[dict]]:
    return (
        json.loads((run / "config.json").read_text()),
        json.loads((run / "record.json").read_text()),
        read_jsonl(run / "log.jsonl"),
    )


def _label(point: dict) -> str:
    if point == PRETRAINING:
        return "pretraining"
    own = [
        f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
        for k, v in point.items()
        if k not in ("regime", "data", "seeds")
    ]
    return f"{point['regime']} on {point['data']}" + (f" ({', '.join(own)})" if own else "")


def candidates_table(study: Study, runs: list[tuple[dict, int]]) -> pd.DataFrame:
    """`calibration.*` (every run) and `calibration_candidates.*` (each point over its seeds, the choice)."""
    section, paths = study.params.calibration, study.paths
    protocol = study.params.rollout_config(episodes_per_clip=section.prompts)
    behaviours = study.clips(["train"])
    cap = protocol.max_steps * CONTROL_TIMESTEP
    rows = []
    for point, seed in runs:
        run = run_dir(study, point, seed)
        config, record, log = _read(run)
        episodes = _closed_loop(study, run, seed, behaviours, protocol, record)
        rows.append(
            {
                "candidate": _label(point),
                "seed": seed,
                "regime": point["regime"],
                "data": config["train"]["data"],
                "lr": config["train"]["lr"],
                "freeze": config["train"]["freeze"],
                "head first": config["train"].get("head_first", 0),
                "steps": record["steps"],
                "best val MSE": record["best_val_mse"],
                "at step": record["best_step"],
                "final train MSE": float(np.mean([entry["train_mse"] for entry in log[-5:]])),
                "training episodes": len(episodes),
                "mean length (s)": metrics.seconds(episodes).mean(),
                f"reached {cap:g} s": float(np.mean([r["capped"] for r in episodes])),
                "training time (min)": record["wall_s"] / 60,
            }
        )
    table = pd.DataFrame(rows)
    seeds = ", ".join(map(str, section.seeds))
    save_table(
        table,
        paths.figures,
        "calibration",
        f"Calibration runs, scale `{study.scale}` (`make calibrate`), seeds {seeds} (the study uses none of them), "
        f"the runs from scratch trained on past their best ({_watch(section.watch)}), the fine-tuning candidates "
        "under the scale's own rule, each run's best checkpoint measured: offline "
        "validation MSE of the normalised target, and motion completion on the training behaviours "
        f"({protocol.episodes_per_clip} prompts each, {cap:g}-s cap), the criterion that chooses the fine-tuning "
        "recipe. The paper: lr 3e-6 from scratch and 3e-7 to fine-tune (57 M parameters, constant, no warm-up).",
    )
    summary = (
        table.groupby("candidate", sort=False)
        .agg(
            regime=("regime", "first"),
            seeds=("seed", "size"),
            mean_length=("mean length (s)", "mean"),
            sd_length=("mean length (s)", "std"),
            mean_mse=("best val MSE", "mean"),
            mean_steps=("at step", "mean"),
        )
        .reset_index()
        .rename(
            columns={
                "mean_length": "mean length over runs (s)",
                "sd_length": "sd over runs (s)",
                "mean_mse": "best val MSE (mean)",
                "mean_steps": "steps to best (mean)",
            }
        )
    )
    tuned = summary[summary.regime == "finetune"]
    chosen = tuned["mean length over runs (s)"].idxmax() if len(tuned) else None
    summary["chosen"] = summary.index == chosen
    rates = _rate_choices(summary, runs, section.tolerance)
    summary["rated"] = summary.candidate.isin(rates)
    summary.loc[summary.candidate.isin(rates.values()), "chosen"] = True
    save_table(
        summary,
        paths.figures,
        "calibration_candidates",
        f"The candidates over their calibration seeds ({seeds}), scale `{study.scale}`. The rules fixed before "
        "the runs (docs/decision-log.md): the fine-tuning recipe with the highest mean over the seeds' runs of "
        "the mean episode length on the training behaviours"
        + (f" ({summary.candidate[chosen]})" if chosen is not None else " (no fine-tuning candidate here)")
        + "; where a run from scratch has candidate rates (`rated`), the one with the highest such mean among "
        f"those whose best validation MSE is within {section.tolerance:.0%} of the lowest rate's"
        + "".join(f" ({rate})" for rate in dict.fromkeys(rates.values()))
        + ".",
    )
    save_figure(_figure(table), paths.figures, "calibration")
    return summary


def _rate_choices(summary: pd.DataFrame, runs: list[tuple[dict, int]], tolerance: float) -> dict[str, str]:
    """{candidate: the rate chosen for its run} for each run from scratch calibrated at more than one rate (the
    points that set their `lr` and nothing else): the longest mean episodes among the rates whose best validation
    MSE is within `tolerance` of the lowest rate's."""
    choices = {}
    rates = {
        _label(p): p for p, _ in runs if p["regime"] == "scratch" and set(p) - {"regime", "data", "seeds"} == {"lr"}
    }
    for data in dict.fromkeys(p["data"] for p in rates.values()):
        group = summary[summary.candidate.isin([c for c, p in rates.items() if p["data"] == data])]
        if len(group) < 2:
            continue
        lowest = group["best val MSE (mean)"][group.candidate.map(lambda c: rates[c]["lr"]).idxmin()]
        fit = group[group["best val MSE (mean)"] <= (1 + tolerance) * lowest]
        best = fit.candidate[fit["mean length over runs (s)"].idxmax()]
        choices.update(dict.fromkeys(group.candidate, best))
    return choices


def _closed_loop(study: Study, run, seed: int, behaviours, protocol, record: dict) -> list[dict]:
    """A calibration run's episodes on the training behaviours, saved in its directory and reused while its
    protocol and its training record are unchanged (a rerun of the sweep measures only what is new)."""
    path = record_path(run, "episodes", "train", protocol.seed)  # <run>/episodes-train-r<seed>.npz
    config = {"protocol": asdict(protocol), "trained": record}
    made_by = {"model": run.name, "run": run.name, "training_seed": seed, "protocol": "calibration-train"}
    made_by |= {"rollout_seed": protocol.seed}
    return saved_records(
        path, config, made_by, lambda: evaluate(run, behaviours, study.paths.clips, protocol, progress=False)
    )


def _watch(watch: dict) -> str:
    return ", ".join(f"{k} {v:g}" for k, v in watch.items()) or "the scale's own rule"


def _figure(table: pd.DataFrame):
    fig, (mse_ax, length_ax) = plt.subplots(1, 2, figsize=(10, 3.8))
    labels = list(dict.fromkeys(table.candidate))
    for i, label in enumerate(labels):
        rows = table[table.candidate == label]
        mse_ax.scatter([i] * len(rows), rows["best val MSE"], color=f"C{i % 10}")
        length_ax.scatter([i] * len(rows), rows["mean length (s)"], color=f"C{i % 10}")
        length_ax.hlines(rows["mean length (s)"].mean(), i - 0.3, i + 0.3, color=f"C{i % 10}")
    mse_ax.set(yscale="log", ylabel="best validation MSE (per run)", title="offline")
    length_ax.set(ylabel="mean episode length (s), training behaviours", title="closed loop (bar: mean over runs)")
    for ax in (mse_ax, length_ax):
        ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def stopping_table(study: Study, runs: list[tuple[dict, int]], passed_over: set[str] = frozenset()) -> pd.DataFrame:
    """`calibration_stopping.*`: every candidate rule replayed on every calibration run's validation curve, and
    the rule chosen on the curves that the study's runs follow (not those of the rates `passed_over`);
    `calibration_curves.csv`, the curves themselves."""
    section, paths = study.params.calibration, study.paths
    curves = {}
    for point, seed in runs:
        config, _, log = _read(run_dir(study, point, seed))
        curves[(_label(point), seed)] = [(e["step"], e["val_mse"]) for e in log if "val_mse" in e]
    interval = config["train"]["val_interval"]
    rules = [StoppingRule.of(r, interval) for r in section.stopping]
    followed = {key: curve for key, curve in curves.items() if key[0] not in passed_over}
    rows, per_rule = [], []
    for rule in rules:
        replays = {key: replay(rule, curve) for key, curve in curves.items()}
        for (label, seed), r in replays.items():
            rows.append({"rule": rule.name, "run": label, "seed": seed, **(r or {"stop": np.nan})})
        replays = [(key, r) for key, r in replays.items() if key in followed]
        stopped = [r for _, r in replays if r is not None]
        checked = [r for r in stopped if r["covered"]]
        per_rule.append(
            {
                "rule": rule.name,
                "runs": len(replays),
                "stopped within the curve": len(stopped),
                "checked (curve reaches 1.5 x stop)": len(checked),
                f"over {section.tolerance:.0%}": sum(r["gain"] > section.tolerance for r in checked),
                "largest gain": max((r["gain"] for r in checked), default=np.nan),
                "steps in all": sum(r["stop"] for r in stopped),
            }
        )
    summary = pd.DataFrame(per_rule)
    passing = summary[  # a stop that the curve does not cover is not a check passed
        (summary["stopped within the curve"] == summary.runs)
        & (summary["checked (curve reaches 1.5 x stop)"] == summary.runs)
        & (summary[f"over {section.tolerance:.0%}"] == 0)
    ]
    chosen = passing["steps in all"].idxmin() if len(passing) else None
    summary["chosen"] = summary.index == chosen
    save_table(
        summary,
        paths.figures,
        "calibration_stopping",
        f"The stopping rule, scale `{study.scale}` (`make calibrate`): each candidate replayed on the validation "
        f"curves of {len(followed)} calibration runs ({_curve_list(followed)}) trained on past their "
        f"best ({_watch(section.watch)})"
        + (
            f"; the rates passed over ({'; '.join(sorted(passed_over))}) are in the per-run table"
            if passed_over
            else ""
        )
        + ". The check: continued for half as many steps again, a run stopped by the "
        f"rule finds a best validation MSE at most {section.tolerance:.0%} lower (`gain`). Chosen (fixed before the "
        "runs): the fewest steps in all among the rules that stop every run, each stop checked and passed"
        + (f": {summary.rule[chosen]}." if chosen is not None else "; none passes.")
        + " Per run: calibration_stopping_runs.csv.",
    )
    save_table(pd.DataFrame(rows), paths.figures, "calibration_stopping_runs", "Each rule on each calibration run.")
    save_table(
        pd.DataFrame([{"run": k[0], "seed": k[1], "step": s, "val MSE": m} for k, c in curves.items() for s, m in c]),
        paths.figures,
        "calibration_curves",
        "The calibration runs' validation curves.",
    )
    save_figure(_stopping_figure(curves, rules, summary), paths.figures, "calibration_stopping")
    return summary


def _curve_list(curves: dict) -> str:
    by_run: dict[str, list[int]] = {}
    for label, seed in curves:
        by_run.setdefault(label, []).append(seed)
    return "; ".join(f"{label} at seeds {', '.join(map(str, seeds))}" for label, seeds in by_run.items())


def _stopping_figure(curves: dict, rules: list[StoppingRule], summary: pd.DataFrame):
    labels = list(dict.fromkeys(label for label, _ in curves))
    cols = min(4, len(labels))
    rows = -(-len(labels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False)
    for ax, label in zip(axes.flat, labels):
        for (run, seed), curve in curves.items():
            if run != label:
                continue
            ax.plot(*zip(*curve), lw=0.8, color="grey", alpha=0.6)
            for i, rule in enumerate(rules):
                r = replay(rule, curve)
                if r is not None:
                    ax.plot(
                        r["stop"],
                        r["best"],
                        "v",
                        color=f"C{i}",
                        ms=5,
                        label=rule.name if seed == curves_seed(curves, label) else None,
                    )
        ax.set(title=label, yscale="log", xlabel="step", ylabel="validation MSE")
        ax.title.set_fontsize(8)
        ax.grid(alpha=0.3, which="both")
    for ax in list(axes.flat)[len(labels) :]:
        ax.axis("off")
    if axes.flat[0].get_legend_handles_labels()[0]:
        axes.flat[0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def curves_seed(curves: dict, label: str) -> int:
    """The first seed of a candidate's curves (the one whose markers the legend names)."""
    return next(seed for run, seed in curves if run == label)
