"""REPORT.md: each of the paper's tables beside ours, and one verdict per claim, protocol and split with
intervals (runs, then episodes) and a run-level test (hmg.evaluate.inference)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

from hmg.config import EXTRA_ANALYSES, LOCOMOTION_FAMILIES
from hmg.evaluate import metrics
from hmg.io import write_text
from hmg.mocapact.layout import CONTEXT
from hmg.paths import ROOT
from hmg.study import history, pseudo, verdicts
from hmg.study.claims import CLAIMS, COLUMNS, PROTOCOLS, Claims
from hmg.study.evaluation import interval, per_seed, pooled, stress_tables
from hmg.study.study import MODELS, Study
from hmg.study.training import training_rule
from hmg.study.verdicts import convergence

# The paper's numbers (hmg-paper.tex): durability on its 63 validation clips, and its Table of scores.
PAPER_DURABILITY = {"HMG": ("9 of 63", 8.630), "MoCapAct-Large": ("5 of 63", 8.082)}
PAPER_SCORES = {
    "Real": (0.0, None, None, 7.530),
    "HMG": (7.741, 6.824, 6.616, 8.222),
    "MoCapAct-Large": (8.415, 6.866, 6.910, 8.151),
}


def _markdown(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False, floatfmt=".3g")


@dataclass
class _Inputs:
    """What the report is made of: the study, its records (the paper's protocol keyed by split, the stress
    protocol by condition, as hmg.study.evaluation keys them) and the validation scores table."""

    study: Study
    records: dict
    scores: pd.DataFrame | None
    curves: dict | None = None
    """Closed-loop curve episode lengths keyed (name, seed, step) (hmg.study.curves)."""

    @cached_property
    def present(self) -> list[str]:
        """The models with validation records, in the study's order."""
        return [n for n in MODELS if pooled(self.records, n, "val")]

    def read(self, name: str) -> str:
        """A table the study has written (`<name>.md`), or nothing."""
        path = self.study.figures / f"{name}.md"
        return path.read_text() if path.exists() else ""

    def extras(self, analysis: str, *names: str) -> dict[str, str]:
        """The tables of an analysis beyond the paper's, where this run made it (study.extras)."""
        return {n: self.read(n) for n in names} if self.study.config.includes(analysis) else {}

    @property
    def scores_compare(self) -> bool:
        return self.scores is not None and {"HMG", "MoCapAct-Large"} <= set(self.scores["model"])


def write_report(study: Study, records: dict, scores: pd.DataFrame | None = None, curves: dict | None = None) -> str:
    """Write `REPORT.md` and `claims.csv` into the study's figures; returns the report's text. `scores` is
    the motion-prediction table of `evaluation.prediction_scores_table` (validation), `curves` the
    closed-loop curves' episode lengths (`curves.evaluate_curves`)."""
    x = _Inputs(study, records, scores, curves)
    claims = _claims(x).table()
    if len(claims):
        write_text(study.figures / "claims.csv", claims[list(COLUMNS)].to_csv(index=False))
        verdicts.recovered_share_outputs(study, claims)
    lines = [
        *_introduction(x),
        *_premise(x, claims),
        *_recovered(x, claims),
        *_scale(x),
        *_paper_protocol(x),
        *_scaling(x),
        *_curves(x, claims),
        *_stress_protocol(x, claims),
        *_prediction_scores(x),
        *history.report_section(x.study, claims, x.extras("history", "context", "copycat")),
        *pseudo.report_section(x.study, claims, x.records, x.extras("rival", "idm")),
        *_opt_in(x),
        "## The paper's claims, and ours",
        "",
        "The replicate is the training run: p is the run-level test's (`test`: the permutation of run labels over "
        "the runs' mean episodes, exact where the arrangements are few), `low` and `high` the run-level 95 % interval "
        "of A − B (that test inverted), `detectable` the smallest true difference the design detects with 80 % "
        "power at its run counts and observed between-run spread, `p (paired prompts)` the second reading that "
        'pairs the two models\' episodes on the same prompts (`docs/protocols.md`, "Inference"). '
        '*supported*: the direction the claim states and p < 0.05; for "about as long", "at least as good" and '
        '"costs nothing" (non-inferiority), the interval\'s worse end inside the margin (a tenth of the reference '
        "model's mean), else *not shown*; *contradicted*: the opposite direction with p < 0.05 (for "
        "non-inferiority: the whole interval beyond the margin); *not supported*: no significant difference (then "
        "no true difference above `detectable` is likely to have been missed); *measured*: a measurement with its "
        "interval; *untestable*: the comparison cannot tell here (`reason`: too few runs for the test to reach "
        "p < 0.05 at all, a data-efficiency claim where the premise does not hold on the same protocol and split, "
        "or a side not trained to its best: a run that ran to its step cap). `a` and `b` are the two sides' means "
        "of run means (`claims.csv`).",
        "",
        _claims_markdown(claims) if len(claims) else "(no claims could be tested)",
        "",
    ]
    text = "\n".join(lines)
    write_text(study.figures / "REPORT.md", text)
    return text


