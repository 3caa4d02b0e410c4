"""REPORT.md: each of the paper's tables beside ours, and one verdict per claim and protocol with
intervals (seeds, then episodes) and a permutation p-value."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

from hmg.config import LOCOMOTION_FAMILIES
from hmg.evaluate import metrics
from hmg.io import write_text
from hmg.mocapact.layout import CONTEXT, CONTROL_TIMESTEP
from hmg.study.steps import MODELS, Study, interval, per_seed, pooled, stress_tables

# The paper's numbers (hmg-paper.tex): durability on its 63 validation clips, and its Table of scores.
PAPER_DURABILITY = {"HMG": ("9 of 63", 8.630), "MoCapAct-Large": ("5 of 63", 8.082)}
PAPER_SCORES = {
    "Real": (0.0, None, None, 7.530),
    "HMG": (7.741, 6.824, 6.616, 8.222),
    "MoCapAct-Large": (8.415, 6.866, 6.910, 8.151),
}


def _markdown(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False, floatfmt=".3g")


class _Claims:
    """The verdict table: one row per (claim, protocol) with the evidence and a permutation p-value."""

    def __init__(self, records: dict):
        self.records, self.rows = records, []

    def groups(self, name: str, conditions, value) -> list[np.ndarray]:
        """Per training seed, the values of its episodes under one condition or several pooled."""
        conditions = [conditions] if isinstance(conditions, str) else conditions
        by_condition = [per_seed(self.records, name, c) for c in conditions]
        return [
            np.concatenate([np.asarray(value(recs), dtype=np.float64) for recs in seed_records])
            for seed_records in zip(*by_condition)
        ]

    def compare(
        self,
        claim: str,
        protocol: str,
        a: str,
        b: str,
        condition,
        value,
        unit: str,
        a_better: str = "higher",
        kind: str = "better",
    ) -> None:
        """kind: `better` (A beats B: A better and p < 0.05) or `as good` (A not significantly worse)."""
        ga, gb = self.groups(a, condition, value), self.groups(b, condition, value)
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
        self.add(claim, protocol, evidence, f"{p:.2g}", ok, contradicted=ma != mb and not a_ahead and p < 0.05)

    def add(
        self, claim: str, protocol: str, evidence: str, p: str, supported: bool | None, contradicted: bool = False
    ) -> None:
        verdict = (
            "not testable here"
            if supported is None
            else "supported"
            if supported
            else "contradicted"
            if contradicted
            else "not supported"
        )
        self.rows.append(
            {"claim": claim, "protocol": protocol, "our evidence (95 % CI)": evidence, "p": p, "verdict": verdict}
        )

    def table(self) -> pd.DataFrame:
        """The rows grouped by claim, in the order the claims first appear."""
        order = list(dict.fromkeys(r["claim"] for r in self.rows))
        return pd.DataFrame(sorted(self.rows, key=lambda r: order.index(r["claim"])))


@dataclass
class _Inputs:
    """What the report is made of: the study, its records (the paper's protocol keyed by split, the stress
    protocol by condition, as hmg.study.steps keys them) and the validation scores table."""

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
    """Write `REPORT.md` into the study's figures; returns its text. `scores` is the motion-prediction
    table of `steps.prediction_scores_table` (validation)."""
    x = _Inputs(study, records, scores)
    claims = _claims(x)
    lines = [
        *_introduction(x),
        *_paper_protocol(x),
        *_stress_protocol(x),
        *_prediction_scores(x),
        "## The paper's claims, and ours",
        "",
        '*supported*: the direction the paper states and p < 0.05 (for "about as long" and "at least as '
        'good": not significantly worse); *contradicted*: the opposite direction with p < 0.05; *not '
        "supported*: this run does not support the claim at this scale (no significant difference, or a "
        "saturated protocol).",
        "",
        _markdown(claims.table()) if claims.rows else "(no claims could be tested)",
        "",
    ]
    text = "\n".join(lines)
    write_text(study.figures / "REPORT.md", text)
    return text


def _introduction(x: _Inputs) -> list[str]:
    cfg = x.study.config
    calibration = x.read("calibration")
    return [
        f"# Report, scale `{x.study.scale}`",
        "",
        "Generated by the pipeline from its own runs. The paper's values are for the real MoCapAct data (about "
        "520 k rollouts), a 57 M-parameter GPT and 63 validation clips; ours for this scale's own data and model, "
        f"listed below. Training seeds: {list(cfg.seeds)} for HMG, MoCapAct-Large and MoCapAct-Small, "
        f"{list(cfg.ablation_seeds)} for HMG on ¼ and ½ of Small and for the memoryless baseline; one pretraining "
        "run serves every fine-tuning seed. All models see the same prompts (paired episodes). Intervals are "
        "95 % bootstrap intervals that resample training seeds, then episodes; p-values are two-sided "
        "permutation tests over the pooled episodes.",
        "",
        "## Scale",
        "",
        x.read("datasets"),
        x.read("models"),
        "",
        "## Calibration of the recipe (`make calibrate`)",
        "",
        calibration or "The sweep has not been run at this scale (`make calibrate SCALE=…`).",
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


def _stress_protocol(x: _Inputs) -> list[str]:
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


def _claims(x: _Inputs) -> _Claims:
    """The verdicts: the scores' claims, then each protocol's comparisons."""
    records, cfg, cap, present = x.records, x.study.config, x.study.params.cap_seconds, x.present
    claims = _Claims(records)
    length, standing = metrics.seconds, metrics.survived
    pushes = [f"push{p:g}" for p in cfg.pushes]
    if x.scores_compare:
        scores = x.scores.set_index("model")
        by_model = {n: pooled(records, n, "val") for n in ("HMG", "MoCapAct-Large")}
        aligned = metrics.aligned_displacement(by_model)
        p_ade = metrics.permutation_p(aligned["HMG"][:, 0], aligned["MoCapAct-Large"][:, 0])
        p_fde = metrics.permutation_p(aligned["HMG"][:, 1], aligned["MoCapAct-Large"][:, 1])
        better = {k: scores.loc["HMG", k] <= scores.loc["MoCapAct-Large", k] for k in ("FID", "ADE", "FDE")}
        claims.add(
            "HMG's FID, ADE and FDE are at least as good as MoCapAct-Large's",
            "paper's, validation",
            "FID {:.3g} {} vs {:.3g} {}; ADE {:.3g} vs {:.3g}; FDE {:.3g} vs {:.3g}".format(
                scores.loc["HMG", "FID"],
                scores.loc["HMG", "FID 95% CI"],
                scores.loc["MoCapAct-Large", "FID"],
                scores.loc["MoCapAct-Large", "FID 95% CI"],
                *(scores.loc[m, k] for k in ("ADE", "FDE") for m in ("HMG", "MoCapAct-Large")),
            ),
            f"ADE {p_ade:.2g}, FDE {p_fde:.2g}",
            None
            if np.isnan(scores.loc["HMG", "FID"])
            else all(better[k] or p >= 0.05 for k, p in (("ADE", p_ade), ("FDE", p_fde))) and better["FID"],
        )
        div, div_pm = scores.loc["HMG", "DIV"], scores.loc["HMG", "DIV ± (95%)"]
        rdiv, rdiv_pm = scores.loc["Real", "DIV"], scores.loc["Real", "DIV ± (95%)"]
        claims.add(
            "HMG's DIV deviates from Real's (paper: 8.22 vs 7.53)",
            "paper's, validation",
            f"HMG {div:.3g} ± {div_pm:.2g} vs Real {rdiv:.3g} ± {rdiv_pm:.2g}",
            "–",
            abs(div - rdiv) > div_pm + rdiv_pm if np.isfinite(div) and np.isfinite(rdiv) else None,
        )
    for protocol, condition, value, unit in [
        ("paper's, validation", "val", length, "s"),
        ("paper's, training", "train", length, "s"),
        *(
            [(f"stress: pushes of {', '.join(f'{p:g}' for p in cfg.pushes)} N·s", pushes, standing, "standing")]
            if cfg.pushes
            else []
        ),
        *(
            [(f"stress: {cfg.long_seconds:g} s, σ = {cfg.long_noise:g}", "long", length, "s")]
            if cfg.long_seconds
            else []
        ),
    ]:
        claims.compare(
            "HMG is more data-efficient than training from scratch (HMG outlasts MoCapAct-Small)",
            protocol,
            "HMG",
            "MoCapAct-Small",
            condition,
            value,
            unit,
        )
        claims.compare(
            "HMG controls about as long as MoCapAct-Large (not significantly shorter)",
            protocol,
            "HMG",
            "MoCapAct-Large",
            condition,
            value,
            unit,
            kind="as good",
        )
        claims.compare(
            "MoCapAct-Large outlasts MoCapAct-Small (the data-size premise)",
            protocol,
            "MoCapAct-Large",
            "MoCapAct-Small",
            condition,
            value,
            unit,
        )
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
            "HMG on ¼ and ½ of Small lies between MoCapAct-Small and MoCapAct-Large",
            "paper's, validation",
            f"¼ {mean['HMG-quarter']:.2f} s, ½ {mean['HMG-half']:.2f} s; Small {lo:.2f} s, Large {hi:.2f} s",
            f"vs Small: ¼ {p_small['HMG-quarter']:.2g}, ½ {p_small['HMG-half']:.2g}",
            all(lo < mean[n] <= hi for n in ("HMG-quarter", "HMG-half")),
        )
    if "MoCapAct-Small" in present:
        beyond = np.mean(metrics.seconds(pooled(records, "MoCapAct-Small", "val")) > 5.0)
        claims.add(
            "MoCapAct-Small cannot generate beyond about 5 s",
            "paper's, validation",
            f"{beyond:.0%} of its episodes last longer than 5 s (cap {cap:g} s)",
            "–",
            beyond < 0.5 if cap > 5.0 else None,
        )
    steps = round(cfg.continuation_seconds / CONTROL_TIMESTEP)
    error = lambda recs: metrics.continuation_error(recs, steps, {})[:, 0]  # noqa: E731
    claims.compare(
        "The GPT's context matters: it continues the prompted behaviour better than the memoryless baseline",
        f"continuation, first {cfg.continuation_seconds:g} s, validation",
        "MoCapAct-Large",
        "Memoryless-Large",
        "val",
        error,
        "rad",
        a_better="lower",
    )
    if cfg.pushes:
        claims.compare(
            "The GPT's context makes it more robust than the memoryless baseline",
            "stress: pushes",
            "MoCapAct-Large",
            "Memoryless-Large",
            pushes,
            standing,
            "standing",
        )
    claims.compare(
        "Pretraining helps the continuation (HMG closer to the reference than MoCapAct-Small)",
        f"continuation, first {cfg.continuation_seconds:g} s, validation",
        "HMG",
        "MoCapAct-Small",
        "val",
        error,
        "rad",
        a_better="lower",
    )
    return claims
