"""How good the expert is: clean and noisy 10-s rollouts of each behaviour from its first frame, and the
expert-quality table that decides which families a dataset ships (>= 80 % noisy survival)."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd

from hmg.config import LOCOMOTION_FAMILIES, Params
from hmg.io import save_table
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.seeding import stream
from hmg.sim.expert import SHIPPED_STEPPING_EXPERT
from hmg.sim.humanoid import Humanoid
from hmg.sim.tracking import Tracked, run_episode

QUALITY_SECONDS = 10.0


def quality(h: Humanoid, tracked: Tracked, n_noisy: int, noise: float, seed: int) -> dict:
    """Clean and noisy 10-s rollouts from the clip start (the reference holds its last frame after
    the clip ends); how much of the label is feedback, i.e. depends on the state."""
    n = int(round(QUALITY_SECONDS / CONTROL_TIMESTEP))
    data = h.new_data()
    clean = run_episode(h, tracked, 0, n, 0.0, np.random.default_rng(0), data, stop_on_error=False)
    noisy = [
        run_episode(h, tracked, 0, n, noise, stream(seed, tracked.behaviour.name, 9, i), data, stop_on_error=False)
        for i in range(n_noisy)
    ]
    ff = tracked.expert.ref.ctrl
    feedback = np.concatenate(
        [
            np.abs(ep["mean_actions"] - ff[np.minimum(np.arange(len(ep["mean_actions"])), len(ff) - 1)]).ravel()
            for ep in noisy
        ]
    )
    common = min(len(ep["mean_actions"]) for ep in noisy)
    spread = np.std(np.stack([ep["mean_actions"][:common] for ep in noisy]), axis=0).mean() if n_noisy > 1 else np.nan
    return {
        "clip": tracked.behaviour.name,
        "family": tracked.behaviour.family,
        "resamples": tracked.resamples,
        "scale": tracked.behaviour.scale,
        "clean_survived": clean["survived_steps"] == n,
        "noisy_survived": sum(ep["survived_steps"] == n for ep in noisy),
        "noisy_rollouts": n_noisy,
        "noisy_mean_survival_s": float(np.mean([ep["survived_steps"] for ep in noisy]) * CONTROL_TIMESTEP),
        "feedback_mean_abs": float(feedback.mean()),
        "feedforward_variation": float(np.abs(ff - ff[0]).mean()),
        "leg_spine_feedforward_at_limit": float(
            (np.abs(tracked.expert.ref.act[:, h.leg_or_spine_actuators]) >= 1.0).mean()
        ),
        "label_spread_across_rollouts": float(spread),
    }


def expert_quality_table(
    rows: list[dict],
    directory: str | os.PathLike,
    params: Params,
    name: str = "expert_quality",
    expert: str = "shipped",
) -> pd.DataFrame:
    """Per family: clean and σ-noisy 10-s survival, mean survival, and the feedback share of the label
    (plus the expert's CPU cost where the rows carry it, as the candidates' rows do)."""
    per_clip = pd.DataFrame(rows)
    costs = [c for c in ("build_cpu_s", "rollout_cpu_s_per_10s") if c in per_clip]

    def summary(clips: pd.DataFrame) -> dict:
        return {
            "behaviours": len(clips),
            "clean survival": clips["clean_survived"].mean(),
            "noisy survived": f"{clips['noisy_survived'].sum()}/{clips['noisy_rollouts'].sum()}",
            "noisy survival": clips["noisy_survived"].sum() / clips["noisy_rollouts"].sum(),
            "mean survival (s)": clips["noisy_mean_survival_s"].mean(),
            "mean abs feedback": clips["feedback_mean_abs"].mean(),
            "feed-forward variation": clips["feedforward_variation"].mean(),
            "label spread across rollouts": clips["label_spread_across_rollouts"].mean(),
            "leg/spine feed-forward at limit": clips["leg_spine_feedforward_at_limit"].mean(),
            "resampled": int((clips["resamples"] > 0).sum()),
            **{c: clips[c].mean() for c in costs},
        }

    table = pd.DataFrame(
        [{"family": family, **summary(clips)} for family, clips in per_clip.groupby("family", sort=False)]
        + [{"family": "all", **summary(per_clip)}]
    )
    d = params.data
    present = set(per_clip["family"])
    noisy = str(d.quality_rollouts)  # `make locomotion` measures every family with quality_rollouts
    if not costs and present & set(LOCOMOTION_FAMILIES):
        noisy += f" ({d.locomotion_quality_rollouts} per locomotion behaviour)"
    caption = (
        f"Expert quality, scale `{params.scale}`: 10-s rollouts from each behaviour's first frame, "
        f"1 clean and {noisy} with action noise σ = {d.noise} per behaviour "
        "(fallen: head below 1.2 m or a non-foot body on the floor). mean abs feedback is the mean "
        "|label − feed-forward|; feed-forward variation is its mean |change| from the first "
        "frame; label spread is the std of the clean label across noisy rollouts at equal t; leg/spine "
        "feed-forward at limit is the share of the reference's leg and spine activations clipped "
        "to ±1 (where a servo cannot exert the torque that the reference's inverse dynamics asks for). "
        "Target: ≥ 95 % noisy survival overall, every family ≥ 80 %."
    )
    if costs:
        caption += (
            " Measured without writing a dataset (`make locomotion`): experts built without "
            "resampling; CPU seconds to build one behaviour's expert and per 10-s rollout (targets "
            "≤ 60 s and ≤ 0.5 s)."
        )
    stepping = [f for f in SHIPPED_STEPPING_EXPERT if f in present]
    if expert == "shipped" and stepping:
        caption += (
            " Stepping experts: "
            + ", ".join(f"{f} `{SHIPPED_STEPPING_EXPERT[f]}`" for f in stepping)
            + " (hmg.sim.expert.SHIPPED_STEPPING_EXPERT)."
        )
    elif expert != "shipped":
        caption += f" Stepping expert `{expert}` (hmg.sim.expert.STEPPING_EXPERTS) on every family."
    save_table(table, directory, name, caption)
    save_table(
        per_clip,
        directory,
        f"{name}_per_clip",
        f"Expert quality per behaviour, scale `{params.scale}`"
        + (" (measured without writing a dataset)." if costs else "."),
    )
    return table
