"""Step 01: the expert data (collected or linked), its tables, the data's fingerprint, and the humanoid's picture."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hmg.config import (
    LOCOMOTION_FAMILIES,
)
from hmg.evaluate.render import Renderer
from hmg.io import save_figure, save_table
from hmg.mocapact import h5
from hmg.mocapact.dataset import describe, read_split, summary
from hmg.mocapact.layout import ACT_DIM, GPT_OBSERVABLES
from hmg.sim import collect
from hmg.sim.clips import family_of
from hmg.sim.expert import build_standing
from hmg.sim.humanoid import Humanoid
from hmg.sim.quality import expert_quality_table
from hmg.study.fingerprint import write_fingerprint
from hmg.study.study import Study


# -- 01 data --------------------------------------------------------------------------------------------
def build_data(study: Study, progress: bool = True) -> pd.DataFrame:
    """Collect (or link) Small and Large; the expert-quality table; the dataset-size table."""
    params, paths = study.params, study.paths
    if params.data.mocapact_dir:
        collect.link_mocapact(params.data.mocapact_dir, paths)
    if study.linked:
        release_expert_quality(study)
    elif params.scale == "paper":
        raise ValueError(
            "the paper scale reads the real MoCapAct data: set data.mocapact_dir in params/paper.yaml, or "
            "link it first (make data SCALE=paper MOCAPACT=DIR, with DIR/small and DIR/large)"
        )
    else:
        expert_quality_table(collect.collect(params.data, paths, progress), paths.figures, params)
        write_fingerprint(paths, paths.figures)  # where another machine's rerun parts from this one
    paper = {"small": 51_780, "large": 517_800}  # MoCapAct: 20 / 200 rollouts x 2589 snippets
    rows = []
    for name in ("small", "large"):
        infos = describe(paths.dataset(name), check_episodes=False)
        s = summary(infos)
        stepping = summary([c for c in infos if family_of(c.clip_id) in LOCOMOTION_FAMILIES])
        rows.append(
            {
                "set": name,
                "clips": s["clips"],
                "stepping clips": stepping["clips"],
                "snippets": s["snippets"],
                "episodes": s["episodes"],
                "transitions": s["transitions"],
                "stepping share of transitions": stepping["transitions"] / max(s["transitions"], 1),
                "32-step windows": s["windows"],
                "paper (MoCapAct) episodes": paper[name],
            }
        )
    table = pd.DataFrame(rows)
    caption = f"Datasets of scale `{params.scale}` beside MoCapAct's."
    if not study.linked:
        d = params.data
        moving = [f for f in d.families if f in LOCOMOTION_FAMILIES]
        still = [f for f in d.families if f not in LOCOMOTION_FAMILIES]
        counts = {f: d.per_family(f) for f in d.families}
        caption += (
            f" The mix: stepping families {_listed(moving, counts)}; in-place families {_listed(still, counts)}"
            f" (training + validation behaviours). Small holds the first {d.small_rollouts} start- and"
            f" {d.small_rollouts} random-start rollouts of each of Large's snippets ({d.large_rollouts} of each),"
            " a nested subset drawn by the same experts with the same noise. MoCapAct's clips are mostly locomotion."
        )
    save_table(table, paths.figures, "datasets", caption)
    return table


def release_expert_quality(study: Study) -> pd.DataFrame:
    """The clip experts' quality as linked MoCapAct data records it (`expert_quality.*`): per split, the
    share of episodes that ended early (tracking error > 0.3) and the mean normalised episode length and
    return of the start- and random-start rollouts (`*_metrics`), where the files hold them."""
    data_dir = study.paths.dataset("large")
    rows = []
    mean = lambda parts: float(np.concatenate(parts).mean()) if parts else float("nan")  # noqa: E731
    for split in ("train", "val"):
        early, lengths, returns = [], {"start_metrics": [], "rsi_metrics": []}, []
        for clip in read_split(data_dir, split):
            path = data_dir / f"{clip}.hdf5"
            with h5.open_clip(path) as f:
                for snippet in h5.snippet_names(f, path):
                    early.append(h5.read(f, path, f"{snippet}/early_termination", (None,), "b", "(S+R,) bool"))
                    for group, parts in lengths.items():
                        for key, into in (("norm_episode_lengths", parts), ("norm_episode_returns", returns)):
                            if f"{snippet}/{group}/{key}" in f:
                                into.append(f[f"{snippet}/{group}/{key}"][()])
        rows.append(
            {
                "split": split,
                "episodes": int(sum(len(e) for e in early)),
                "ended early": mean(early),
                "norm. length, start-rollouts": mean(lengths["start_metrics"]),
                "norm. length, random-start": mean(lengths["rsi_metrics"]),
                "norm. return": mean(returns),
            }
        )
    table = pd.DataFrame(rows)
    caption = (
        f"Expert quality, scale `{study.scale}`, from the Large set's per-snippet metrics (the clip experts' "
        "rollouts with action noise σ = 0.1): ended early = tracking error above 0.3 before the snippet's end; "
        "normalised length and return as MoCapAct defines them (nan: not in the files)."
    )
    save_table(table, study.figures, "expert_quality", caption)
    return table


def _listed(families: list[str], counts: dict) -> str:
    return ", ".join(f"{f} {counts[f][0]} + {counts[f][1]}" for f in families) or "none"


def observables_table(study: Study) -> pd.DataFrame:
    """What the GPT sees and what it outputs (the paper's observation/action table)."""
    rows = [{"kind": "observation", "name": n, "dims": d} for n, d in GPT_OBSERVABLES]
    rows.append({"kind": "action", "name": "position targets of the 56 actuators, in [-1, 1]", "dims": ACT_DIM})
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "observables_actions",
        "The GPT's 206-dim observation (MoCapAct's order) and its 56-dim action.",
    )
    return table


def humanoid_picture(study: Study, width: int = 480, height: int = 480):
    """The CMU humanoid in its standing equilibrium (the paper's Fig. 3)."""
    h = Humanoid()
    standing = build_standing(h, cache_dir=study.paths.clips)
    renderer = Renderer(h, width, height)
    renderer.camera.azimuth, renderer.camera.distance = 160.0, 3.2
    image = renderer.frame(standing.qpos, None, prompted=False)
    renderer.close()
    fig, ax = plt.subplots(figsize=(4, 4))
    ax.imshow(image)
    ax.axis("off")
    ax.set_title("CMU humanoid (dm_control, 56 actuators)", fontsize=9)
    save_figure(fig, study.figures, "humanoid")
    return image
