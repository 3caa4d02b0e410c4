"""The verdicts, measured into the claims' table (hmg.study.claims): the protocols a comparison runs on, the
gate on training (whether each side of a comparison was trained to its best, stopped by patience), the
quicker claim from the closed-loop curves, Small's 5-s limit by its median, the trend of the from-scratch
curve over its sizes, HMG on fractions of Small, the prediction scores, and the share of Large's lead that
a model recovers."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from scipy import stats

from hmg.evaluate import inference, metrics
from hmg.io import save_figure, save_table
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.study import curves
from hmg.study.claims import GATED_ON_CONVERGENCE, NON_INFERIORITY, RUN_TEST, Claims
from hmg.study.evaluation import per_seed, seed_groups
from hmg.study.scaling import transitions
from hmg.study.study import RIVAL, Study


def closed_loop_protocols(study: Study) -> list[tuple]:
    """The episode-length protocols that a comparison runs on: (protocol, split, record conditions, value of
    an episode, unit): the paper's on validation and training behaviours, then the pushes and the long horizon
    where the scale has them."""
    cfg = study.config
    pushes = [f"push{p:g}" for p in cfg.pushes]
    return [
        ("paper", "val", "val", metrics.seconds, "s"),
        ("paper", "train", "train", metrics.seconds, "s"),
        *([("push", "all", pushes, metrics.survived, "standing")] if cfg.pushes else []),
        *([("noise", "val", "long", metrics.seconds, "s")] if cfg.long_seconds else []),
    ]


def continuation_error(study: Study):
    """Per episode, the joint error to the reference over the continuation (study.continuation_seconds)."""
    steps = round(study.config.continuation_seconds / CONTROL_TIMESTEP)
    return lambda recs: metrics.continuation_error(recs, steps, {})[:, 0]


def stopped_by_patience(study: Study, name: str, seeds=None) -> tuple[int, int]:
    """(seeds of a model whose run stopped by patience, its seeds with a finished run)."""
    records = [study.run_dir(study.models[name], s) / "record.json" for s in study.seeds_of(name, seeds)]
    done = [json.loads(r.read_text()) for r in records if r.exists()]
    return sum(r.get("stopped") == "patience" for r in done), len(done)


def convergence(study: Study, name: str, seeds=None) -> str:
    k, n = stopped_by_patience(study, name, seeds)
    return f"{name}: {k} of {n} seeds stopped by patience" + ("" if k == n else f", {n - k} at the step cap")


def gate_on_convergence(claims, study: Study, seeds=None) -> None:
    """Untestable where a side of a data-efficiency comparison did not stop by patience in every seed;
    `as_long_as_large` says whether MoCapAct-Large converged."""
    for row in claims.rows:
        if row["claim"] in GATED_ON_CONVERGENCE:
            sides = row.get("sides", GATED_ON_CONVERGENCE[row["claim"]])
            short = [n for n in sides if n in study.models and _not_converged(study, n, seeds)]
            if short:
                reason = "not trained to its best (" + "; ".join(convergence(study, n, seeds) for n in short) + ")"
                claims.untestable(row, reason)
        elif row["claim"] == "as_long_as_large":
            row["evidence"] += "; " + convergence(study, "MoCapAct-Large", seeds)


def _not_converged(study: Study, name: str, seeds) -> bool:
    k, n = stopped_by_patience(study, name, seeds)
    return n == 0 or k < n


def small_beyond_5s(claims, records: dict, cap: float) -> None:
    """MoCapAct-Small "cannot generate beyond about 5 s": its median episode with a 95 % interval (seeds,
    then episodes) below 5 s; above it, contradicted; a verdict that one episode cannot flip."""
    groups = seed_groups(records, "MoCapAct-Small", "val")
    if not groups:
        return
    values = np.concatenate(groups)
    median = float(np.median(values))
    low, high = inference.seed_bootstrap_ci(groups, statistic=np.median)
    claims.add(
        "small_fails_beyond_5s",
        "paper",
        "val",
        f"median episode {median:.2f} s [{low:.2f}, {high:.2f}]; {np.mean(values > 5.0):.0%} of episodes "
        f"last longer than 5 s (cap {cap:g} s)",
        median,
        5.0,
        np.nan,
        (high < 5.0) if cap > 5.0 else None,
        contradicted=low > 5.0,
        test="runs, then episodes: bootstrap of the median",
        runs=(len(groups), 0),
        interval=(low, high),
        reason="" if cap > 5.0 else f"the episode cap {cap:g} s is not above 5 s",
    )


def scratch_trend(claims, study: Study, records: dict) -> None:
    """`more_data_helps_scratch`: the from-scratch curve rises with its size: Spearman's rank correlation of each
    seed's mean validation episode with its training set's size (log transitions), and its p-value."""
    names = study.scaling_names("scratch")
    points = [
        (np.log(transitions(study, study.models[n])), float(g.mean()))
        for n in names
        for g in seed_groups(records, n, "val")
    ]
    if len({x for x, _ in points}) < 3:
        return
    rho, p = stats.spearmanr(*zip(*points))
    claims.add(
        "more_data_helps_scratch",
        "paper",
        "val",
        f"Spearman ρ = {rho:.2f} over {len(points)} (size, seed) points of {len(names)} sizes",
        rho,
        0.0,
        p,
        bool(rho > 0 and p < 0.05),
        contradicted=bool(rho < 0 and p < 0.05),
        test="runs: Spearman over (size, run) points",
        runs=(len(points), 0),
    )


def quicker_claims(claims, study: Study, lengths: dict) -> dict | None:
    """`quicker`: HMG reaches MoCapAct-Small's best mean episode in fewer optimiser steps than Small, counted
    as the paper counts (fine-tuning steps only) and with the pretraining added; supported where at least
    95 % of the bootstrap resamples say so, contradicted where 95 % have HMG get there later (never getting
    there is neither)."""
    race = curves.quicker(lengths, curves.pretraining_steps(study))
    if race is None:
        return None
    for protocol, shift in (("fine-tuning", 0), ("with pretraining", race["pretraining_steps"])):
        share = race["share_quicker"][protocol]
        hmg_at = race["hmg_steps"]
        reached = (
            f"HMG reaches it at step {hmg_at + shift}" if hmg_at is not None else "HMG never reaches it"
        ) + f" ({protocol}{'' if not shift else f': {shift} pretraining steps added'})"
        claims.add(
            "quicker",
            f"curves ({protocol})",
            "val",
            f"MoCapAct-Small's best curve point {race['target_s']:.2f} s at step {race['small_steps']}; {reached}; "
            f"HMG quicker in {share:.0%} of resamples",
            np.nan if hmg_at is None else hmg_at + shift,
            race["small_steps"],
            1 - share,
            share >= 0.95,
            contradicted=race["share_later"][protocol] >= 0.95,
            test="runs, then episodes: bootstrap of the race",
        )
    return race


def paper_rule_reading(study: Study, lengths: dict) -> str:
    """The paper's rule as a second reading of the curves: HMG at a fifth of the steps that MoCapAct-Small
    took to its best (its seeds' mean), against Small's evaluated models."""
    k, n = stopped_by_patience(study, "MoCapAct-Small")
    runs = [study.run_dir(study.models["MoCapAct-Small"], s) for s in study.seeds_of("MoCapAct-Small")]
    best = [json.loads((r / "record.json").read_text())["best_step"] for r in runs if (r / "record.json").exists()]
    if not best:
        return ""
    fifth = round(np.mean(best) / 5)
    hmg = curves.at_step(lengths, "HMG", fifth)
    steps, small = curves.grid(lengths, "MoCapAct-Small")
    small_best = np.concatenate(small[steps[-1]]).mean() if steps else np.nan
    if hmg is None:
        return f"The paper's rule (fine-tuning N/5): no HMG checkpoint at or before step {fifth}."
    return (
        f"The paper's rule as a second reading: MoCapAct-Small took {np.mean(best):.0f} steps to its best (mean of "
        f"{n} seeds, {k} stopped by patience); at a fifth of that, step {fifth} (curve point {hmg[0]}), HMG lasts "
        f"{hmg[1]:.2f} s on the curves' protocol against Small's best models' {small_best:.2f} s."
    )


FRACTIONS = ("HMG-quarter", "HMG-half")


def fractions_between(claims: Claims, records: dict, present) -> None:
    """`fractions_between`: HMG on ¼ and on ½ of Small each outlasts MoCapAct-Small (run-level, p < 0.05) and
    lasts at most as long as MoCapAct-Large; contradicted where either is significantly shorter than Small."""
    names = (*FRACTIONS, "MoCapAct-Small", "MoCapAct-Large")
    if not set(names) <= set(present):
        return
    groups = {n: seed_groups(records, n, "val") for n in names}
    mean = {n: float(inference.run_means(g).mean()) for n, g in groups.items()}
    vs_small = {n: inference.compare_runs(groups[n], groups["MoCapAct-Small"]) for n in FRACTIONS}
    lo, hi = mean["MoCapAct-Small"], mean["MoCapAct-Large"]
    testable = all(c.testable for c in vs_small.values())
    worst = max(vs_small.values(), key=lambda c: np.nan_to_num(c.p, nan=2.0))  # an untested side first
    claims.add(
        "fractions_between",
        "paper",
        "val",
        "; ".join(
            f"{n} {mean[n]:.2f} s (A − Small {c.difference:+.2f} [{c.low:.2f}, {c.high:.2f}], {c.runs_a} vs "
            f"{c.runs_b} runs, p = {c.p:.2g})"
            for n, c in vs_small.items()
        )
        + f"; Small {lo:.2f} s, Large {hi:.2f} s",
        mean["HMG-quarter"],
        mean["HMG-half"],
        worst.p,
        all(c.difference > 0 and c.p < 0.05 and mean[n] <= hi for n, c in vs_small.items()) if testable else None,
        contradicted=any(c.difference < 0 and c.p < 0.05 for c in vs_small.values()),
        test=RUN_TEST,
        runs=(min(c.runs_a for c in vs_small.values()), worst.runs_b),
        detectable=max(c.detectable for c in vs_small.values()),
        reason=""
        if testable
        else f"too few runs: {worst.runs_a} vs {worst.runs_b} can reach p = "
        f"{inference.smallest_p(worst.runs_a, worst.runs_b):.2g} at best",
    )


def scores_at_least_large(claims: Claims, records: dict, scores: pd.DataFrame) -> None:
    """`scores_at_least_large`: HMG's FID at most MoCapAct-Large's (one number per model, over all runs' windows),
    and its ADE and FDE non-inferior to Large's over runs (each run's mean over the prompts, every episode cut to
    the steps all runs have; margin a tenth of Large's)."""
    runs = {(n, i): recs for n in ("HMG", "MoCapAct-Large") for i, recs in enumerate(per_seed(records, n, "val"))}
    aligned = metrics.aligned_displacement(runs)
    compared, parts = {}, []
    for j, name in enumerate(("ADE", "FDE")):
        per_run = {
            n: [[np.nanmean(a[:, j])] for (m, _), a in aligned.items() if m == n] for n in ("HMG", "MoCapAct-Large")
        }
        by_prompt = {n: np.nanmean([a[:, j] for (m, _), a in aligned.items() if m == n], axis=0) for n in per_run}
        large = np.nanmean(inference.run_means(per_run["MoCapAct-Large"]))
        c = inference.compare_runs(
            per_run["HMG"],
            per_run["MoCapAct-Large"],
            inference.MARGIN * large,
            by_prompt["HMG"] - by_prompt["MoCapAct-Large"],
        )
        compared[name] = c
        parts.append(
            f"{name} {c.mean_a:.3g} vs {c.mean_b:.3g} (A − B {c.difference:+.3g} [{c.low:.3g}, {c.high:.3g}] over "
            f"{c.runs_a} vs {c.runs_b} runs, margin {c.margin:.3g}, paired prompts p = {c.p_paired:.2g})"
        )
    fid, large_fid = scores.loc["HMG", "FID"], scores.loc["MoCapAct-Large", "FID"]
    ade = compared["ADE"]
    testable = ade.testable and np.isfinite(fid)
    claims.add(
        "scores_at_least_large",
        "scores",
        "val",
        f"FID {fid:.3g} {scores.loc['HMG', 'FID 95% CI']} vs {large_fid:.3g} "
        f"{scores.loc['MoCapAct-Large', 'FID 95% CI']} (one number per model; its interval over episodes); "
        + "; ".join(parts),
        fid,
        large_fid,
        max((c.p for c in compared.values()), key=lambda p: np.nan_to_num(p, nan=2.0)),
        bool(fid <= large_fid and all(c.non_inferior(higher_is_better=False) for c in compared.values()))
        if testable
        else None,
        contradicted=any(c.inferior(higher_is_better=False) for c in compared.values()),
        test=NON_INFERIORITY + " (ADE, FDE); FID by its value",
        runs=(ade.runs_a, ade.runs_b),
        margin=ade.margin,
        detectable=ade.detectable,
        interval=(ade.low, ade.high),
        p_paired=ade.p_paired,
        reason="" if testable else "too few runs for the run-level test, or no FID",
        unshown="not shown",
    )


# The share of Large's lead that a model recovers: the headline of data efficiency.
RECOVERERS = ("HMG", "HMG-half", "HMG-quarter", RIVAL)


def recovered_shares(claims: Claims, records: dict) -> None:
    """`recovered_share` rows: (model − MoCapAct-Small) / (MoCapAct-Large − MoCapAct-Small) of run means on the
    paper's protocol (validation), with a run-level interval; a measurement, untestable where the premise does
    not hold (claims.gate)."""
    small, large = (seed_groups(records, n, "val") for n in ("MoCapAct-Small", "MoCapAct-Large"))
    if not small or not large:
        return
    lows, highs = inference.run_means(small), inference.run_means(large)
    for name in RECOVERERS:
        groups = seed_groups(records, name, "val")
        if not groups:
            continue
        runs = inference.run_means(groups)
        share, low, high = inference.recovered_share(runs, lows, highs)
        claims.add(
            "recovered_share",
            "paper",
            f"val ({name})",
            f"{name} {runs.mean():.3g} s, MoCapAct-Small {lows.mean():.3g} s, MoCapAct-Large {highs.mean():.3g} s "
            f"({len(runs)}, {len(lows)} and {len(highs)} runs): {share:.0%} [{low:.0%}, {high:.0%}] of Large's lead",
            share,
            1.0,
            np.nan,
            False,
            test="runs: bootstrap of the share, each model's runs resampled",
            runs=(len(runs), len(highs)),
            interval=(low, high),
            unshown="measured",
            difference=np.nan,
        )
        # Gated on the premise of the paper's protocol (validation) and on the model's and Small's training.
        claims.rows[-1] |= {"premise_at": ("paper", "val"), "sides": (name, "MoCapAct-Small") if name != RIVAL else ()}


def recovered_share_outputs(study: Study, claims: pd.DataFrame) -> None:
    """`recovered_share.{md,csv,tex,png,pdf}`: the rows of `recovered_share`, and a figure of the shares with
    their intervals between Small (0) and Large (1)."""
    rows = claims[claims["claim"] == "recovered_share"] if len(claims) else claims
    if not len(rows):
        return
    table = pd.DataFrame(
        {
            "model": [s[len("val (") : -1] for s in rows["split"]],
            "runs": rows["runs a"],
            "share of Large's lead": rows["a"],
            "low": rows["low"],
            "high": rows["high"],
            "verdict": rows["verdict"],
            "reason": rows["reason"],
        }
    )
    save_table(
        table,
        study.figures,
        "recovered_share",
        f"The share of MoCapAct-Large's lead over MoCapAct-Small that each model recovers, scale `{study.scale}`: "
        "(model − Small) / (Large − Small) of the runs' mean episodes on the paper's protocol (validation); 95 % "
        "interval resampling each model's runs. Untestable where Large's lead is not significant over runs.",
    )
    save_figure(_share_figure(table), study.figures, "recovered_share")


def _share_figure(table: pd.DataFrame):
    """Each model's share with its interval; an interval unbounded on one side (Large's lead not certain in the
    resamples) is drawn dotted to the edge of the plot."""
    import matplotlib.pyplot as plt  # noqa: PLC0415 (matplotlib only where a figure is made)

    fig, ax = plt.subplots(figsize=(5.5, 0.8 + 0.55 * len(table)))
    y = np.arange(len(table))[::-1]
    share, low, high = (table[c].to_numpy(dtype=float) for c in ("share of Large's lead", "low", "high"))
    seen = np.concatenate([share, low, high, [0.0, 1.0]])
    seen = seen[np.isfinite(seen)]
    edge = (seen.min() - 0.25 * np.ptp(seen), seen.max() + 0.25 * np.ptp(seen))
    for yi, s, lo, hi in zip(y, share, low, high):
        bounded = np.isfinite(lo) and np.isfinite(hi)
        if not (np.isnan(lo) or np.isnan(hi)):
            ax.hlines(yi, max(lo, edge[0]), min(hi, edge[1]), color="C0", ls="-" if bounded else ":")
        ax.plot(s, yi, "o", color="C0")
    for v, label, side in ((0, "Small ", "right"), (1, " Large", "left")):  # apart however wide the axis
        ax.axvline(v, color="grey", ls="--", lw=1)
        ax.annotate(label, (v, 1.0), xycoords=("data", "axes fraction"), ha=side, va="bottom", fontsize=8)
    ax.set_xlim(edge)
    ax.set_yticks(y, [f"{m} ({v})" for m, v in zip(table["model"], table["verdict"])])
    ax.set_xlabel("share of MoCapAct-Large's lead over MoCapAct-Small\n(95 % interval over runs)")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return fig
