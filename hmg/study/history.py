"""Step 06: does the history help, and why? The context-length curve, the copycat measures and the
partial-observability ablation.

The curve: the GPT trained on Large at each context of `study.context_lengths` (32 is MoCapAct-Large, 1 the
memoryless GPT) and MoCapAct-Large with its history cut to its last k observations without training
(`study.context_cuts`). Each point: validation MSE at the last position (what a policy uses) and over all
positions, the paper's protocol on validation behaviours, the continuation error, and per family.

The copycat measures ask how much of a context-32 prediction comes from the past: the share of the action's
sensitivity (squared gradient, inputs in units of their normalisation std) that falls on past positions rather
than the present one, and on the past of `actuator_activation`, a filtered copy of the executed actions; and
predictors that only read the past actions off the observations (linear in the activations of the last
steps), against the GPTs' own error. A model that copies scores well offline from these channels but cannot
recover from its own mistakes in closed loop.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch

from hmg.config import LOCOMOTION_FAMILIES
from hmg.evaluate import inference, metrics
from hmg.io import save_figure, save_table
from hmg.learn.checkpoint import model_from_checkpoint
from hmg.mocapact import observations as obs_sets
from hmg.mocapact.cache import WindowDataset, build_cache
from hmg.mocapact.dataset import read_split
from hmg.mocapact.layout import ACT_DIM, CONTEXT, CONTROL_TIMESTEP
from hmg.study.evaluation import cut_name, evaluate_models, interval, per_seed, seed_groups
from hmg.study.study import Study

LARGE, MEMORYLESS = "MoCapAct-Large", "Memoryless-Large"
DECODER_WINDOWS = 20_000  # training windows that fit the activation-only predictors


def history_names(study: Study) -> list[str]:
    """Every model that the history study trains or reads: the curve's, the ablation's, the remedy's (none
    where study.extras leaves the history study out)."""
    cfg, names = study.config, []
    if not cfg.includes("history"):
        return []
    if cfg.context_lengths or cfg.context_cuts or cfg.reduced_observations or cfg.history_dropout:
        names = [LARGE, MEMORYLESS]
    return names + [n for n in study.history_models if n not in names]


def trained_contexts(study: Study) -> dict[int, str]:
    """The curve's trained points: context -> model."""
    others = {k: f"Context-{k}" for k in study.config.context_lengths if k not in (1, CONTEXT)}
    return dict(sorted({1: MEMORYLESS, CONTEXT: LARGE, **others}.items()))


def evaluate_history(study: Study, seeds=None, progress: bool = True) -> dict:
    """The paper's protocol on validation behaviours for every history model, and for MoCapAct-Large with its
    history cut (keyed `cut_name`)."""
    records = evaluate_models(study, history_names(study), seeds, ("val",), progress)
    for k in study.config.context_cuts:
        records.update(evaluate_models(study, [LARGE], seeds, ("val",), progress, context=k))
    return records


# -- offline errors and the copycat measures ---------------------------------------------------------------
def _val_windows(study: Study, observations: str, n: int) -> tuple[WindowDataset, np.ndarray]:
    """The validation windows of an observation set and `n` fixed indices into them."""
    data_dir = study.paths.dataset("large")
    cache = build_cache(
        data_dir, study.paths.cache, read_split(data_dir, "val"), observations=observations, progress=False
    )
    val = WindowDataset(cache)
    idx = np.sort(np.random.default_rng(0).choice(len(val), min(n, len(val)), replace=False))
    return val, idx


def _model(study: Study, name: str, seed: int):
    """A model's best checkpoint, in evaluation mode."""
    return model_from_checkpoint(study.run_dir(study.models[name], seed)).eval()


_OFFLINE: dict[tuple, tuple[float, float]] = {}  # the context table and the copycat table ask for the same runs


def offline_errors(study: Study, name: str, seed: int, context: int | None = None) -> tuple[float, float]:
    """(validation MSE at the last position, over all positions) of a model on fixed validation windows of
    its own observation set; `context` cuts what each position sees to its last observations, as the
    rollout's cut does (None: the model's block size). Computed once per checkpoint (as it is on disk),
    context and window count."""
    best = study.trained_run(name, seed) / "best.pt"
    key = (str(best), best.stat().st_mtime_ns, context, study.config.offline_windows)
    if key not in _OFFLINE:
        _OFFLINE[key] = _offline_errors(study, name, seed, context)
    return _OFFLINE[key]


