"""The study's figures (matplotlib), saved as PNG and PDF, atomically."""
from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def save_figure(fig, directory: str | os.PathLike, name: str) -> list[Path]:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for suffix in (".png", ".pdf"):
        path = directory / f"{name}{suffix}"
        tmp = path.with_name(f".{path.stem}.tmp{suffix}")
        fig.savefig(tmp, dpi=150, bbox_inches="tight")
        os.replace(tmp, path)
        out.append(path)
    plt.close(fig)
    return out


def read_log(run_dir: str | os.PathLike) -> list[dict]:
    path = Path(run_dir) / "log.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def learning_curves(runs: dict[str, str | os.PathLike]):
    """Training and validation MSE against step, one panel for pretraining (next observation) and one
    for the action models; `runs` maps a label to a run directory."""
    fig, (obs_ax, act_ax) = plt.subplots(1, 2, figsize=(11, 4))
    for label, run_dir in runs.items():
        log = read_log(run_dir)
        regime = json.loads((Path(run_dir) / "config.json").read_text())["train"]["regime"]
        ax = obs_ax if regime == "pretrain" else act_ax
        line, = ax.plot([l["step"] for l in log], [l["train_mse"] for l in log], alpha=0.5, lw=1)
        val = [(l["step"], l["val_mse"]) for l in log if "val_mse" in l]
        ax.plot(*zip(*val), "o-", color=line.get_color(), ms=3, label=f"{label} (val)")
    for ax, title in ((obs_ax, "pretraining: next-observation MSE (normalised)"),
                      (act_ax, "action MSE (train faint, validation dots)")):
        ax.set(title=title, xlabel="optimiser step", yscale="log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return fig
