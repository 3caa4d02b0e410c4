"""The verdicts: the claims and their table (`Claims`: one row per claim, protocol and split, with the
evidence and a permutation p-value), gated on the premise and on training (whether each side of a
comparison was trained to its best, stopped by patience); the quicker claim from the closed-loop curves,
Small's 5-s limit by its median, and the trend of the from-scratch curve over its sizes."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from scipy import stats

from hmg.evaluate import metrics
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.study import curves
from hmg.study.evaluation import seed_groups
from hmg.study.scaling import transitions
from hmg.study.study import Study

# A data-efficiency claim compares models trained to their best: every seed of each side stopped by patience.
GATED_ON_CONVERGENCE = {
    "data_efficiency": ("HMG", "MoCapAct-Small"),
    "fractions_between": ("HMG-quarter", "HMG-half", "MoCapAct-Small"),
}


# The claims: id -> statement (the paper's first, then ours).
CLAIMS = {
    "premise": "MoCapAct-Large outlasts MoCapAct-Small: ten times the data helps a model trained from scratch",
    "data_efficiency": "HMG outlasts MoCapAct-Small: pretraining on observations makes the action data go further",
    "as_long_as_large": "HMG controls about as long as MoCapAct-Large (not significantly shorter)",
    "fractions_between": "HMG on ¼ and ½ of Small lies between MoCapAct-Small and MoCapAct-Large",
    "small_fails_beyond_5s": "MoCapAct-Small cannot generate beyond about 5 s (its median episode is shorter)",
    "quicker": "HMG reaches MoCapAct-Small's best mean episode length in fewer optimiser steps than Small",
    "scores_at_least_large": "HMG's FID, ADE and FDE are at least as good as MoCapAct-Large's",
    "div_vs_real": "HMG's DIV deviates from Real's (paper: 8.22 vs 7.53)",
    "context_matters": "The GPT's context matters: MoCapAct-Large continues the prompt better than the memoryless GPT",
    "context_robust": "Ours: the GPT's context makes MoCapAct-Large more robust than the memoryless GPT",
    "pretraining_continuation": "Ours: pretraining helps the continuation (HMG closer to the reference than Small)",
    "small_robust_to_noise": "Ours: MoCapAct-Small is more robust to execution noise than MoCapAct-Large",
    "more_data_helps_scratch": "Ours: from scratch, the larger the training set the longer the episodes (rank trend)",
    "context_helps": "Ours: the GPT with 32 observations of context outlasts the same GPT with one, on the same data",
    "copycat": "Ours: the memoryless GPT's lead closes when the past-action channel is removed or the history is "
    "dropped out in training",
    "partial_observability": "Ours: the reduced observation set (study.reduced_observations) costs nothing in closed "
    "loop (not significantly shorter), from scratch and for HMG",
    "pseudo_labels_vs_pretraining": "Ours: on the same data (Small's actions, Large's observations), cloning on Large "
    "labelled by an inverse-dynamics model trained on Small (IDM-Large) outlasts pretraining and fine-tuning (HMG)",
    "pseudo_labels_vs_large": "Ours: IDM-Large controls about as long as MoCapAct-Large (not significantly shorter): "
    "the pseudo-labels recover the true labels' value",
}
# Claims about data efficiency only mean something where more data helps from scratch on the same measure (the
# episode-length protocols, where the premise is measured; the continuation has no premise).
GATED_ON_PREMISE = ("data_efficiency", "fractions_between", "pseudo_labels_vs_pretraining", "pseudo_labels_vs_large")
EPISODE_PROTOCOLS = ("paper", "push", "noise")
PROTOCOLS = {
    "paper": "the paper's protocol",
    "push": "stress: pushes",
    "noise": "stress: long horizon, execution noise",
    "continuation": "continuation after the prompt",
    "scores": "motion prediction scores",
    "curves (fine-tuning)": "closed-loop curves, fine-tuning steps",
    "curves (with pretraining)": "closed-loop curves, pretraining steps added",
    "context gap": "the paper's protocol: the memoryless GPT's lead over context 32",
}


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


class Claims:
    """The verdict table: one row per (claim, protocol, split) with the evidence and a permutation p-value."""

    def __init__(self, records: dict):
        self.records, self.rows = records, []

    def compare(
        self,
        claim: str,
        protocol: str,
        split: str,
        a: str,
        b: str,
        condition,
        value,
        unit: str,
        a_better: str = "higher",
        kind: str = "better",
    ) -> None:
        """kind: `better` (A beats B: A better and p < 0.05) or `as good` (A not significantly worse)."""
        ga, gb = (seed_groups(self.records, n, condition, value) for n in (a, b))
        if not ga or not gb:
            return
        va, vb = np.concatenate(ga), np.concatenate(gb)
        ma, mb = np.nanmean(va), np.nanmean(vb)
        (la, ha), (lb, hb) = metrics.seed_bootstrap_ci(ga), metrics.seed_bootstrap_ci(gb)
        p = metrics.permutation_p(va, vb)
        a_ahead = ma > mb if a_better == "higher" else ma < mb
        ok = (a_ahead and p < 0.05) if kind == "better" else (a_ahead or p >= 0.05)
        evidence = (
            f"{a} {ma:.3g} [{la:.3g}, {ha:.3g}] vs {b} {mb:.3g} [{lb:.3g}, {hb:.3g}] {unit} "
            f"({len(ga)} vs {len(gb)} seeds, {len(va)} vs {len(vb)} episodes)"
        )
        contradicted = ma != mb and not a_ahead and p < 0.05
        self.add(claim, protocol, split, evidence, ma, mb, p, ok, contradicted)

    def add(
        self,
        claim: str,
        protocol: str,
        split: str,
        evidence: str,
        a: float,
        b: float,
        p: float,
        supported: bool | None,
        contradicted: bool = False,
    ) -> None:
        verdict = (
            "untestable"
            if supported is None
            else "supported"
            if supported
            else "contradicted"
            if contradicted
            else "not supported"
        )
        self.rows.append(
            {
                "claim": claim,
                "protocol": protocol,
                "split": split,
                "a": float(a),
                "b": float(b),
                "p": float(p),
                "verdict": verdict,
                "evidence": evidence,
            }
        )

    def gate(self) -> None:
        """A data-efficiency verdict is untestable where the premise does not hold on its protocol and split (an
        episode-length protocol)."""
        premise = {(r["protocol"], r["split"]): r["verdict"] for r in self.rows if r["claim"] == "premise"}
        for r in self.rows:
            held = premise.get((r["protocol"], r["split"]))
            if r["claim"] in GATED_ON_PREMISE and r["protocol"] in EPISODE_PROTOCOLS and held != "supported":
                r["evidence"] += (
                    f"; untestable: the premise is {held or 'not measured'} here ({r['verdict']} otherwise)"
                )
                r["verdict"] = "untestable"

    def table(self) -> pd.DataFrame:
        """The rows grouped by claim in CLAIMS' order, with their statements."""
        order = list(CLAIMS)
        return pd.DataFrame(sorted(self.rows, key=lambda r: order.index(r["claim"])))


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
            sides = GATED_ON_CONVERGENCE[row["claim"]]
            short = [n for n in sides if n in study.models and _not_converged(study, n, seeds)]
            if short:
                row["evidence"] += (
                    "; untestable: not trained to its best ("
                    + "; ".join(convergence(study, n, seeds) for n in short)
                    + f") ({row['verdict']} otherwise)"
                )
                row["verdict"] = "untestable"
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
    low, high = metrics.seed_bootstrap_ci(groups, statistic=np.median)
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