@torch.no_grad()
def _offline_errors(study: Study, name: str, seed: int, context: int | None) -> tuple[float, float]:
    model = _model(study, name, seed)
    val, idx = _val_windows(study, model.config.observations, study.config.offline_windows)
    obs_sets.check_same_set(model.config.observations, val.observations, name, str(val.cache))
    k = context or model.config.block_size
    last = every = 0.0
    for start in range(0, len(idx), 256):
        obs, act = (torch.from_numpy(a) for a in val.batch(idx[start : start + 256]))
        pred = model(obs.reshape(-1, k, obs.shape[-1])).reshape(act.shape)
        last += float(((pred[:, -1] - act[:, -1]) ** 2).mean()) * len(obs)
        every += float(((pred - act) ** 2).mean()) * len(obs)
    return last / len(idx), every / len(idx)


def gradient_shares(study: Study, name: str, seed: int) -> np.ndarray:
    """Per validation window, (share of the present action's squared sensitivity on past positions, on the
    previous step alone, on past `actuator_activation`): ∂a_T/∂o_t over all 56 actions, o in units of each
    dimension's normalisation std, Frobenius norms squared, over the model's context."""
    model = _model(study, name, seed)
    val, idx = _val_windows(study, model.config.observations, study.config.gain_windows)
    obs_sets.check_same_set(model.config.observations, val.observations, name, str(val.cache))
    x = torch.from_numpy(val.batch(idx)[0][:, -model.config.block_size :]).requires_grad_(True)
    actions = model.forward_last(x)
    scale = torch.sqrt(model.obs_var + 1e-8)
    activation = obs_sets.groups(model.config.observations).get("actuator_activation")
    per_position = torch.zeros(x.shape[:2])
    on_activation = torch.zeros(x.shape[:2])
    for i in range(ACT_DIM):
        g = torch.autograd.grad(actions[:, i].sum(), x, retain_graph=True)[0] * scale
        per_position += (g**2).sum(-1)
        if activation is not None:
            on_activation += (g[..., activation] ** 2).sum(-1)
    total = per_position.sum(1)
    past = per_position[:, :-1].sum(1) / total
    previous = per_position[:, -2] / total if x.shape[1] > 1 else torch.zeros_like(total)
    return torch.stack([past, previous, on_activation[:, :-1].sum(1) / total], 1).numpy()


def activation_predictors(study: Study, lags=(2, CONTEXT)) -> list[dict]:
    """Predictors that only read the executed actions off the observations: per action dimension, a linear
    map from that actuator's activation at the last `lag` steps to the present label, fitted by least squares
    on training windows of Large; and the clean previous label repeated (an oracle: what copying at best
    gives). Their validation MSE at the last position, on the GPTs' fixed windows."""
    data_dir = study.paths.dataset("large")
    activation = obs_sets.groups(obs_sets.FULL)["actuator_activation"]
    train = WindowDataset(build_cache(data_dir, study.paths.cache, read_split(data_dir, "train"), progress=False))
    rng = np.random.default_rng(0)
    fit_obs, fit_act = train.batch(np.sort(rng.choice(len(train), min(DECODER_WINDOWS, len(train)), replace=False)))
    val, idx = _val_windows(study, obs_sets.FULL, study.config.offline_windows)
    val_obs, val_act = val.batch(idx)
    rows = []
    for lag in lags:
        errors = []
        for j in range(ACT_DIM):
            design = lambda o: np.c_[o[:, -lag:, activation][:, :, j], np.ones(len(o))]  # noqa: E731
            w = np.linalg.lstsq(design(fit_obs), fit_act[:, -1, j], rcond=None)[0]
            errors.append((design(val_obs) @ w - val_act[:, -1, j]) ** 2)
        rows.append({"predictor": f"linear in the last {lag} activations", "val MSE (last position)": np.mean(errors)})
    rows.append(
        {
            "predictor": "the clean previous label repeated (oracle)",
            "val MSE (last position)": float(((val_act[:, -2] - val_act[:, -1]) ** 2).mean()),
        }
    )
    return rows


