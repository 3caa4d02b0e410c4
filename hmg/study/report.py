"""REPORT.md: each of the paper's tables beside ours, and one verdict per claim, protocol and split with
intervals (seeds, then episodes) and a permutation p-value."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

from hmg.config import LOCOMOTION_FAMILIES, budget_steps
from hmg.evaluate import metrics
from hmg.io import write_text
from hmg.mocapact.layout import CONTEXT, CONTROL_TIMESTEP
from hmg.paths import ROOT
from hmg.study.evaluation import interval, per_seed, pooled, seed_groups, stress_tables
from hmg.study.study import MODELS, Study

# The paper's numbers (hmg-paper.tex): durability on its 63 validation clips, and its Table of scores.
PAPER_DURABILITY = {"HMG": ("9 of 63", 8.630), "MoCapAct-Large": ("5 of 63", 8.082)}
PAPER_SCORES = {
    "Real": (0.0, None, None, 7.530),
    "HMG": (7.741, 6.824, 6.616, 8.222),
    "MoCapAct-Large": (8.415, 6.866, 6.910, 8.151),
}


def _markdown(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False, floatfmt=".3g")


# The claims: id -> statement (the paper's first, then ours).
CLAIMS = {
    "premise": "MoCapAct-Large outlasts MoCapAct-Small: ten times the data helps a model trained from scratch",
    "data_efficiency": "HMG outlasts MoCapAct-Small: pretraining on observations makes the action data go further",
    "as_long_as_large": "HMG controls about as long as MoCapAct-Large (not significantly shorter)",
    "fractions_between": "HMG on ¼ and ½ of Small lies between MoCapAct-Small and MoCapAct-Large",
    "small_fails_beyond_5s": "MoCapAct-Small cannot generate beyond about 5 s",
    "scores_at_least_large": "HMG's FID, ADE and FDE are at least as good as MoCapAct-Large's",
    "div_vs_real": "HMG's DIV deviates from Real's (paper: 8.22 vs 7.53)",
    "context_matters": "The GPT's context matters: MoCapAct-Large continues the prompt better than the memoryless GPT",
    "context_robust": "Ours: the GPT's context makes MoCapAct-Large more robust than the memoryless GPT",
    "pretraining_continuation": "Ours: pretraining helps the continuation (HMG closer to the reference than Small)",
    "small_robust_to_noise": "Ours: MoCapAct-Small is more robust to execution noise than MoCapAct-Large",
}
# Claims about data efficiency only mean something where more data helps from scratch on the same measure.
GATED_ON_PREMISE = ("data_efficiency", "fractions_between")
PROTOCOLS = {
    "paper": "the paper's protocol",
    "push": "stress: pushes",
    "noise": "stress: long horizon, execution noise",
    "continuation": "continuation after the prompt",
    "scores": "motion prediction scores",
}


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
        """A data-efficiency verdict is untestable where the premise does not hold on its protocol and split."""
        premise = {(r["protocol"], r["split"]): r["verdict"] for r in self.rows if r["claim"] == "premise"}
        for r in self.rows:
            held = premise.get((r["protocol"], r["split"]))
            if r["claim"] in GATED_ON_PREMISE and held != "supported":
                r["evidence"] += (
                    f"; untestable: the premise is {held or 'not measured'} here ({r['verdict']} otherwise)"
                )
                r["verdict"] = "untestable"

    def table(self) -> pd.DataFrame:
        """The rows grouped by claim in CLAIMS' order, with their statements."""
        order = list(CLAIMS)
        return pd.DataFrame(sorted(self.rows, key=lambda r: order.index(r["claim"])))


@dataclass
class _Inputs:
    """What the report is made of: the study, its records (the paper's protocol keyed by split, the stress
    protocol by condition, as hmg.study.evaluation keys them) and the validation scores table."""

    study: Study
    records: dict
    scores: pd.DataFrame | None

    @cached_property
    def present(self) -> list[str]:
        """The models with validation records, in the study's order."""
        return [n for n in MODELS if pooled(self.records, n, "val")]

    def read(self, name: str) -> str:
        """A table the study has written (`<name>.md`), or nothing."""
        path = self.study.figures / f"{name}.md"
        return path.read_text() if path.exists() else ""

    @property
    def scores_compare(self) -> bool:
        return self.scores is not None and {"HMG", "MoCapAct-Large"} <= set(self.scores["model"])


