"""Tables of the study: saved as Markdown, CSV and LaTeX, atomically, with the scale stated."""
from __future__ import annotations

import os
from pathlib import Path

import pandas as pd


def save_table(df: pd.DataFrame, directory: str | os.PathLike, name: str, caption: str) -> list[Path]:
    """`name`.md (caption above the table), `name`.csv and `name`.tex in `directory`."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    texts = {
        ".md": f"{caption}\n\n{df.to_markdown(index=False, floatfmt='.3g')}\n",
        ".csv": df.to_csv(index=False),
        ".tex": df.to_latex(index=False, float_format="%.3g", caption=caption, label=f"tab:{name}"),
    }
    out = []
    for suffix, text in texts.items():
        path = directory / f"{name}{suffix}"
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        out.append(path)
    return out


def expert_quality_table(rows: list[dict], directory: str | os.PathLike, params) -> pd.DataFrame:
    """Per family: clean and σ-noisy 10-s survival, mean survival, and the feedback share of the label."""
    per_clip = pd.DataFrame(rows)
    g = per_clip.groupby("family", sort=False)
    table = pd.DataFrame({
        "behaviours": g.size(),
        "clean survival": g["clean_survived"].mean(),
        "noisy survived": g["noisy_survived"].sum().astype(str) + "/" + g["noisy_rollouts"].sum().astype(str),
        "noisy survival": g["noisy_survived"].sum() / g["noisy_rollouts"].sum(),
        "mean survival (s)": g["noisy_mean_survival_s"].mean(),
        "mean abs feedback": g["feedback_mean_abs"].mean(),
        "feed-forward variation": g["feedforward_variation"].mean(),
        "label spread across rollouts": g["label_spread_across_rollouts"].mean(),
        "resampled": g["resamples"].apply(lambda r: int((r > 0).sum())),
    }).reset_index()
    total = {
        "family": "all", "behaviours": len(per_clip),
        "clean survival": per_clip["clean_survived"].mean(),
        "noisy survived": f"{per_clip['noisy_survived'].sum()}/{per_clip['noisy_rollouts'].sum()}",
        "noisy survival": per_clip["noisy_survived"].sum() / per_clip["noisy_rollouts"].sum(),
        "mean survival (s)": per_clip["noisy_mean_survival_s"].mean(),
        "mean abs feedback": per_clip["feedback_mean_abs"].mean(),
        "feed-forward variation": per_clip["feedforward_variation"].mean(),
        "label spread across rollouts": per_clip["label_spread_across_rollouts"].mean(),
        "resampled": int((per_clip["resamples"] > 0).sum()),
    }
    table = pd.concat([table, pd.DataFrame([total])], ignore_index=True)
    d = params.data
    caption = (f"Expert quality, scale `{params.scale}`: 10-s rollouts from each behaviour's first frame, "
               f"1 clean and {d.quality_rollouts} with action noise σ = {d.noise} per behaviour "
               "(fallen: head below 1.2 m or a non-foot body on the floor). mean abs feedback is the mean "
               "|label − feed-forward|; feed-forward variation is its mean |change| from the first "
               "frame; label spread is the std of the clean label across noisy rollouts at equal t. "
               "Target: ≥ 95 % noisy survival overall, every family ≥ 80 %.")
    save_table(table, directory, "expert_quality", caption)
    save_table(per_clip, directory, "expert_quality_per_clip", f"Expert quality per behaviour, scale `{params.scale}`.")
    return table


# -- REPORT.md: the paper's tables and claims beside ours ---------------------------------------------------
# The paper's numbers (hmg-paper.tex): durability on its 63 validation clips, and its Table of scores.
PAPER_DURABILITY = {"HMG": ("9 of 63", 8.630), "MoCapAct-Large": ("5 of 63", 8.082)}
PAPER_SCORES = {"Real": (0.0, None, None, 7.530), "HMG": (7.741, 6.824, 6.616, 8.222),
                "MoCapAct-Large": (8.415, 6.866, 6.910, 8.151)}


def permutation_p(a, b, n: int = 10_000, seed: int = 0) -> float:
    """Two-sided permutation test of a difference in means (exact enough for the report's verdicts)."""
    import numpy as np  # noqa: PLC0415

    a, b = np.asarray(a, float), np.asarray(b, float)
    observed = abs(a.mean() - b.mean())
    if observed == 0:
        return 1.0
    pooled, rng = np.concatenate([a, b]), np.random.default_rng(seed)
    hits = sum(abs(p[:len(a)].mean() - p[len(a):].mean()) >= observed - 1e-12
               for p in (rng.permutation(pooled) for _ in range(n)))
    return (hits + 1) / (n + 1)


def write_report(scale: str, records: dict, seeds, directory, features_model=None) -> str:
    """figures/REPORT.md: each paper table beside ours, and one verdict per claim with its p-value."""
    import numpy as np  # noqa: PLC0415

    from hmg import metrics as M  # noqa: PLC0415
    from hmg.layout import CONTROL_TIMESTEP  # noqa: PLC0415
    from hmg.study import pooled  # noqa: PLC0415

    directory = Path(directory)
    seconds = lambda name: np.array([r["length"] for r in pooled(records, name, "val")]) * CONTROL_TIMESTEP  # noqa: E731
    present = [n for n in ("HMG", "MoCapAct-Large", "MoCapAct-Small", "HMG-quarter", "HMG-half")
               if len(seconds(n))]
    mean = {n: seconds(n).mean() for n in present}
    cap = max((r["length"] for r in pooled(records, "expert", "val")), default=500) * CONTROL_TIMESTEP
    lines = [f"# Report, scale `{scale}`", "",
             f"Generated by the pipeline from its own runs: seeds {list(seeds)}, validation behaviours, "
             f"episodes capped at {cap:.1f} s (prompt included). The paper's values are for the real MoCapAct "
             "data, a 57 M-parameter GPT and 63 validation clips; ours for the scale's own data and model "
             "(see `datasets.md`, `models.md`).", "", "## Episode length on validation behaviours", "",
             "| model | episodes | mean (s) | 95 % CI | reached the cap |", "|---|---|---|---|---|"]
    for n in present:
        lo, hi = M.bootstrap_ci(seconds(n))
        capped = np.mean([r["capped"] for r in pooled(records, n, "val")])
        lines.append(f"| {n} | {len(seconds(n))} | {mean[n]:.2f} | [{lo:.2f}, {hi:.2f}] | {capped:.0%} |")
    by_model = {n: pooled(records, n, "val") for n in present}
    lines += ["", "## Motion generation durability (validation)", "",
              "| model | paper: outlasted the other by ≥ 6 s | paper: mean difference (s) | ours | ours: mean difference (s) |",
              "|---|---|---|---|---|"]
    if {"HMG", "MoCapAct-Large"} <= set(present):
        d = M.durability(by_model["HMG"], by_model["MoCapAct-Large"])
        ours = {"HMG": (d["a_longer"], d["a_longer_mean_s"]), "MoCapAct-Large": (d["b_longer"], d["b_longer_mean_s"])}
        for n, (count, diff) in PAPER_DURABILITY.items():
            gap = "–" if np.isnan(ours[n][1]) else f"{ours[n][1]:.3f}"
            lines.append(f"| {n} | {count} | {diff:.3f} | {ours[n][0]} of {d['behaviours']} | {gap} |")
    verdicts = ["", "## The paper's claims", "", "| claim | our evidence | p | verdict |", "|---|---|---|---|"]

    def verdict(claim, evidence, p, supported):
        verdicts.append(f"| {claim} | {evidence} | {p} | {'supported' if supported else 'not supported'} |")

    if {"HMG", "MoCapAct-Small"} <= set(present):
        p = permutation_p(seconds("HMG"), seconds("MoCapAct-Small"))
        verdict("HMG is more data-efficient than training from scratch on Small",
                f"mean length HMG {mean['HMG']:.2f} s vs MoCapAct-Small {mean['MoCapAct-Small']:.2f} s",
                f"{p:.3g}", mean["HMG"] > mean["MoCapAct-Small"] and p < 0.05)
    if {"HMG-quarter", "HMG-half", "MoCapAct-Small", "MoCapAct-Large"} <= set(present):
        lo, hi = mean["MoCapAct-Small"], mean["MoCapAct-Large"]
        between = all(lo < mean[n] < hi for n in ("HMG-quarter", "HMG-half"))
        verdict("HMG on ¼ and ½ of Small lies between MoCapAct-Small and MoCapAct-Large",
                f"¼ {mean['HMG-quarter']:.2f} s, ½ {mean['HMG-half']:.2f} s; Small {lo:.2f} s, Large {hi:.2f} s",
                "–", between)
    if "MoCapAct-Small" in present:
        beyond = np.mean(seconds("MoCapAct-Small") > 5.0)
        verdict("MoCapAct-Small cannot generate beyond about 5 s",
                f"{beyond:.0%} of its episodes last longer than 5 s", "–", beyond < 0.5)
    if features_model is not None and {"HMG", "MoCapAct-Large"} <= set(present):
        real = pooled(records, "expert", "val")
        scores = M.prediction_scores({n: by_model[n] for n in ("HMG", "MoCapAct-Large")}, real, features_model,
                                     bootstrap=50).set_index("model")
        aligned = M.aligned_displacement({n: by_model[n] for n in ("HMG", "MoCapAct-Large")})
        p_ade = permutation_p(aligned["HMG"][:, 0], aligned["MoCapAct-Large"][:, 0])
        better = all(scores.loc["HMG", k] <= scores.loc["MoCapAct-Large", k] for k in ("FID", "ADE", "FDE"))
        verdict("HMG's FID, ADE and FDE are at least as good as MoCapAct-Large's",
                "FID {:.3g} vs {:.3g}, ADE {:.3g} vs {:.3g}, FDE {:.3g} vs {:.3g}".format(
                    *(scores.loc[m, k] for k in ("FID", "ADE", "FDE") for m in ("HMG", "MoCapAct-Large"))),
                f"ADE: {p_ade:.3g}", better)
        lines += ["", "## Motion prediction scores (validation)", "",
                  "| model | paper FID | ours FID | paper ADE | ours ADE | paper FDE | ours FDE | paper DIV | ours DIV |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for n in ("Real", "HMG", "MoCapAct-Large"):
            pf, pa, pd_, pv = PAPER_SCORES[n]
            row = scores.loc[n]
            fmt = lambda v: "N/A" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.3g}"  # noqa: E731
            lines.append(f"| {n} | {fmt(pf)} | {fmt(row.get('FID', np.nan)) if n != 'Real' else '0'} | {fmt(pa)} | "
                         f"{fmt(row['ADE'])} | {fmt(pd_)} | {fmt(row['FDE'])} | {fmt(pv)} | {fmt(row['DIV'])} |")
        lines.append("")
        lines.append("Our ADE/FDE are in radians over 56 joint angles and our FID is on our own GPT's features: "
                     "the paper does not state its units or feature network, so only the ordering is comparable.")
    text = "\n".join(lines + verdicts) + (
        "\n\nA claim marked *not supported* is one that this run does not support at this scale; with one seed "
        "and a default training recipe that is not calibrated yet, the paper's protocol saturates at the cap here.\n")
    path = directory / "REPORT.md"
    directory.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("REPORT.md.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return text
