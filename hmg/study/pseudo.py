"""The rival answer to the paper's question: label Large's observations with an inverse-dynamics model (IDM)
trained on Small's actions, then clone on the labelled Large (`IDM-Large`, MoCapAct-Large's recipe and budget).

HMG and IDM-Large use the same data: Small's observations and actions, and Large's observations. The IDM never
reads Large's actions: it trains on Small's training split and stops on Small's validation split, and the
labelled set is written from Large's observations alone (hmg.mocapact.relabel). Large's true actions are read
afterwards only to measure the labels' error.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from hmg.io import save_table
from hmg.learn.idm import Transitions, load_idm, train_idm, transition_error
from hmg.study import verdicts
from hmg.study.claims import PROTOCOLS
from hmg.study.evaluation import interval, seed_groups
from hmg.study.history import offline_errors
from hmg.study.labels import IDM_RUN, idm_config
from hmg.study.study import RIVAL, Study

CLAIM_IDS = ("pseudo_labels_vs_pretraining", "pseudo_labels_vs_large")
OFFLINE_MODELS = ("MoCapAct-Small", "HMG", "MoCapAct-Large", RIVAL)


def idm_table(study: Study, seeds=None) -> pd.DataFrame:
    """`idm.*`: the IDM's action error on Small's validation split (where it stopped), on Large's validation
    split and on the labels it wrote (Large's training split, against the expert's actions), beside the GPTs'
    validation MSE at the last position on fixed windows of Large's validation split (mean over seeds). None
    where the study leaves the rival out (study.extras)."""
    if RIVAL not in study.compared_models():
        return None
    paths, run = study.paths, study.paths.models / IDM_RUN
    record = train_idm(idm_config(study), paths.dataset("small"), paths.cache, run, progress=False)
    idm = load_idm(run)
    large = paths.dataset("large")
    rows = [
        _row("IDM", "(o_t, o_t+1)", "Small", "Small, validation (its stopping set)", [record["best_val_mse"]]),
        *(
            _row("IDM", "(o_t, o_t+1)", "Small", where, [transition_error(idm, Transitions(large, paths.cache, split))])
            for split, where in (("val", "Large, validation"), ("train", "Large, training: the labels it wrote"))
        ),
    ]
    data = {"MoCapAct-Small": "Small", "HMG": "Small (+ Large's observations)", "MoCapAct-Large": "Large"}
    data[RIVAL] = "Large's observations, the IDM's labels"
    for name in OFFLINE_MODELS:
        errors = [offline_errors(study, name, s)[0] for s in study.seeds_of(name, seeds)]
        rows.append(_row(name, "its 32-step context", data[name], "Large, validation (last position)", errors))
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "idm",
        f"The inverse-dynamics model, scale `{study.scale}`: an MLP ({record['parameters']} parameters; "
        f"{idm.cfg.layers} hidden layers of {idm.cfg.hidden}, GELU) on the normalised observations either side of a "
        f"transition, trained on Small's {record['train_transitions']} training transitions and stopped on its "
        f"{record['val_transitions']} validation ones ({record['stopped']} at step {record['steps']}, best at "
        f"{record['best_step']}). Action MSE to the expert's mean actions, as the GPTs' validation MSE (the GPTs: at "
        "the last position of fixed validation windows, every seed's best checkpoint).",
    )
    return table


def _row(model: str, inputs: str, trained: str, measured: str, errors: list[float]) -> dict:
    return {
        "model": model,
        "inputs": inputs,
        "action data": trained,
        "measured on": measured,
        "seeds": len(errors),
        "action MSE": float(np.mean(errors)),
        "min": float(np.min(errors)),
        "max": float(np.max(errors)),
    }


def pseudo_claims(claims, study: Study, records: dict) -> None:
    """`pseudo_labels_vs_pretraining` (IDM-Large outlasts HMG: both on Small's actions) and
    `pseudo_labels_vs_large` (IDM-Large as long as MoCapAct-Large) on every closed-loop protocol and the
    continuation; each names its sides' convergence."""
    for protocol, split, condition, value, unit in verdicts.closed_loop_protocols(study):
        claims.compare("pseudo_labels_vs_pretraining", protocol, split, RIVAL, "HMG", condition, value, unit)
        claims.compare(
            "pseudo_labels_vs_large", protocol, split, RIVAL, "MoCapAct-Large", condition, value, unit, kind="as good"
        )
    error = verdicts.continuation_error(study)
    for claim, other, kind in zip(CLAIM_IDS, ("HMG", "MoCapAct-Large"), ("better", "as good")):
        claims.compare(claim, "continuation", "val", RIVAL, other, "val", error, "rad", a_better="lower", kind=kind)
    for row in claims.rows:
        if row["claim"] in CLAIM_IDS:
            other = "HMG" if row["claim"] == CLAIM_IDS[0] else "MoCapAct-Large"
            row["evidence"] += "; " + "; ".join(verdicts.convergence(study, n) for n in (RIVAL, other))


def report_section(study: Study, claims: pd.DataFrame, records: dict, tables: dict[str, str]) -> list[str]:
    """ "Pseudo-labels or pretraining?": the IDM's table, the two claims and the reading in words."""
    if not tables.get("idm") or not seed_groups(records, RIVAL, "val"):
        return []
    rows = claims[claims["claim"].isin(CLAIM_IDS)] if len(claims) else claims
    lines = [
        "## The rival: pseudo-labels from an inverse-dynamics model, or pretraining?",
        "",
        "Both use Small's actions and Large's observations. HMG pretrains on Large's observations and fine-tunes on "
        f"Small; {RIVAL} labels Large's observations with an inverse-dynamics model (IDM) trained on Small and "
        "trains the GPT from scratch on them, with MoCapAct-Large's recipe and budget. The IDM never reads Large's "
        "actions; they are read afterwards only for the error of its labels.",
        "",
        tables["idm"],
        "",
        *_reading(study, records, claims),
    ]
    if len(rows):
        shown = rows[["claim", "protocol", "split", "evidence", "p", "verdict"]]
        lines += [shown.to_markdown(index=False, floatfmt=".2g"), ""]
    return lines


def _reading(study: Study, records: dict, claims: pd.DataFrame) -> list[str]:
    """Which use of Large's observations works better here, and by how much: the validation behaviours, then
    the other protocols (where the premise does not hold, as the claims' rows say). Means and p-values are
    the claims' rows'."""
    rows = claims[claims["claim"] == CLAIM_IDS[0]] if len(claims) else claims
    on_val = (rows["protocol"] == "paper") & (rows["split"] == "val") if len(rows) else []
    if not any(on_val):
        return []
    val, others = rows[on_val].iloc[0], rows[~on_val]
    (_, rl, rh), (_, hl, hh) = (interval(seed_groups(records, n, "val")) for n in (RIVAL, "HMG"))
    large, small = (np.concatenate(seed_groups(records, n, "val")).mean() for n in ("MoCapAct-Large", "MoCapAct-Small"))
    r, h, p = val["a"], val["b"], val["p"]
    better = RIVAL if r > h else "HMG"
    significant = (
        f"significantly (over runs, p = {p:.2g})" if p < 0.05 else f"but not significantly (over runs, p = {p:.2g})"
    )
    out = [
        f"On the validation behaviours (the paper's protocol) {better} lasts longer, {significant}: {RIVAL} "
        f"{r:.2f} s [{rl:.2f}, {rh:.2f}] against HMG {h:.2f} s [{hl:.2f}, {hh:.2f}], a difference of {r - h:+.2f} s; "
        f"MoCapAct-Large {large:.2f} s and MoCapAct-Small {small:.2f} s."
    ]
    share = claims[(claims["claim"] == "recovered_share") & (claims["split"] == f"val ({RIVAL})")]
    if len(share):
        row = share.iloc[0]
        out.append(
            f"The pseudo-labels recover {row['a']:.0%} [{row['low']:.0%}, {row['high']:.0%}] of Large's lead on Small "
            f"({RIVAL} − Small over Large − Small, over runs; {row['verdict']})."
        )
    if len(others):
        listed = "; ".join(
            f"{PROTOCOLS[row.protocol]} ({row.split}) {row.a:.3g} against {row.b:.3g} (p = {row.p:.2g})"
            for row in others.itertuples()
        )
        out.append(f"{RIVAL} against HMG elsewhere (verdicts below): {listed}.")
    return [" ".join(out), ""]