def write_report(study: Study, records: dict, scores: pd.DataFrame | None = None) -> str:
    """Write `REPORT.md` and `claims.csv` into the study's figures; returns the report's text. `scores` is
    the motion-prediction table of `evaluation.prediction_scores_table` (validation)."""
    x = _Inputs(study, records, scores)
    claims = _claims(x).table()
    if len(claims):
        write_text(
            study.figures / "claims.csv",
            claims[["claim", "protocol", "split", "a", "b", "p", "verdict"]].to_csv(index=False),
        )
    lines = [
        *_introduction(x),
        *_premise(x, claims),
        *_scale(x),
        *_paper_protocol(x),
        *_scaling(x),
        *_stress_protocol(x, claims),
        *_prediction_scores(x),
        "## The paper's claims, and ours",
        "",
        '*supported*: the direction the claim states and p < 0.05 (for "about as long" and "at least as good": '
        "not significantly worse); *contradicted*: the opposite direction with p < 0.05; *not supported*: no "
        "significant difference, or a saturated protocol; *untestable*: the comparison cannot tell here (a "
        "data-efficiency claim where the premise does not hold on the same protocol and split). `a` and `b` are "
        "the two sides' values (`claims.csv`).",
        "",
        _claims_markdown(claims) if len(claims) else "(no claims could be tested)",
        "",
    ]
    text = "\n".join(lines)
    write_text(study.figures / "REPORT.md", text)
    return text


def _claims_markdown(claims: pd.DataFrame) -> str:
    shown = claims.assign(
        claim=[f"`{c}`: {CLAIMS[c]}" for c in claims["claim"]],
        protocol=[PROTOCOLS[p] for p in claims["protocol"]],
        p=["–" if np.isnan(p) else f"{p:.2g}" for p in claims["p"]],
    )
    return _markdown(shown[["claim", "protocol", "split", "evidence", "p", "verdict"]])


def _introduction(x: _Inputs) -> list[str]:
    cfg = x.study.config
    return [
        f"# Report, scale `{x.study.scale}`",
        "",
        "Generated by the pipeline from its own runs. The paper's values are for the real MoCapAct data (about "
        "520 k rollouts), a 57 M-parameter GPT and 63 validation clips; ours for this scale's own data and model, "
        f"listed below. Training seeds: {list(cfg.seeds)} for HMG, MoCapAct-Large and MoCapAct-Small, "
        f"{list(cfg.ablation_seeds)} for the other sizes of the scaling curve (HMG on ¼ and ½ of Small among "
        "them) and for the memoryless baseline; one pretraining run serves every fine-tuning seed. All models see "
        "the same prompts (paired episodes). Intervals are 95 % bootstrap intervals that resample training seeds, "
        "then episodes; p-values are two-sided permutation tests over the pooled episodes.",
        "",
        *_release_protocol(x),
    ]


def _release_protocol(x: _Inputs) -> list[str]:
    """On linked MoCapAct data (or its stand-in): what drives the prompt and what an episode ends on."""
    d = x.study.params.data
    if not x.study.linked:
        return []
    ends = sorted({r["ends_on"] for recs in x.records.values() for r in recs if "ends_on" in r})
    prompt = (
        f"MoCapAct's clip experts ({d.experts_dir}) drive each prompt and, without a policy, the Real row"
        if d.experts_dir
        else "No clip experts are given: each prompt replays a start-rollout's recorded actions open-loop from its "
        "first recorded state, and the Real row replays the whole recording (so it lasts at most the recording)"
    )
    reference = (
        f"the mocap file {d.mocap_file} is the termination reference: an episode ends on a non-foot contact with "
        "the floor while the tracking error exceeds 0.3"
        if d.mocap_file
        else "no mocap file is given (data.mocap_file): an episode ends on a non-foot contact with the floor alone"
    )
    source = x.study.paths.dataset("large").resolve().parent
    shown = source.relative_to(ROOT) if source.is_relative_to(ROOT) else source
    return [
        f"Data: MoCapAct's layout from {shown}. {prompt}; {reference} (episodes end on: "
        f"{', '.join(ends) or 'no episodes'}).",
        "",
    ]


