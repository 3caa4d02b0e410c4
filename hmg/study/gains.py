"""Step 05: why the stress protocol ranks the models as it does: each policy's feedback gain."""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from hmg.evaluate import inference
from hmg.io import save_table
from hmg.learn.checkpoint import model_from_checkpoint
from hmg.mocapact.cache import WindowDataset, build_cache
from hmg.mocapact.dataset import read_split
from hmg.mocapact.layout import ACT_DIM, GPT_OBSERVABLES
from hmg.study.study import Study


# -- 05 why the stress protocol ranks the models as it does ----------------------------------------------------
def feedback_gains(study: Study, names, seeds=None) -> pd.DataFrame:
    """How strongly each policy's action answers its current observation: the Frobenius norm of
    ∂a_t/∂o_t at the last position of validation windows (the same windows for every model), o in units of
    each dimension's normalisation std, over all of it and per observable group; mean and 95 % interval over
    windows, seeds pooled (`feedback_gains.*`). A policy of higher gain amplifies execution noise more."""
    data_dir = study.paths.dataset("large")
    val = WindowDataset(build_cache(data_dir, study.paths.cache, read_split(data_dir, "val"), 1.0, progress=False))
    idx = np.random.default_rng(0).choice(len(val), min(study.config.gain_windows, len(val)), replace=False)
    obs = torch.from_numpy(val.batch(np.sort(idx))[0])
    offsets = np.cumsum([0, *(d for _, d in GPT_OBSERVABLES)])
    groups = {
        name: slice(start, end)
        for (name, _), start, end in zip(GPT_OBSERVABLES, offsets, offsets[1:])
        if name in ("joints_pos", "joints_vel")
    }
    rows = []
    for name in names:
        per_window = []
        for seed in study.seeds_of(name, seeds):
            model = model_from_checkpoint(study.run_dir(study.models[name], seed)).eval()
            x = obs.clone().requires_grad_(True)
            actions = model.forward_last(x[:, -model.config.block_size :])
            jacobian = torch.stack(
                [torch.autograd.grad(actions[:, i].sum(), x, retain_graph=True)[0][:, -1] for i in range(ACT_DIM)], 1
            )  # (windows, actions, observation dims): each window's action depends on its own observations only
            jacobian = jacobian * torch.sqrt(model.obs_var + 1e-8)
            per_window.append(
                np.stack(
                    [jacobian.flatten(1).norm(dim=1).numpy()]
                    + [jacobian[:, :, s].flatten(1).norm(dim=1).numpy() for s in groups.values()],
                    1,
                )
            )
        values = np.concatenate(per_window)
        row = {"model": name, "seeds": len(per_window), "windows": len(values)}
        for j, part in enumerate(["all", *groups]):
            lo, hi = inference.bootstrap_ci(values[:, j])
            row[f"gain ({part})"], row[f"{part} 95% CI"] = float(values[:, j].mean()), f"[{lo:.3g}, {hi:.3g}]"
        rows.append(row)
    table = pd.DataFrame(rows)
    save_table(
        table,
        study.figures,
        "feedback_gains",
        f"Feedback gains, scale `{study.scale}`: ‖∂a_t/∂o_t‖ (Frobenius; o per normalisation std) at the last step of "
        f"{len(obs)} validation windows, over the whole observation and over the joint angles and velocities, "
        "seeds pooled, 95 % interval over windows.",
    )
    return table