def copycat_table(study: Study, seeds=None) -> pd.DataFrame:
    """`copycat.*`: per model with history, the shares of its present action's sensitivity on the past (mean
    and 95 % interval over windows, seeds pooled) beside its validation MSE at the last position; then the
    activation-only predictors' MSE."""
    rows = []
    for name in history_names(study):
        if study.models[name].context == 1:
            continue
        shares = np.concatenate([gradient_shares(study, name, s) for s in study.seeds_of(name, seeds)])
        mse = [offline_errors(study, name, s)[0] for s in study.seeds_of(name, seeds)]
        row = {"model": name, "seeds": len(mse), "val MSE (last position)": float(np.mean(mse))}
        for j, part in enumerate(("past", "previous step", "past activation")):
            lo, hi = inference.bootstrap_ci(shares[:, j])
            row[f"share on {part}"], row[f"{part} 95% CI"] = float(shares[:, j].mean()), f"[{lo:.3g}, {hi:.3g}]"
        rows.append(row)
    for name in (MEMORYLESS, *(n for n in history_names(study) if study.models[n].context == 1 and n != MEMORYLESS)):
        mse = [offline_errors(study, name, s)[0] for s in study.seeds_of(name, seeds)]
        rows.append({"model": name, "seeds": len(mse), "val MSE (last position)": float(np.mean(mse))})
    rows += [
        {"model": r["predictor"], **{k: v for k, v in r.items() if k != "predictor"}}
        for r in activation_predictors(study)
    ]
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "copycat",
        f"How much of the present action comes from the past, scale `{study.scale}`: for each GPT with history, the "
        "share of ‖∂a_T/∂o_t‖² (all 56 actions; inputs in units of their normalisation std) on past positions t < T, "
        "on the previous step alone and on the past of `actuator_activation` "
        f"({study.config.gain_windows} validation windows per seed, 95 % interval over windows); validation MSE "
        "at the last position on fixed windows, seeds averaged. Below: predictors that only read the executed "
        "actions off the past activations (per actuator, linear, fitted on Large's training windows) and the clean "
        "previous label repeated. The activations follow the executed, noisy actions; the labels are the expert's "
        "clean ones.",
    )
    return table


# -- the context-length curve ----------------------------------------------------------------------------------
def context_points(study: Study) -> list[tuple[str, str, int, str]]:
    """(point, model, context, kind) of the curve: trained at each context, MoCapAct-Large cut, then the
    ablation's two contexts without the reduced set's channels and the remedy at 32."""
    cfg = study.config
    points = [(name, name, k, "trained") for k, name in trained_contexts(study).items()]
    points += [(cut_name(LARGE, k), LARGE, k, "cut") for k in sorted(cfg.context_cuts)]
    if cfg.reduced_observations:
        for k, name in ((1, MEMORYLESS), (CONTEXT, LARGE)):
            reduced = f"{name}-{cfg.reduced_observations}"
            points.append((reduced, reduced, k, f"trained, {cfg.reduced_observations}"))
    if cfg.history_dropout:
        points.append(("History-dropout-Large", "History-dropout-Large", CONTEXT, "history dropout"))
    return points