def _premise(x: _Inputs, claims: pd.DataFrame) -> list[str]:
    """The report opens with the premise: without it no comparison with MoCapAct-Small speaks to data efficiency."""
    budget = x.study.params.budget
    rule = (
        f"Every model trains under the paper's budget rule: pretraining and each from-scratch run N = {budget} "
        f"optimiser steps, fine-tuning N/5 = {budget_steps(budget, 'finetune')} (the paper: 2 M and 400 K). "
        if budget is not None
        else "This scale sets each regime's steps itself (no train.budget). "
    )
    rows = claims[claims["claim"] == "premise"] if len(claims) else claims
    return [
        "## The premise: does ten times the data help a model trained from scratch?",
        "",
        rule + "Only where MoCapAct-Large outlasts MoCapAct-Small can a comparison of HMG with MoCapAct-Small say "
        "anything about data efficiency; elsewhere those verdicts are *untestable*.",
        "",
        _markdown(rows[["protocol", "split", "evidence", "p", "verdict"]]) if len(rows) else "(not measured)",
        "",
        *([x.read("calibration_budget"), ""] if x.read("calibration_budget") else []),
    ]


def _scale(x: _Inputs) -> list[str]:
    calibration = x.read("calibration")
    return [
        "## Scale",
        "",
        x.read("datasets"),
        x.read("models"),
        "",
        *(["The scaling curve's runs:", "", x.read("models_scaling"), ""] if x.read("models_scaling") else []),
        "## Calibration of the recipe (`make calibrate`)",
        "",
        calibration or "The sweep has not been run at this scale (`make calibrate SCALE=…`).",
        "",
    ]


def _scaling(x: _Inputs) -> list[str]:
    """The data-scaling curve and the data worth of pretraining (written by the dataset-size notebook)."""
    scaling, worth = x.read("scaling"), x.read("data_worth")
    if not scaling:
        return []
    return [
        "## Data scaling and the data worth of pretraining",
        "",
        "![scaling](scaling.png)",
        "",
        scaling,
        "",
        "How much from-scratch data is pretraining worth? For each fine-tuned model, the from-scratch training set "
        "that lasts as long on the paper's protocol, as a multiple of the set it was fine-tuned on. The paper's "
        "question, whether pretraining on observations stands in for action data, is answered by a multiplier "
        "above 1.",
        "",
        worth,
        "",
    ]


def _paper_protocol(x: _Inputs) -> list[str]:
    """Episode lengths per split, and the paper's durability table beside ours."""
    cfg, cap, present = x.study.config, x.study.params.cap_seconds, x.present
    lines = [
        "## The paper's protocol: episode length",
        "",
        f"Motion completion from a random start frame: {CONTEXT} expert prompt steps, then the policy, until it "
        f"falls or {cap:g} s (prompt included). {cfg.train_prompts} prompt(s) per training behaviour and "
        f"{cfg.val_prompts} per validation behaviour, per training seed.",
        "",
    ]
    for split in ("train", "val"):
        rows = []
        for n in ["expert", *present]:
            groups = [metrics.seconds(recs) for recs in per_seed(x.records, n, split)]
            if not groups:
                continue
            mean, lo, hi = interval(groups)
            capped = np.mean(np.concatenate(groups) >= cap - 1e-9)
            rows.append(
                {
                    "model": n,
                    "seeds": len(groups),
                    "episodes": sum(map(len, groups)),
                    "mean (s)": mean,
                    "95 % CI": f"[{lo:.2f}, {hi:.2f}]",
                    "reached the cap": f"{capped:.0%}",
                }
            )
        lines += [
            f"**{'Training' if split == 'train' else 'Validation'} behaviours**",
            "",
            _markdown(pd.DataFrame(rows)),
            "",
        ]
    lines += _per_family(x, cap)
    if {"HMG", "MoCapAct-Large"} <= set(present):
        d = metrics.durability(pooled(x.records, "HMG", "val"), pooled(x.records, "MoCapAct-Large", "val"))
        ours = {"HMG": (d["a_longer"], d["a_longer_mean_s"]), "MoCapAct-Large": (d["b_longer"], d["b_longer_mean_s"])}
        lines += [
            "**Motion generation durability (validation)**: behaviours on which one model's mean episode "
            "outlasts the other's by ≥ 6 s.",
            "",
            "| model | paper | paper: mean difference (s) | ours | ours: mean difference (s) |",
            "|---|---|---|---|---|",
        ]
        for n, (count, diff) in PAPER_DURABILITY.items():
            gap = "–" if np.isnan(ours[n][1]) else f"{ours[n][1]:.3f}"
            lines.append(f"| {n} | {count} | {diff:.3f} | {ours[n][0]} of {d['behaviours']} | {gap} |")
        lines.append("")
    return lines


