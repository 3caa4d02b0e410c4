"""MoCapAct's GPT (the 2020 minGPT design) with an observation head for pretraining and an action head
for control.

    python -m hmg model --preset paper --head action    # parameters: 56931072

The maths is MoCapAct's: a linear input stem (206 -> d), learned positions initialised to zero, pre-LN
blocks (causal self-attention with separate key/query/value projections, exact-GELU MLP), a final
LayerNorm and a bias-free head; weights N(0, 0.02), biases 0. Attention runs through
`scaled_dot_product_attention`, which computes the same masked softmax faster. Observations are
normalised inside the model, (x - mean) / sqrt(var + 1e-8), with the training set's statistics stored
as buffers, so a checkpoint carries them with its weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from hmg.mocapact import observations as obs_sets
from hmg.mocapact.layout import ACT_DIM, CONTEXT, OBS_DIM

HEADS = {"observation": OBS_DIM, "action": ACT_DIM}


@dataclass(frozen=True)
class GPTConfig:
    n_layer: int = 4
    n_head: int = 4
    n_embd: int = 128
    block_size: int = CONTEXT
    dropout: float = 0.0
    """Embedding, attention and residual dropout (MoCapAct: 0.1 for all three)."""
    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM
    observations: str = obs_sets.FULL
    """The observation set it reads (hmg.mocapact.observations); obs_dim is its size."""

    def __post_init__(self):
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd={self.n_embd} is not divisible by n_head={self.n_head}")
        obs_sets.require_set(self.observations, "model observations")
        if self.obs_dim != obs_sets.dim(self.observations):
            raise ValueError(
                f"obs_dim={self.obs_dim}, but the observation set {self.observations!r} has "
                f"{obs_sets.dim(self.observations)} dims"
            )

    def n_params(self, head: str) -> int:
        """MoCapAct's count: L(12 d² + 13 d) + (O + 1) d + T d + 2 d + d · outputs."""
        d, L = self.n_embd, self.n_layer
        return (
            L * (12 * d * d + 13 * d) + (self.obs_dim + 1) * d + self.block_size * d + 2 * d + d * head_dim(self, head)
        )


PRESETS = {
    "nano": GPTConfig(n_layer=2, n_head=2, n_embd=32),
    "tiny": GPTConfig(n_layer=4, n_head=4, n_embd=64),
    "micro": GPTConfig(n_layer=4, n_head=4, n_embd=128),
    "mini": GPTConfig(n_layer=6, n_head=6, n_embd=192),
    "paper": GPTConfig(n_layer=8, n_head=8, n_embd=768, dropout=0.1),  # MoCapAct's used config
}


def preset(name: str, **overrides) -> GPTConfig:
    """A preset's shape with `overrides` (an `observations` set brings its obs_dim)."""
    if name not in PRESETS:
        raise ValueError(f"unknown GPT preset {name!r}; expected one of {sorted(PRESETS)}")
    if "observations" in overrides:
        overrides.setdefault("obs_dim", obs_sets.dim(overrides["observations"]))
    return replace(PRESETS[name], **overrides)


def head_dim(config: GPTConfig, head: str) -> int:
    if head not in HEADS:
        raise ValueError(f"unknown head {head!r}; expected one of {sorted(HEADS)}")
    return config.obs_dim if head == "observation" else config.act_dim