def context_table(study: Study, records: dict, seeds=None) -> pd.DataFrame:
    """`context.{csv,md,png}`: per point of the curve, the offline errors, the paper's protocol (validation) and
    the continuation error with 95 % intervals over seeds and episodes, and the mean episode per family."""
    steps = round(study.config.continuation_seconds / CONTROL_TIMESTEP)
    rows = []
    for point, name, k, kind in context_points(study):
        by_seed = per_seed(records, point, "val")
        if not by_seed:
            continue
        seed_list = study.seeds_of(name, seeds)
        errors = [offline_errors(study, name, s, k if kind == "cut" else None) for s in seed_list]
        mean, lo, hi = interval([metrics.seconds(r) for r in by_seed])
        c_mean, c_lo, c_hi = interval([metrics.continuation_error(r, steps, {})[:, 0] for r in by_seed])
        row = {
            "point": point,
            "context": k,
            "kind": kind,
            "seeds": len(by_seed),
            "val MSE (last position)": float(np.mean([e[0] for e in errors])),
            "val MSE (all positions)": float(np.mean([e[1] for e in errors])),
            "mean_length_s": mean,
            "low": lo,
            "high": hi,
            "continuation (rad)": c_mean,
            "continuation low": c_lo,
            "continuation high": c_hi,
        }
        pooled_records = [r for recs in by_seed for r in recs]
        for family in sorted({r["family"] for r in pooled_records if r.get("family")}):
            row[f"{family} (s)"] = float(metrics.seconds([r for r in pooled_records if r["family"] == family]).mean())
        rows.append(row)
    table = pd.DataFrame(rows)
    stepping = ", ".join(f for f in LOCOMOTION_FAMILIES if f"{f} (s)" in table)
    save_table(
        table,
        study.figures,
        "context",
        f"The context-length curve, scale `{study.scale}`: the GPT trained on Large at each context (`trained`; "
        f"{LARGE} is 32, {MEMORYLESS} 1), {LARGE} with its history cut to its last k observations without "
        "training (`cut`), the two contexts trained without the reduced observation set's channels and the "
        "context 32 trained with history dropout. Validation MSE on fixed validation windows at the last position "
        "and over all positions; the paper's protocol on validation behaviours (mean episode, 95 % interval over "
        f"seeds and episodes); the continuation error over {study.config.continuation_seconds:g} s; the mean "
        f"episode per family (stepping: {stepping or 'none'}). One seed where `seeds` says 1.",
    )
    if len(table):
        save_figure(_context_figure(study, table), study.figures, "context")
    return table


def _context_figure(study: Study, table: pd.DataFrame):
    fig, (ax_len, ax_mse) = plt.subplots(1, 2, figsize=(9, 3.6))
    reduced = study.config.reduced_observations
    series = (
        ("trained", "o-", "trained at context k"),
        ("cut", "s--", f"{LARGE} cut to k"),
        (f"trained, {reduced}", "^:", f"trained at k, {reduced}"),
        ("history dropout", "D", f"history dropout {study.config.history_dropout:g}"),
    )
    for kind, style, label in series:
        part = table[table["kind"] == kind].sort_values("context")
        if kind == "cut":  # the cut curve ends at the model itself
            part = pd.concat([part, table[table["point"] == LARGE]])
        if not len(part):
            continue
        yerr = np.array([part["mean_length_s"] - part["low"], part["high"] - part["mean_length_s"]])
        ax_len.errorbar(part["context"], part["mean_length_s"], yerr=yerr, fmt=style, capsize=3, label=label)
        ax_mse.plot(part["context"], part["val MSE (last position)"], style, label=label)
    cap = study.params.cap_seconds
    ax_len.set(ylabel="mean episode (s), validation", ylim=(0, cap * 1.05), title="Closed loop (95 % CI)")
    ax_mse.set(ylabel="validation MSE, last position", title="Offline")
    for ax in (ax_len, ax_mse):
        ax.set_xscale("log", base=2)
        ax.set(xlabel="context (observations)", xticks=sorted(set(table["context"])))
        ax.set_xticklabels([str(k) for k in sorted(set(table["context"]))])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


# -- the claims -------------------------------------------------------------------------------------------------
def gap_change(records: dict, full: tuple[str, str], other: tuple[str, str]) -> tuple[float, float, float, float]:
    """The memoryless GPT's lead (mean episode of b minus a) in `full` = (a, b) and in `other`: (lead in full,
    lead in other, two-sided p of their difference and the lower end of its 95 % interval), over the models' run
    means: the permutation of run labels where the change is two models' difference (a model shared by both
    pairs cancels), Welch's t on the contrast of the run means otherwise."""
    weights: dict[str, float] = {}
    for pair, sign in ((full, 1.0), (other, -1.0)):
        weights[pair[1]] = weights.get(pair[1], 0.0) + sign
        weights[pair[0]] = weights.get(pair[0], 0.0) - sign
    runs = {n: inference.run_means(seed_groups(records, n, "val")) for n in weights}
    lead = lambda pair: runs[pair[1]].mean() - runs[pair[0]].mean()  # noqa: E731
    used = {n: w for n, w in weights.items() if w != 0}
    if sorted(used.values()) == [-1.0, 1.0]:
        (hi, _), (lo, _) = sorted(used.items(), key=lambda kv: -kv[1])
        p = inference.run_test(runs[hi], runs[lo]) if inference.testable(len(runs[hi]), len(runs[lo])) else np.nan
        low = inference.difference_interval(runs[hi], runs[lo])[0]
    else:
        _, p, low = inference.contrast_test([runs[n] for n in used], list(used.values()))
    return round(lead(full), 9), round(lead(other), 9), p, low