def _per_family(x: _Inputs, cap: float) -> list[str]:
    """Mean validation episode per family and model (all seeds), stepping families marked."""
    columns = {n: pooled(x.records, n, "val") for n in ["expert", *x.present]}
    families = sorted({r["family"] for recs in columns.values() for r in recs if r.get("family")})
    if not families:
        return []
    rows = []
    for family in [*families, "all"]:
        chosen = {n: [r for r in recs if family in ("all", r["family"])] for n, recs in columns.items()}
        stepping = "yes" if family in LOCOMOTION_FAMILIES else ""
        row = {"family": family, "stepping": stepping, "expert episodes": len(chosen["expert"])}
        for n, recs in chosen.items():
            row[n] = float(metrics.seconds(recs).mean()) if recs else np.nan
        rows.append(row)
    return [
        f"**Per family (validation)**: mean episode (s, of {cap:g}) over all seeds; the expert's episodes per "
        "family beside it (the learned models see the same prompts, once per training seed).",
        "",
        _markdown(pd.DataFrame(rows)),
        "",
    ]


def _stress_protocol(x: _Inputs, claims: pd.DataFrame) -> list[str]:
    stress = stress_tables(x.study, x.records, x.present)
    if not stress:
        return []
    lines = [
        "## The stress protocol (ours; the paper has none)",
        "",
        "Every behaviour (training and validation), the same prompts, then a perturbation after the prompt. "
        "The expert is the reference curve (`stress_push.png`, `stress_long.png`).",
        "",
    ]
    if "push" in stress:
        wide = stress["push"].pivot_table(index="model", columns="impulse (N·s)", values="survival", sort=False)
        wide.columns = [f"{c:g} N·s" for c in wide.columns]
        lines += [
            f"**Share standing {x.study.config.push_seconds:g} s after a push on the pelvis**",
            "",
            _markdown(wide.reset_index()),
            "",
        ]
    if "long" in stress:
        lines += [x.read("stress_long"), ""]
    lines += _noise_reversal(x, claims)
    return lines


def _noise_reversal(x: _Inputs, claims: pd.DataFrame) -> list[str]:
    """Is MoCapAct-Small more robust to execution noise than MoCapAct-Large, and do the feedback gains say why?"""
    rows = claims[claims["claim"] == "small_robust_to_noise"] if len(claims) else claims
    gains = x.read("feedback_gains")
    if not len(rows):
        return []
    row = rows.iloc[0]
    held = row["verdict"] == "supported"
    lines = [
        "**Is Small more robust to execution noise than Large?** "
        + (
            f"Yes at this budget ({row['evidence']}, p = {row['p']:.2g})."
            if held
            else f"Not at this budget ({row['evidence']}, p = {row['p']:.2g}: {row['verdict']})."
        ),
        "",
    ]
    if gains:
        table = pd.read_csv(x.study.figures / "feedback_gains.csv").set_index("model")
        if {"MoCapAct-Small", "MoCapAct-Large"} <= set(table.index):
            small, large = (table.loc[n, "gain (all)"] for n in ("MoCapAct-Small", "MoCapAct-Large"))
            lines += [
                f"The policies' feedback gains (below): MoCapAct-Small {small:.3g}, MoCapAct-Large {large:.3g}. "
                + (
                    "Small answers its observation more weakly, so it amplifies the noise less: a policy that reacts "
                    "less falls less under random kicks, though it continues the prompt worse."
                    if held and small < large
                    else "The gains do not explain a difference in robustness here."
                    if held
                    else "The gains are given for reference."
                ),
                "",
                gains,
                "",
            ]
    return lines