def _opt_in(x: _Inputs) -> list[str]:
    """Where study.extras leaves analyses beyond the paper's out: which, and the targets that make them."""
    left_out = [n for n in EXTRA_ANALYSES if not x.study.config.includes(n)]
    if not left_out:
        return []
    return [
        "## Beyond the paper (`make extras`)",
        "",
        f"This run leaves out {len(left_out)} of the {len(EXTRA_ANALYSES)} analyses beyond the paper's (study.extras: "
        f"{list(x.study.config.extras)}). Each, with its claims, has a target that runs the paper's analyses and it "
        "on the same runs; `make extras` runs them all, reusing what those trained and evaluated:",
        "",
        *(f"- `make extras-{n}`: {EXTRA_ANALYSES[n]}" for n in left_out),
        "",
    ]


def _claims_markdown(claims: pd.DataFrame) -> str:
    shown = claims.assign(
        claim=[f"`{c}`: {CLAIMS[c]}" for c in claims["claim"]],
        protocol=[PROTOCOLS[p] for p in claims["protocol"]],
        p=["–" if np.isnan(p) else f"{p:.2g}" for p in claims["p"]],
        runs=[f"{a} vs {b}" if b else (str(a) if a else "") for a, b in zip(claims["runs a"], claims["runs b"])],
    )
    return _markdown(shown[["claim", "protocol", "split", "evidence", "runs", "p", "verdict"]])


def _recovered(x: _Inputs, claims: pd.DataFrame) -> list[str]:
    """The headline of data efficiency: how much of Large's lead over Small each model recovers."""
    table = x.read("recovered_share")
    if not table:
        return []
    return [
        "## How much of the data's gain does pretraining recover?",
        "",
        "![recovered share](recovered_share.png)",
        "",
        table,
        "",
    ]