def history_claims(claims, study: Study, records: dict) -> None:
    """`context_helps`, `copycat` and `partial_observability` into `claims` (verdicts.Claims), where their
    models have validation records."""
    have = lambda *names: all(per_seed(records, n, "val") for n in names)  # noqa: E731
    length = metrics.seconds
    reduced = study.config.reduced_observations
    if have(LARGE, MEMORYLESS):
        claims.compare("context_helps", "paper", "val", LARGE, MEMORYLESS, "val", length, "s")
    r32, r1, rh = (f"{n}-{reduced}" for n in (LARGE, MEMORYLESS, "HMG"))
    if reduced and have(r32, r1):
        claims.compare("context_helps", "paper", f"val ({reduced})", r32, r1, "val", length, "s")
    remedies = [(f"val ({reduced})", (r32, r1))] if reduced else []
    if study.config.history_dropout:
        remedies.append(("val (history dropout)", ("History-dropout-Large", MEMORYLESS)))
    for split, pair in remedies:
        if not have(LARGE, MEMORYLESS, *pair):
            continue
        before, after, p, low = gap_change(records, (LARGE, MEMORYLESS), pair)
        lead = inference.compare_runs(*(seed_groups(records, n, "val") for n in (MEMORYLESS, LARGE)))
        gap_exists = lead.testable and lead.p < 0.05 and before > 0
        reason = (
            ""
            if gap_exists
            else f"no lead of the memoryless GPT to close (over {lead.runs_a} vs {lead.runs_b} runs, p = {lead.p:.2g}"
            + (
                ")"
                if lead.testable
                else f"; the runs can reach p = {inference.smallest_p(lead.runs_a, lead.runs_b):.2g} at best)"
            )
        )
        if gap_exists and not np.isfinite(p):
            reason = "too few runs for the change"
        evidence = (
            f"the memoryless GPT's lead over context 32: {before:.3g} s with the full observation and its history, "
            f"{after:.3g} s with {pair[0]} (its change {before - after:.3g} s, 95 % lower end {low:.3g}, over runs)"
        )
        claims.add(
            "copycat",
            "context gap",
            split,
            evidence,
            before,
            after,
            p,
            None if reason else bool(after < before and p < 0.05),
            bool(after > before and p < 0.05),
            test="runs: the change in the lead (permutation of run labels, or Welch's t on a contrast)",
            runs=(lead.runs_a, lead.runs_b),
            reason=reason,
        )
    if reduced:
        for split, a, b in (
            ("val (context 32)", r32, LARGE),
            ("val (context 1)", r1, MEMORYLESS),
            ("val (HMG)", rh, "HMG"),
        ):
            if have(a, b):
                claims.compare("partial_observability", "paper", split, a, b, "val", length, "s", kind="as good")


# -- REPORT.md ---------------------------------------------------------------------------------------------------
def report_section(study: Study, claims: pd.DataFrame, tables: dict[str, str]) -> list[str]:
    """ "Does the history help, and why?": the curve, the copycat measures and the three claims, read out of
    the tables the step wrote (`tables`: name -> markdown) and the claims' rows."""
    if not tables.get("context"):
        return []
    rows = (
        claims[claims["claim"].isin(("context_helps", "copycat", "partial_observability"))] if len(claims) else claims
    )
    lines = [
        "## Does the history help, and why?",
        "",
        "![the context-length curve](context.png)",
        "",
        tables["context"],
        "",
    ]
    if tables.get("copycat"):
        lines += [tables["copycat"], ""]
    lines += _reading(study, claims)
    if len(rows):
        lines += [_verdict_rows(rows), ""]
    return lines