class CausalSelfAttention(nn.Module):
    def __init__(self, c: GPTConfig):
        super().__init__()
        self.key = nn.Linear(c.n_embd, c.n_embd)
        self.query = nn.Linear(c.n_embd, c.n_embd)
        self.value = nn.Linear(c.n_embd, c.n_embd)
        self.proj = nn.Linear(c.n_embd, c.n_embd)
        self.attn_pdrop = c.dropout
        self.resid_drop = nn.Dropout(c.dropout)
        self.n_head = c.n_head

    def forward(self, x: torch.Tensor, last_only: bool = False, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Causal self-attention; with `last_only`, only the last position's output (its query sees
        every key, so no mask is needed); `mask` (B, 1, T, T), True where a query may attend, replaces
        the causal one."""
        B, T, C = x.shape
        shape = (B, T, self.n_head, C // self.n_head)
        k = self.key(x).view(shape).transpose(1, 2)
        v = self.value(x).view(shape).transpose(1, 2)
        if last_only:
            x, T = x[:, -1:], 1
        q = self.query(x).view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        y = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=mask,
            is_causal=not last_only and mask is None,
            dropout_p=self.attn_pdrop if self.training else 0.0,
        )
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, T, C)))


class Block(nn.Module):
    def __init__(self, c: GPTConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(c.n_embd)
        self.ln2 = nn.LayerNorm(c.n_embd)
        self.attn = CausalSelfAttention(c)
        self.mlp = nn.Sequential(
            nn.Linear(c.n_embd, 4 * c.n_embd), nn.GELU(), nn.Linear(4 * c.n_embd, c.n_embd), nn.Dropout(c.dropout)
        )

    def forward(self, x: torch.Tensor, last_only: bool = False, mask: torch.Tensor | None = None) -> torch.Tensor:
        y = self.attn(self.ln1(x), last_only, mask)
        x = (x[:, -1:] if last_only else x) + y
        return x + self.mlp(self.ln2(x))


def history_mask(memoryless: torch.Tensor) -> torch.Tensor:
    """The attention mask (B, 1, T, T) of causal attention in which the positions where `memoryless`
    (B, T) is True see only themselves."""
    T = memoryless.shape[1]
    causal = torch.ones(T, T, dtype=torch.bool, device=memoryless.device).tril()
    own = torch.eye(T, dtype=torch.bool, device=memoryless.device)
    return (causal & (~memoryless[:, :, None] | own)).unsqueeze(1)


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


class GPT(nn.Module):
    """Maps raw observations (B, T, 206) to the head's outputs (B, T, 206 or 56)."""

    def __init__(self, config: GPTConfig, head: str = "action"):
        super().__init__()
        self.config, self.head_kind = config, head
        c = config
        self.register_buffer("obs_mean", torch.zeros(c.obs_dim))
        self.register_buffer("obs_var", torch.ones(c.obs_dim))
        self.tok_emb = nn.Linear(c.obs_dim, c.n_embd)
        self.pos_emb = nn.Parameter(torch.zeros(1, c.block_size, c.n_embd))  # zero-initialised, as MoCapAct
        self.drop = nn.Dropout(c.dropout)
        self.blocks = nn.Sequential(*[Block(c) for _ in range(c.n_layer)])
        self.ln_f = nn.LayerNorm(c.n_embd)
        self.head = nn.Linear(c.n_embd, head_dim(c, head), bias=False)
        self.apply(_init_weights)

    def set_normalisation(self, mean, var) -> None:
        self.obs_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.obs_var.copy_(torch.as_tensor(var, dtype=torch.float32))

    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / torch.sqrt(self.obs_var + 1e-8)

    def trunk(self, obs: torch.Tensor, upto: int | None = None, memoryless: torch.Tensor | None = None) -> torch.Tensor:
        """Hidden states after `upto` blocks (all of them, then ln_f, when None). `memoryless` (B, T) bool:
        those positions attend to their own observation only (history dropout)."""
        T = obs.shape[1]
        if T > self.config.block_size:
            raise ValueError(f"context of {T} steps exceeds block_size {self.config.block_size}")
        x = self.drop(self.tok_emb(self.normalise(obs)) + self.pos_emb[:, :T])
        mask = None if memoryless is None else history_mask(memoryless)
        for block in self.blocks if upto is None else self.blocks[:upto]:
            x = block(x, mask=mask)
        return x if upto is not None else self.ln_f(x)

    def forward(self, obs: torch.Tensor, memoryless: torch.Tensor | None = None) -> torch.Tensor:
        squeeze = obs.dim() == 2
        if squeeze:
            obs = obs.unsqueeze(1)
        out = self.head(self.trunk(obs, memoryless=memoryless))
        return out.squeeze(1) if squeeze else out

    def forward_last(self, obs: torch.Tensor) -> torch.Tensor:
        """The head's output at the last position only, (B, out): what a policy needs each control
        step. The last block runs for that position alone, which saves a fraction 1/n_layer of the work."""
        T = obs.shape[1]
        if T > self.config.block_size:
            raise ValueError(f"context of {T} steps exceeds block_size {self.config.block_size}")
        x = self.drop(self.tok_emb(self.normalise(obs)) + self.pos_emb[:, :T])
        x = self.blocks[-1](self.blocks[:-1](x), last_only=True)
        return self.head(self.ln_f(x))[:, 0]

    def swap_head(self, head: str) -> None:
        """Keep the trunk; a freshly initialised head of the other kind (pretraining -> control)."""
        new = nn.Linear(self.config.n_embd, head_dim(self.config, head), bias=False)
        _init_weights(new)
        self.head = new.to(self.tok_emb.weight.device)
        self.head_kind = head

    def freeze(self, mode: str) -> None:
        """`none`, `trunk` (train only the head) or `all-but-last-K` (train the last K blocks, ln_f
        and the head)."""
        for p in self.parameters():
            p.requires_grad_(True)
        if mode == "none":
            return
        if mode == "trunk":
            trainable = [self.head]
        elif mode.startswith("all-but-last-") and mode.rsplit("-", 1)[1].isdigit():
            k = int(mode.rsplit("-", 1)[1])
            if not 0 <= k <= self.config.n_layer:
                raise ValueError(f"freeze={mode!r}: K must be in 0..{self.config.n_layer}")
            trainable = [self.head, self.ln_f, *list(self.blocks)[self.config.n_layer - k :]]
        else:
            raise ValueError(f"unknown freeze mode {mode!r}; expected none, trunk or all-but-last-K")
        for p in self.parameters():
            p.requires_grad_(False)
        for m in trainable:
            for p in m.parameters():
                p.requires_grad_(True)

    def optimizer(self, lr: float, weight_decay: float, betas: tuple[float, float]) -> torch.optim.AdamW:
        """MoCapAct's groups: weight decay on Linear weights only; not on biases, LayerNorm or pos_emb."""
        decay, no_decay = [], []
        for module in self.modules():
            for name, p in module.named_parameters(recurse=False):
                if not p.requires_grad:
                    continue
                (decay if isinstance(module, nn.Linear) and name == "weight" else no_decay).append(p)
        groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
        return torch.optim.AdamW(groups, lr=lr, betas=betas)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def architecture(self) -> dict:
        """The head and the configuration, as a run's config.json records them."""
        return {"head": self.head_kind, **asdict(self.config)}
