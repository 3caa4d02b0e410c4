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