def _introduction(x: _Inputs) -> list[str]:
    cfg = x.study.config
    return [
        f"# Report, scale `{x.study.scale}`",
        "",
        "Generated by the pipeline from its own runs. The paper's values are for the real MoCapAct data (about "
        "520 k rollouts), a 57 M-parameter GPT and 63 validation clips; ours for this scale's own data and model, "
        f"listed below. Training seeds: {list(cfg.seeds)} for HMG and MoCapAct-Small, "
        f"{list(x.study.seeds_of('MoCapAct-Large'))} for MoCapAct-Large, {list(cfg.ablation_seeds)} for the other "
        "sizes of the scaling curve (HMG on ¼ and ½ of Small among them) and for the memoryless baseline; "
        f"pretraining runs {list(cfg.pretrain_seeds)}, fine-tuning seed s starting from run s mod "
        f"{len(cfg.pretrain_seeds)}. All models see "
        "the same prompts (paired episodes). A model's interval is a 95 % bootstrap interval that resamples its "
        "training runs, then episodes; a comparison's p-value and interval come from a test whose replicate is the "
        "training run (the permutation of run labels over the runs' mean episodes), with the paired-prompts test as "
        "a second reading.",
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
    rule = (training_rule(x.study) or "This scale sets each regime's steps itself (no train.budget).") + " "
    trained = [convergence(x.study, n) for n in MODELS if n in x.present]
    rows = claims[claims["claim"] == "premise"] if len(claims) else claims
    return [
        "## The premise: does ten times the data help a model trained from scratch?",
        "",
        rule + "Only where MoCapAct-Large outlasts MoCapAct-Small can a comparison of HMG with MoCapAct-Small say "
        "anything about data efficiency; elsewhere those verdicts are *untestable*. So are they where a side was "
        "not trained to its best. Trained to their best: " + "; ".join(trained) + ".",
        "",
        _markdown(rows[["protocol", "split", "evidence", "p", "verdict"]]) if len(rows) else "(not measured)",
        "",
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
        *(["The history study's runs:", "", x.read("models_history"), ""] if x.read("models_history") else []),
        "## Calibration of the recipe (`make calibrate`)",
        "",
        calibration or "The sweep has not been run at this scale (`make calibrate SCALE=…`).",
        "",
        *(
            line
            for name in ("calibration_candidates", "calibration_stopping")
            for line in (x.read(name), "")
            if x.read(name)
        ),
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
    pushes = [f"push{p:g}" for p in cfg.pushes]
    for protocol, split, condition, value, unit in verdicts.closed_loop_protocols(x.study):
        pairs = [
            ("premise", "MoCapAct-Large", "MoCapAct-Small", "better"),
            ("data_efficiency", "HMG", "MoCapAct-Small", "better"),
            ("as_long_as_large", "HMG", "MoCapAct-Large", "as good"),
            *([("small_robust_to_noise", "MoCapAct-Small", "MoCapAct-Large", "better")] if protocol == "noise" else []),
        ]
        for claim, a, b, kind in pairs:
            claims.compare(claim, protocol, split, a, b, condition, value, unit, kind=kind)
    verdicts.fractions_between(claims, records, present)
    verdicts.small_beyond_5s(claims, records, cap)
    verdicts.scratch_trend(claims, x.study, records)
    if x.curves:
        verdicts.quicker_claims(claims, x.study, x.curves)
    if x.scores_compare:
        scores = x.scores.set_index("model")
        verdicts.scores_at_least_large(claims, records, scores)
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
            test="draws: 20 seeded draws of DIV's feature pairs per model (the paper's measure)",
        )
    error = verdicts.continuation_error(x.study)
    for claim, a, b in (
        ("context_matters", "MoCapAct-Large", "Memoryless-Large"),
        ("pretraining_continuation", "HMG", "MoCapAct-Small"),
    ):
        claims.compare(claim, "continuation", "val", a, b, "val", error, "rad", a_better="lower")
    if cfg.pushes:
        claims.compare(
            "context_robust", "push", "all", "MoCapAct-Large", "Memoryless-Large", pushes, metrics.survived, "standing"
        )
    history.history_claims(claims, x.study, records)
    pseudo.pseudo_claims(claims, x.study, records)
    verdicts.recovered_shares(claims, records)
    claims.gate()
    verdicts.gate_on_convergence(claims, x.study)
    return claims


def _curves(x: _Inputs, claims: pd.DataFrame) -> list[str]:
    """The closed-loop learning curves, the quicker claim and the paper's rule as a second reading."""
    if not x.curves:
        return []
    rows = claims[claims["claim"] == "quicker"] if len(claims) else claims
    return [
        "## Closed-loop learning curves: does HMG learn to control quicker?",
        "",
        "![closed-loop curves](closed_loop_curves.png)",
        "",
        "The paper's protocol on the validation behaviours at each run's log-spaced snapshots and at its best "
        "checkpoint (`closed_loop_curves.csv`); a run that stopped early keeps its best model from then on.",
        "",
        _markdown(rows[["protocol", "evidence", "p", "verdict"]]) if len(rows) else "(not measured)",
        "",
        verdicts.paper_rule_reading(x.study, x.curves),
        "",
    ]