def _verdict_rows(rows: pd.DataFrame) -> str:
    return rows[["claim", "split", "evidence", "p", "verdict"]].to_markdown(index=False, floatfmt=".2g")


def _reading(study: Study, claims: pd.DataFrame) -> list[str]:
    """The section's reading, in words, from the figures' tables (whichever way they fall)."""
    figures = study.figures
    context = pd.read_csv(figures / "context.csv")
    by_point = context.set_index("point")
    out = []
    if {LARGE, MEMORYLESS} <= set(by_point.index):
        a, b = by_point.loc[LARGE], by_point.loc[MEMORYLESS]
        gap = b["mean_length_s"] - a["mean_length_s"]
        longer = "as long as" if abs(gap) < 0.005 else "longer than" if gap > 0 else "shorter than"
        lower = "lower" if b["val MSE (last position)"] < a["val MSE (last position)"] else "higher"
        out.append(
            f"With one observation the GPT's episodes are {longer} with 32 ({b['mean_length_s']:.2f} s against "
            f"{a['mean_length_s']:.2f} s on the validation behaviours) and its validation MSE at the last position is "
            f"{lower} ({b['val MSE (last position)']:.3g} against {a['val MSE (last position)']:.3g})."
        )
    cuts = context[context["kind"] == "cut"].sort_values("context")
    if len(cuts):
        listed = ", ".join(f"{r.mean_length_s:.2f} s at {r.context}" for r in cuts.itertuples())
        out.append(f"{LARGE} with its history cut without training: {listed}.")
        one = cuts[cuts["context"] == 1]
        if len(one) and {LARGE, MEMORYLESS} <= set(by_point.index):
            lead = by_point.loc[MEMORYLESS, "mean_length_s"] - by_point.loc[LARGE, "mean_length_s"]
            gained = one["mean_length_s"].iloc[0] - by_point.loc[LARGE, "mean_length_s"]
            if lead > 0:
                reading = (
                    "most of what costs is the history it sees in closed loop, not the one-step map it learnt"
                    if gained >= lead / 2
                    else "the one-step map it learnt, not only the history it sees, makes the difference"
                )
                out.append(
                    f"Cut to its present observation, {LARGE} gains {gained:.2f} s of the memoryless GPT's "
                    f"{lead:.2f}-s lead ({gained / lead:.0%}) without any training: {reading}."
                )
    copycat_path = figures / "copycat.csv"
    if copycat_path.exists():
        copy = pd.read_csv(copycat_path).set_index("model")
        if LARGE in copy.index and "share on past" in copy:
            r = copy.loc[LARGE]
            out.append(
                f"Of {LARGE}'s sensitivity to its inputs, {r['share on past']:.1%} falls on past observations "
                f"({r['share on previous step']:.1%} on the previous step, {r['share on past activation']:.1%} on "
                "past actuator activations, the channel through which the executed actions can be read)."
            )
        others = [m for m in copy.index if m != LARGE and pd.notna(copy.loc[m, "share on past"])]
        if others:
            listed = ", ".join(f"{m} {copy.loc[m, 'share on past']:.1%}" for m in others)
            out.append(f"The share on the past elsewhere: {listed}.")
        linear = [m for m in copy.index if m.startswith("linear in the last")]
        if linear and LARGE in copy.index:
            best = min(linear, key=lambda m: copy.loc[m, "val MSE (last position)"])
            out.append(
                f"A predictor that only reads the executed actions off the activations ({best}) reaches a validation "
                f"MSE of {copy.loc[best, 'val MSE (last position)']:.3g}, against {LARGE}'s "
                f"{copy.loc[LARGE, 'val MSE (last position)']:.3g} and the memoryless GPT's "
                f"{copy.loc[MEMORYLESS, 'val MSE (last position)']:.3g}."
            )
    for claim in ("context_helps", "copycat", "partial_observability"):
        verdicts = claims.loc[claims["claim"] == claim, ["split", "verdict"]] if len(claims) else pd.DataFrame()
        if len(verdicts):
            listed = "; ".join(f"{s}: {v}" for s, v in verdicts.itertuples(index=False))
            out.append(f"`{claim}`: {listed}.")
    return [" ".join(out), ""] if out else []
