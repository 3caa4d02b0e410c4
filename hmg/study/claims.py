"""The claims and their table (`Claims`: one row per claim, protocol and split, with the evidence, a run-level
test and interval, the smallest difference the design detects and the paired-prompts reading); the gate on the
premise. The claims themselves are measured in hmg.study.verdicts, their inference in hmg.evaluate.inference."""

from __future__ import annotations

import numpy as np
import pandas as pd

from hmg.evaluate import inference
from hmg.study.evaluation import seed_groups

# A data-efficiency claim compares models trained to their best: every seed of each side stopped by patience.
GATED_ON_CONVERGENCE = {
    "data_efficiency": ("HMG", "MoCapAct-Small"),
    "fractions_between": ("HMG-quarter", "HMG-half", "MoCapAct-Small"),
    "recovered_share": ("HMG", "MoCapAct-Small"),  # each row names its model (row["sides"])
}


# The claims: id -> statement (the paper's first, then ours).
CLAIMS = {
    "premise": "MoCapAct-Large outlasts MoCapAct-Small: ten times the data helps a model trained from scratch",
    "data_efficiency": "HMG outlasts MoCapAct-Small: pretraining on observations makes the action data go further",
    "as_long_as_large": "HMG controls about as long as MoCapAct-Large (shorter by less than the margin)",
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
    "loop (shorter by less than the margin), from scratch and for HMG",
    "pseudo_labels_vs_pretraining": "Ours: on the same data (Small's actions, Large's observations), cloning on Large "
    "labelled by an inverse-dynamics model trained on Small (IDM-Large) outlasts pretraining and fine-tuning (HMG)",
    "pseudo_labels_vs_large": "Ours: IDM-Large controls about as long as MoCapAct-Large (shorter by less than the "
    "margin): the pseudo-labels recover the true labels' value",
    "recovered_share": "Ours: the share of MoCapAct-Large's lead over MoCapAct-Small that a model recovers, "
    "(model − Small) / (Large − Small) (a measurement: the headline of data efficiency)",
}
# Claims about data efficiency only mean something where more data helps from scratch on the same measure (the
# episode-length protocols, where the premise is measured; the continuation has no premise).
GATED_ON_PREMISE = (
    "data_efficiency",
    "fractions_between",
    "pseudo_labels_vs_pretraining",
    "pseudo_labels_vs_large",
    "recovered_share",
)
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


# The columns of claims.csv: the verdict's evidence in numbers (docs/protocols.md, "Inference").
COLUMNS = (
    "claim",
    "protocol",
    "split",
    "a",
    "b",
    "difference",
    "low",
    "high",
    "p",
    "test",
    "runs a",
    "runs b",
    "margin",
    "detectable",
    "p (paired prompts)",
    "verdict",
    "reason",
)
RUN_TEST = "runs: permutation of run labels"
NON_INFERIORITY = "runs: non-inferiority, the permutation interval"
VERDICT_WORDS = ("supported", "not supported", "not shown", "contradicted", "untestable", "measured")


def prompt_means(records: dict, name: str, conditions, value) -> dict:
    """A model's mean `value` on each prompt (condition, behaviour, episode), over its runs."""
    conditions = [conditions] if isinstance(conditions, str) else conditions
    by_prompt: dict = {}
    for (n, _, c), recs in records.items():
        if n == name and c in conditions and recs:
            for r, v in zip(recs, np.asarray(value(recs), dtype=np.float64)):
                by_prompt.setdefault((c, r["clip"], r["episode"]), []).append(v)
    return {k: np.nanmean(v) if np.isfinite(v).any() else np.nan for k, v in by_prompt.items()}


def paired_differences(records: dict, a: str, b: str, conditions, value) -> np.ndarray | None:
    """Per prompt both models saw, A's mean minus B's (None where they share no prompt)."""
    ma, mb = (prompt_means(records, n, conditions, value) for n in (a, b))
    common = sorted(set(ma) & set(mb), key=str)
    return np.array([ma[k] - mb[k] for k in common]) if common else None


