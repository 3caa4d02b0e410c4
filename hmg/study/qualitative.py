"""Step 07: filmstrips and videos of the models beside the reference."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from hmg.evaluate.render import Renderer, reference_qpos, save_video
from hmg.io import save_figure
from hmg.mocapact.dataset import read_split
from hmg.mocapact.layout import CONTEXT, CONTROL_TIMESTEP
from hmg.paths import project_path
from hmg.sim.humanoid import Humanoid
from hmg.study.evaluation import pooled
from hmg.study.study import Study


# -- 07 qualitative ---------------------------------------------------------------------------------------------
def qualitative_groups(study: Study) -> list[str]:
    """What 08_qualitative renders: three in-place and three stepping families of the embedded data, or the
    first three validation clips of MoCapAct data (whose clips have no family)."""
    if study.linked:
        return read_split(study.paths.dataset("large"), "val")[:3]
    return ["wave", "squat", "combo", "march", "turn", "walk"]


def qualitative_figure(study: Study, records: dict, group: str, names, n_frames: int = 6, video_every: int = 2):
    """One behaviour of `group` (a family, or a clip), the same episode for each model (one row each), and an
    mp4 per model."""
    by_model = {
        n: {(r["clip"], r["episode"]): r for r in pooled(records, n, "val") if group in (r["family"], r["clip"])}
        for n in names
    }
    common = sorted(set.intersection(*(set(v) for v in by_model.values())))
    if not common:
        print(f"no validation episode of {group!r} at scale {study.scale!r}: skipped")
        return None
    key = common[0]
    h = Humanoid()
    renderer = Renderer(h, 320, 240)
    mocap = study.params.data.mocap_file and project_path(study.params.data.mocap_file)  # the ghost's reference
    horizon = min(len(by_model[n][key]["qpos"]) for n in names)
    times = np.linspace(0, horizon - 1, n_frames).astype(int)
    fig, axes = plt.subplots(len(names), n_frames, figsize=(2.0 * n_frames, 1.7 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        record = by_model[name][key]
        reference = reference_qpos(study.paths.clips, record, h, mocap)
        for col, t in enumerate(times):
            axes[row, col].imshow(
                renderer.frame(record["qpos"][t], None if reference is None else reference[t], t < CONTEXT)
            )
            axes[row, col].set_title(f"{t * CONTROL_TIMESTEP:.1f} s", fontsize=7)
            axes[row, col].set_xticks([]), axes[row, col].set_yticks([])
        axes[row, 0].set_ylabel(name, fontsize=8)
        frames = renderer.episode(record["qpos"], reference, CONTEXT, every=video_every)
        save_video(frames, study.figures / "videos" / f"{group}-{name}.mp4", every=video_every)
    renderer.close()
    fig.suptitle(
        f"{key[0]}, start frame {by_model[names[0]][key]['start']}: red = expert prompt, bronze = policy, "
        "grey = reference",
        fontsize=8,
    )
    fig.subplots_adjust(wspace=0.03, hspace=0.25)
    save_figure(fig, study.figures, f"qualitative_{group}")
    return fig
