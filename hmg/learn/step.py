"""What a training run repeats: one optimisation step on a batch that is a function of (seed, step), the
learning rate at a step, the loss of each regime, and a validation on fixed windows; and the process group
of a data-parallel run. The run around them (checkpoints, resuming, stopping) is hmg.learn.train.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F

from hmg.config import TrainConfig
from hmg.learn.model import GPT
from hmg.mocapact.cache import WindowDataset

GAUSSIAN_STD = 0.1  # MoCapAct's fixed policy std


# -- distributed ---------------------------------------------------------------------------------
@dataclass
class World:
    rank: int = 0
    size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_world() -> World:
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) == 1:
        return World(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if cuda else "gloo")
    rank, size = dist.get_rank(), dist.get_world_size()
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}") if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    return World(rank, size, device)


def learning_rate(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return cfg.lr
    progress = min((step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1), 1.0)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def batch_indices(cfg: TrainConfig, step: int, n: int, world: World) -> np.ndarray:
    """This process's share of the global batch of `step` (the same global batch for any world size)."""
    if cfg.batch_size % world.size:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by {world.size} processes")
    global_batch = np.random.default_rng([cfg.seed, step]).integers(0, n, cfg.batch_size)
    return global_batch[world.rank :: world.size]


def loss_fn(
    forward, normalise, cfg: TrainConfig, obs: torch.Tensor, target: torch.Tensor, memoryless=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(training loss, mean squared error). `forward` is the model or its DDP wrapper (which
    synchronises gradients only through its own call); pretraining targets are normalised; `memoryless`
    (B, 32) bool: the positions whose history is dropped (`history_positions`)."""
    pred = window_predictions(forward, cfg, obs, memoryless)
    if cfg.regime == "pretrain":
        target = normalise(target)
    mse = F.mse_loss(pred, target)
    if cfg.loss == "gaussian_nll":
        nll = 0.5 * ((target - pred) / GAUSSIAN_STD) ** 2 + math.log(GAUSSIAN_STD) + 0.5 * math.log(2 * math.pi)
        return nll.sum(), mse
    return mse, mse


def window_predictions(forward, cfg: TrainConfig, obs: torch.Tensor, memoryless=None) -> torch.Tensor:
    """The predictions at every position of (B, 32, obs) windows as training makes them, (B, 32, out);
    with a shorter context the model sees the windows' consecutive pieces of that length."""
    if cfg.context is None:
        return forward(obs, memoryless=memoryless).float()
    pieces = obs.reshape(-1, cfg.context, obs.shape[-1])
    pred = forward(pieces, memoryless=None if memoryless is None else memoryless.reshape(-1, cfg.context)).float()
    return pred.reshape(*obs.shape[:2], pred.shape[-1])


def history_positions(cfg: TrainConfig, obs: torch.Tensor) -> torch.Tensor | None:
    """History dropout: the training positions that see only their own observation, each with probability
    `history_dropout` (drawn from torch's generator, which the loop seeds by step); None when off."""
    if not cfg.history_dropout:
        return None
    return torch.rand(obs.shape[:2], device=obs.device) < cfg.history_dropout


class NonFiniteLoss(ArithmeticError):
    """A step's loss is NaN or infinite; raised before the optimiser touches the weights."""

    def __init__(self, loss: float):
        super().__init__(f"loss is {loss}")
        self.loss = loss


def mixed_precision(device: torch.device, bf16: bool | None = None) -> torch.autocast:
    """The autocast that runs train under: bf16 on CUDA, off elsewhere (`bf16` overrides)."""
    enabled = device.type == "cuda" if bf16 is None else bf16
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


def train_step(
    net,
    model: GPT,
    optimizer: torch.optim.Optimizer,
    cfg: TrainConfig,
    obs: torch.Tensor,
    target: torch.Tensor,
    autocast: torch.autocast,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One optimiser step on a batch, as every run takes it: the loss under `autocast`, a finite-loss
    check (a host sync), then backward, gradient clipping at `cfg.grad_clip` and the update.
    `net` is what runs the forward (the model, its DDP wrapper or its compiled form); `model` holds
    the parameters. Returns (training loss, mean squared error)."""
    with autocast:
        loss, mse = loss_fn(net, model.normalise, cfg, obs, target, history_positions(cfg, obs))
    if not torch.isfinite(loss):
        raise NonFiniteLoss(loss.item())
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    return loss, mse


@torch.no_grad()
def validate(model: GPT, cfg: TrainConfig, val: WindowDataset, world: World) -> float:
    model.eval()
    n = min(cfg.val_windows, len(val))
    idx = np.random.default_rng([cfg.seed, 2**31]).choice(len(val), n, replace=False)
    total = 0.0
    for start in range(0, n, 256):
        obs, target = (torch.from_numpy(a).to(world.device) for a in val.batch(idx[start : start + 256]))
        total += loss_fn(model, model.normalise, cfg, obs, target)[1].item() * len(obs)
    model.train()
    return total / n