class Claims:
    """The verdict table: one row per (claim, protocol, split) with the evidence, a run-level test and its
    interval, the smallest difference the design detects, and the paired-prompts reading."""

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
        """kind: `better` (A beats B: A ahead and the run-level p < 0.05) or `as good` (non-inferiority: the
        run-level interval of A − B inside inference.MARGIN of B's mean on A's worse side)."""
        ga, gb = (seed_groups(self.records, n, condition, value) for n in (a, b))
        if not ga or not gb:
            return
        higher = a_better == "higher"
        margin = inference.MARGIN * abs(np.nanmean(inference.run_means(gb))) if kind == "as good" else np.nan
        c = inference.compare_runs(ga, gb, margin, paired_differences(self.records, a, b, condition, value))
        (la, ha), (lb, hb) = inference.seed_bootstrap_ci(ga), inference.seed_bootstrap_ci(gb)
        episodes = sum(map(len, ga)), sum(map(len, gb))
        evidence = (
            f"{a} {c.mean_a:.3g} [{la:.3g}, {ha:.3g}] vs {b} {c.mean_b:.3g} [{lb:.3g}, {hb:.3g}] {unit} "
            f"({c.runs_a} vs {c.runs_b} runs, {episodes[0]} vs {episodes[1]} episodes); A − B {c.difference:+.3g} "
            f"[{c.low:.3g}, {c.high:.3g}] over runs; detects {c.detectable:.3g} {unit} with 80 % power"
        )
        ahead = c.difference > 0 if higher else c.difference < 0
        reason = ""
        if not c.testable:
            supported, contradicted = None, False
            reason = (
                f"too few runs: {c.runs_a} vs {c.runs_b} can reach p = {inference.smallest_p(c.runs_a, c.runs_b):.2g} "
                "at best"
            )
        elif kind == "better":
            supported, contradicted = bool(ahead and c.p < 0.05), bool(c.difference != 0 and not ahead and c.p < 0.05)
        else:
            supported, contradicted = c.non_inferior(higher), c.inferior(higher)
            evidence += f"; margin {c.margin:.3g} {unit} (a tenth of {b}'s mean)"
        self.add(
            claim,
            protocol,
            split,
            evidence,
            c.mean_a,
            c.mean_b,
            c.p,
            supported,
            contradicted,
            test=RUN_TEST if kind == "better" else NON_INFERIORITY,
            runs=(c.runs_a, c.runs_b),
            margin=c.margin,
            detectable=c.detectable,
            interval=(c.low, c.high),
            p_paired=c.p_paired,
            reason=reason,
            unshown="not shown" if kind == "as good" else "not supported",
        )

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
        test: str = "",
        runs: tuple[int, int] = (0, 0),
        margin: float = np.nan,
        detectable: float = np.nan,
        interval: tuple[float, float] = (np.nan, np.nan),
        p_paired: float = np.nan,
        reason: str = "",
        unshown: str = "not supported",
        difference: float | None = None,
    ) -> None:
        """One row. `supported`: True, False or None (untestable, for `reason`); `unshown` is the verdict of a
        claim neither supported nor contradicted ("not shown" for non-inferiority, "measured" for a measurement);
        `difference`: A − B unless given (nan where the two values are not two sides)."""
        verdict = (
            "untestable"
            if supported is None
            else "supported"
            if supported
            else "contradicted"
            if contradicted
            else unshown
        )
        if reason:
            evidence += f"; untestable: {reason}"
        self.rows.append(
            {
                "claim": claim,
                "protocol": protocol,
                "split": split,
                "a": float(a),
                "b": float(b),
                "difference": float(a) - float(b) if difference is None else float(difference),
                "low": float(interval[0]),
                "high": float(interval[1]),
                "p": float(p),
                "test": test,
                "runs a": int(runs[0]),
                "runs b": int(runs[1]),
                "margin": float(margin),
                "detectable": float(detectable),
                "p (paired prompts)": float(p_paired),
                "verdict": verdict,
                "reason": reason,
                "evidence": evidence,
            }
        )

    def untestable(self, row: dict, reason: str) -> None:
        """Mark a row untestable for `reason`, keeping what it would say otherwise."""
        row["evidence"] += f"; untestable: {reason} ({row['verdict']} otherwise)"
        row["reason"] = "; ".join(filter(None, (row["reason"], reason)))
        row["verdict"] = "untestable"

    def gate(self) -> None:
        """A data-efficiency verdict is untestable where the premise does not hold on its protocol and split (an
        episode-length protocol)."""
        premise = {(r["protocol"], r["split"]): r["verdict"] for r in self.rows if r["claim"] == "premise"}
        for r in self.rows:
            held = premise.get(r.get("premise_at", (r["protocol"], r["split"])))
            if r["claim"] in GATED_ON_PREMISE and r["protocol"] in EPISODE_PROTOCOLS and held != "supported":
                if r["verdict"] != "untestable":
                    self.untestable(r, f"the premise is {held or 'not measured'} here")

    def table(self) -> pd.DataFrame:
        """The rows grouped by claim in CLAIMS' order, with their statements."""
        order = list(CLAIMS)
        return pd.DataFrame(sorted(self.rows, key=lambda r: order.index(r["claim"])))
