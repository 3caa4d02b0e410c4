"""An inverse-dynamics model (IDM): the action of a transition from the observations on either side of it,
(o_t, o_t+1) -> a_t, trained on a set with actions and used to label a set without them (pseudo-labels).

    from hmg import study
    study.pseudo_labels(study.open_study("default"))   # trains it on Small, labels Large (hmg.study.pseudo)

A multilayer perceptron on the two normalised observations (the training set's statistics, stored in the
checkpoint as the GPT stores its own), GELU hidden layers, a linear output, the mean squared error to
`mean_actions` as the GPT's action loss. The network and its recipe are fixed, not tuned: Adam with weight
decay at a constant rate, random batches of transitions drawn from (seed, step), early stopping on the
validation split, the best weights kept. Training takes seconds to minutes, so a killed run starts again
(the same seed gives the same weights) rather than resuming.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm.auto import tqdm

from hmg.io import reclaim_temporaries, write_json, write_text
from hmg.learn.checkpoint import TrainingError, save_checkpoint
from hmg.mocapact.cache import build_cache, normalisation_stats
from hmg.mocapact.dataset import read_split
from hmg.mocapact.layout import ACT_DIM, OBS_DIM

CHECKPOINT = "idm.pt"


@dataclass(frozen=True)
class IDMConfig:
    """The inverse-dynamics model and its training."""

    hidden: int = 512
    """Width of each hidden layer."""
    layers: int = 2
    """Hidden layers (GELU)."""
    lr: float = 1e-3
    """Adam's learning rate, constant."""
    weight_decay: float = 1e-4
    """AdamW's decoupled weight decay."""
    batch_size: int = 256
    """Transitions per optimiser step."""
    steps: int = 20_000
    """Optimiser steps at most (early stopping ends it sooner)."""
    val_interval: int = 200
    """Steps between validations."""
    val_transitions: int = 65_536
    """Validation transitions, a fixed random subset where the split holds more (the release's Small: about
    half a million)."""
    patience: int = 5
    """Validations without a new best before training stops."""
    seed: int = 0
    """Initial weights and batches."""
    threads: int = 1
    """torch threads."""
    obs_var_floor: float = 1e-4
    """Floor of the normalisation variance (a near-constant observation dimension is not blown up)."""

    def __post_init__(self):
        counts = ("hidden", "layers", "batch_size", "steps", "val_interval", "val_transitions", "patience", "threads")
        for name in counts:
            if getattr(self, name) < 1:
                raise ValueError(f"idm {name}: {getattr(self, name)}, expected >= 1")
        if self.lr <= 0 or self.weight_decay < 0 or self.obs_var_floor < 0:
            raise ValueError(f"idm lr, weight_decay, obs_var_floor: {self.lr}, {self.weight_decay}, expected > 0, >= 0")


