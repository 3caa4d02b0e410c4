"""Checkpoints: a run's weights with the configuration that made them, so that a model can be rebuilt
from its file alone (as nanoGPT's do)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from hmg.io import atomic_path
from hmg.learn.model import GPT, GPTConfig


class TrainingError(RuntimeError):
    """A run that cannot start or go on: a missing or mismatched checkpoint, a diverged loss."""


def resolve_checkpoint(path: str | os.PathLike, name: str = "best.pt") -> Path:
    """A checkpoint file, given it or its run directory (then `name` in it)."""
    p = Path(path)
    p = p / name if p.is_dir() else p
    if not p.is_file():
        raise TrainingError(f"{p}: no such checkpoint (expected a run directory with {name}, or a .pt file)")
    return p


# What every checkpoint holds (hmg.learn.train writes them; the optimiser state rides along in last.pt).
CHECKPOINT_KEYS = ("train_config", "model_config", "head", "model")


def load_checkpoint(path: str | os.PathLike) -> dict:
    """A checkpoint's contents; a file that is not one is a TrainingError naming it."""
    path = resolve_checkpoint(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch.load raises what the unpickler or the zip reader met
        raise TrainingError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise TrainingError(f"{path}: checkpoint lacks {missing}, expected the keys {', '.join(CHECKPOINT_KEYS)}")
    return ckpt


def model_from_checkpoint(path: str | os.PathLike) -> GPT:
    """The GPT a checkpoint holds, built from its stored configuration and head."""
    ckpt = load_checkpoint(path)
    try:
        model = GPT(GPTConfig(**ckpt["model_config"]), ckpt["head"])
        model.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, RuntimeError) as e:
        raise TrainingError(f"{resolve_checkpoint(path)}: weights do not fit its model_config: {e}") from None
    return model


def save_checkpoint(path: Path, state: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


# -- snapshots: the weights at log-spaced steps, for the closed-loop learning curves -------------------------
def is_snapshot(cfg, step: int) -> bool:
    """Whether `step` is one of the log-spaced steps snapshot_from · 2^k of a run (its TrainConfig `cfg`)."""
    if cfg.snapshot_from <= 0 or step < cfg.snapshot_from or step % cfg.snapshot_from:
        return False
    ratio = step // cfg.snapshot_from
    return ratio & (ratio - 1) == 0


def snapshot_path(run: Path, step: int) -> Path:
    return run / "snapshots" / f"step-{step}.pt"


def snapshots(run: Path) -> dict[int, Path]:
    """A run's snapshots by step, in order."""
    found = {int(p.stem.removeprefix("step-")): p for p in (run / "snapshots").glob("step-*.pt")}
    return dict(sorted(found.items()))
