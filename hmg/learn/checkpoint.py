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


def load_checkpoint(path: str | os.PathLike) -> dict:
    return torch.load(resolve_checkpoint(path), map_location="cpu", weights_only=False)


def model_from_checkpoint(path: str | os.PathLike) -> GPT:
    """The GPT a checkpoint holds, built from its stored configuration and head."""
    ckpt = load_checkpoint(path)
    model = GPT(GPTConfig(**ckpt["model_config"]), ckpt["head"])
    model.load_state_dict(ckpt["model"])
    return model


def save_checkpoint(path: Path, state: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