class InverseDynamics(nn.Module):
    """(o_t, o_t+1) raw GPT observations (..., 206) each -> a_t (..., 56)."""

    def __init__(self, cfg: IDMConfig, mean: np.ndarray, var: np.ndarray):
        super().__init__()
        self.cfg = cfg
        widths = [2 * OBS_DIM] + [cfg.hidden] * cfg.layers
        layers: list[nn.Module] = []
        for a, b in zip(widths, widths[1:]):
            layers += [nn.Linear(a, b), nn.GELU()]
        self.net = nn.Sequential(*layers, nn.Linear(widths[-1], ACT_DIM))
        self.register_buffer("obs_mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.sqrt(torch.as_tensor(np.maximum(var, cfg.obs_var_floor)) + 1e-8).float())

    def forward(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        normalise = lambda x: (x - self.obs_mean) / self.obs_std  # noqa: E731
        return self.net(torch.cat([normalise(obs), normalise(next_obs)], dim=-1))

    @torch.no_grad()
    def label(self, episode: np.ndarray) -> np.ndarray:
        """The actions of an episode's T transitions from its (T+1, 206) observations."""
        obs = torch.from_numpy(np.ascontiguousarray(episode, dtype=np.float32))
        return self.eval()(obs[:-1], obs[1:]).numpy()

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def weights_id(self) -> str:
        """A short hash of the weights and normalisation, what the labels depend on (not the training settings)."""
        h = hashlib.sha256()
        for name, tensor in sorted(self.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.numpy().tobytes())
        return h.hexdigest()[:16]


class Transitions:
    """Every transition (o_t, o_t+1, mean action a_t) of a split's episodes, through the window cache."""

    def __init__(self, data_dir: Path, cache_dir: Path, split: str, progress: bool = False):
        cache = build_cache(data_dir, cache_dir, read_split(data_dir, split), progress=progress)
        index = np.load(cache / "index.npz")
        lengths = index["episode_length"].astype(np.int64)
        episode = np.repeat(np.arange(len(lengths)), lengths)
        steps = np.arange(len(episode)) - np.repeat(np.cumsum(lengths) - lengths, lengths)  # t within its episode
        self.obs_rows = index["episode_obs_offset"][episode].astype(np.int64) + steps
        self.act_rows = index["episode_act_offset"][episode].astype(np.int64) + steps
        self.obs = np.load(cache / "obs.npy", mmap_mode="r")
        self.actions = np.load(cache / "mean_actions.npy", mmap_mode="r")
        if self.obs.shape[1] != OBS_DIM:
            raise TrainingError(f"{cache}: {self.obs.shape[1]} observation columns, expected the full set's {OBS_DIM}")

    def __len__(self) -> int:
        return len(self.obs_rows)

    def batch(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        rows = self.obs_rows[idx]
        return (
            torch.from_numpy(np.asarray(self.obs[rows])),
            torch.from_numpy(np.asarray(self.obs[rows + 1])),
            torch.from_numpy(np.asarray(self.actions[self.act_rows[idx]])),
        )


@torch.no_grad()
def transition_error(model: InverseDynamics, data: Transitions, idx: np.ndarray | None = None) -> float:
    """Mean squared error to the recorded mean actions (the GPT's action MSE) over the transitions `idx`
    (None: every one)."""
    model.eval()
    idx = np.arange(len(data)) if idx is None else idx
    total = 0.0
    for start in range(0, len(idx), 8192):
        obs, next_obs, act = data.batch(idx[start : start + 8192])
        total += float(F.mse_loss(model(obs, next_obs), act, reduction="sum")) / ACT_DIM
    return total / max(len(idx), 1)


def train_idm(cfg: IDMConfig, data_dir: Path, cache_dir: Path, out: Path, progress: bool = True) -> dict:
    """Train on `data_dir`'s training split, stop on its validation split, write `out/idm.pt`, its record and
    its validation log; a finished run's record is returned as it is."""
    out = Path(out)
    reclaim_temporaries(out)
    record_file = out / "record.json"
    if record_file.exists() and (out / CHECKPOINT).exists():
        record = json.loads(record_file.read_text())
        if record.get("config") == asdict(cfg) and record.get("data") == str(data_dir):
            return record
    torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(True)
    started = time.time()
    train, val = (Transitions(data_dir, cache_dir, split, progress) for split in ("train", "val"))
    val_idx = np.sort(np.random.default_rng([cfg.seed, 2**31]).permutation(len(val))[: cfg.val_transitions])
    torch.manual_seed(cfg.seed)
    model = InverseDynamics(cfg, *normalisation_stats(data_dir, cache_dir))
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    best, best_step, best_state, log, step = np.inf, 0, None, [], 0
    bar = tqdm(total=cfg.steps, desc=f"IDM on {data_dir.name}", disable=not progress)
    for step in range(1, cfg.steps + 1):
        model.train()
        idx = np.random.default_rng([cfg.seed, step]).integers(0, len(train), cfg.batch_size)
        obs, next_obs, act = train.batch(idx)
        loss = F.mse_loss(model(obs, next_obs), act)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        bar.update()
        if step % cfg.val_interval and step != cfg.steps:
            continue
        mse = transition_error(model, val, val_idx)
        log.append({"step": step, "train_mse": loss.item(), "val_mse": mse})
        if mse < best:
            best, best_step = mse, step
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        bar.set_postfix(val=f"{mse:.5f}", best=f"{best:.5f}")
        if step - best_step >= cfg.patience * cfg.val_interval:
            break
    bar.close()
    if best_state is None or not np.isfinite(best):
        raise TrainingError(f"{out}: the IDM's validation error is {best}, expected a finite value")
    save_checkpoint(out / CHECKPOINT, {"config": asdict(cfg), "model": best_state})
    write_text(out / "log.jsonl", "".join(json.dumps(e) + "\n" for e in log))
    record = {
        "config": asdict(cfg),
        "data": str(data_dir),
        "train_transitions": len(train),
        "val_transitions": len(val_idx),
        "parameters": model.n_params(),
        "steps": step,
        "best_step": best_step,
        "best_val_mse": best,
        "stopped": "patience" if step < cfg.steps else "cap",
        "wall_s": time.time() - started,
    }
    write_json(record_file, record, indent=2)
    return record


def load_idm(run_dir: str | Path) -> InverseDynamics:
    """The IDM a run directory holds, in evaluation mode."""
    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        raise TrainingError(f"{path}: no such checkpoint, expected an IDM run directory (hmg.learn.idm.train_idm)")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    state = ckpt["model"]
    model = InverseDynamics(IDMConfig(**ckpt["config"]), state["obs_mean"].numpy(), np.zeros(OBS_DIM))
    model.load_state_dict(state)
    return model.eval()