def _prediction_scores(x: _Inputs) -> list[str]:
    """The paper's score table beside ours, and the continuation table."""
    lines = []
    if x.scores_compare:
        scores = x.scores.set_index("model")
        compared = [n for n in scores.index if n != "Real"]
        fmt = lambda v: "N/A" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.3g}"  # noqa: E731
        lines += [
            "## Motion prediction scores (validation)",
            "",
            "| model | paper FID | ours FID | paper ADE | ours ADE | paper FDE | ours FDE | paper DIV | ours DIV |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for n in ("Real", *compared):
            pf, pa, pdv, pv = PAPER_SCORES.get(n, (None,) * 4)
            row = scores.loc[n]
            lines.append(
                f"| {n} | {fmt(pf)} | {fmt(row.get('FID', np.nan)) if n != 'Real' else '0'} | {fmt(pa)} | "
                f"{fmt(row['ADE'])} | {fmt(pdv)} | {fmt(row['FDE'])} | {fmt(pv)} | {fmt(row['DIV'])} |"
            )
        lines += [
            "",
            "Our ADE/FDE are in radians over 56 joint angles and our FID is on our own pretrained GPT's "
            "features; the paper states neither its units nor its feature network, so only orderings compare. "
            f"Intervals: `prediction_scores_val.md`. {metrics.CONVENTIONS}",
            "",
        ]
    if "Memoryless-Large" in x.present or "MoCapAct-Large" in x.present:
        lines += [
            "## Continuation: does the policy go on with the prompted behaviour?",
            "",
            x.read("continuation_val"),
            "",
        ]
    return lines


def _claims(x: _Inputs) -> Claims:
    """The verdicts: each protocol's comparisons, the scores' claims, then the gate on the premise."""
    records, cfg, cap, present = x.records, x.study.config, x.study.params.cap_seconds, x.present
    claims = Claims(records)
    length, standing = metrics.seconds, metrics.survived
    pushes = [f"push{p:g}" for p in cfg.pushes]
    for protocol, split, condition, value, unit in [
        ("paper", "val", "val", length, "s"),
        ("paper", "train", "train", length, "s"),
        *([("push", "all", pushes, standing, "standing")] if cfg.pushes else []),
        *([("noise", "val", "long", length, "s")] if cfg.long_seconds else []),
    ]:
        pairs = [
            ("premise", "MoCapAct-Large", "MoCapAct-Small", "better"),
            ("data_efficiency", "HMG", "MoCapAct-Small", "better"),
            ("as_long_as_large", "HMG", "MoCapAct-Large", "as good"),
            *([("small_robust_to_noise", "MoCapAct-Small", "MoCapAct-Large", "better")] if protocol == "noise" else []),
        ]
        for claim, a, b, kind in pairs:
            claims.compare(claim, protocol, split, a, b, condition, value, unit, kind=kind)
    ablation = ("HMG-quarter", "HMG-half", "MoCapAct-Small", "MoCapAct-Large")
    if set(ablation) <= set(present):
        mean = {n: metrics.seconds(pooled(records, n, "val")).mean() for n in ablation}
        p_small = {
            n: metrics.permutation_p(
                metrics.seconds(pooled(records, n, "val")), metrics.seconds(pooled(records, "MoCapAct-Small", "val"))
            )
            for n in ("HMG-quarter", "HMG-half")
        }
        lo, hi = mean["MoCapAct-Small"], mean["MoCapAct-Large"]
        claims.add(
            "fractions_between",
            "paper",
            "val",
            f"¼ {mean['HMG-quarter']:.2f} s (p = {p_small['HMG-quarter']:.2g} vs Small), ½ {mean['HMG-half']:.2f} s "
            f"(p = {p_small['HMG-half']:.2g}); Small {lo:.2f} s, Large {hi:.2f} s",
            mean["HMG-quarter"],
            mean["HMG-half"],
            max(p_small.values()),
            all(lo < mean[n] <= hi for n in ("HMG-quarter", "HMG-half")),
        )
    if "MoCapAct-Small" in present:
        beyond = np.mean(metrics.seconds(pooled(records, "MoCapAct-Small", "val")) > 5.0)
        claims.add(
            "small_fails_beyond_5s",
            "paper",
            "val",
            f"{beyond:.0%} of its episodes last longer than 5 s (cap {cap:g} s)",
            beyond,
            0.5,
            np.nan,
            beyond < 0.5 if cap > 5.0 else None,
        )
    if x.scores_compare:
        scores = x.scores.set_index("model")
        by_model = {n: pooled(records, n, "val") for n in ("HMG", "MoCapAct-Large")}
        aligned = metrics.aligned_displacement(by_model)
        p_ade = metrics.permutation_p(aligned["HMG"][:, 0], aligned["MoCapAct-Large"][:, 0])
        p_fde = metrics.permutation_p(aligned["HMG"][:, 1], aligned["MoCapAct-Large"][:, 1])
        better = {k: scores.loc["HMG", k] <= scores.loc["MoCapAct-Large", k] for k in ("FID", "ADE", "FDE")}
        claims.add(
            "scores_at_least_large",
            "scores",
            "val",
            "FID {:.3g} {} vs {:.3g} {}; ADE {:.3g} vs {:.3g} (p = {:.2g}); FDE {:.3g} vs {:.3g} (p = {:.2g})".format(
                scores.loc["HMG", "FID"],
                scores.loc["HMG", "FID 95% CI"],
                scores.loc["MoCapAct-Large", "FID"],
                scores.loc["MoCapAct-Large", "FID 95% CI"],
                scores.loc["HMG", "ADE"],
                scores.loc["MoCapAct-Large", "ADE"],
                p_ade,
                scores.loc["HMG", "FDE"],
                scores.loc["MoCapAct-Large", "FDE"],
                p_fde,
            ),
            scores.loc["HMG", "FID"],
            scores.loc["MoCapAct-Large", "FID"],
            max(p_ade, p_fde),
            None
            if np.isnan(scores.loc["HMG", "FID"])
            else all(better[k] or p >= 0.05 for k, p in (("ADE", p_ade), ("FDE", p_fde))) and better["FID"],
        )
        div, div_pm = scores.loc["HMG", "DIV"], scores.loc["HMG", "DIV ± (95%)"]
        rdiv, rdiv_pm = scores.loc["Real", "DIV"], scores.loc["Real", "DIV ± (95%)"]
        claims.add(
            "div_vs_real",
            "scores",
            "val",
            f"HMG {div:.3g} ± {div_pm:.2g} vs Real {rdiv:.3g} ± {rdiv_pm:.2g}",
            div,
            rdiv,
            np.nan,
            abs(div - rdiv) > div_pm + rdiv_pm if np.isfinite(div) and np.isfinite(rdiv) else None,
        )
    steps = round(cfg.continuation_seconds / CONTROL_TIMESTEP)
    error = lambda recs: metrics.continuation_error(recs, steps, {})[:, 0]  # noqa: E731
    for claim, a, b in (
        ("context_matters", "MoCapAct-Large", "Memoryless-Large"),
        ("pretraining_continuation", "HMG", "MoCapAct-Small"),
    ):
        claims.compare(claim, "continuation", "val", a, b, "val", error, "rad", a_better="lower")
    if cfg.pushes:
        claims.compare(
            "context_robust", "push", "all", "MoCapAct-Large", "Memoryless-Large", pushes, standing, "standing"
        )
    claims.gate()
    return claims
