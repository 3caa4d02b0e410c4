"""One training run's section (train): TrainConfig, the regimes, and the paper's budget rule."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from hmg.config.checks import at_least, positive, require
from hmg.mocapact.layout import CONTEXT
from hmg.mocapact.observations import OBSERVATION_SETS

# GPT sizes (hmg.learn.model.PRESETS holds their shapes; a test keeps the two lists equal).
GPT_PRESETS = ("nano", "tiny", "micro", "mini", "paper")


REGIMES = ("pretrain", "finetune", "scratch")


STOPPING_FIELDS = ("patience", "patience_share", "patience_progress", "patience_trend")
"""The TrainConfig fields that make a run's stopping rule (hmg.learn.stopping.StoppingRule.of)."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run (`params/<scale>.yaml` train.common, then train.<regime>, then the command line)."""

    regime: str = "scratch"
    """pretrain (observations -> next observation), finetune (from --init, new action head) or scratch."""
    data: str = "large"
    """A dataset of the scale (`small`, `large`) or a path to a MoCapAct-layout directory."""
    fraction: float = 1.0
    """Share of the rollouts per snippet (the dataset-size ablation: 0.25, 0.5, 1)."""
    init: str | None = None
    """finetune: the pretraining run directory or checkpoint file."""
    preset: str = "micro"
    """GPT size: nano, tiny, micro, mini or paper (hmg.learn.model.PRESETS)."""
    dropout: float | None = None
    """Overrides the preset's dropout (MoCapAct: 0.1)."""
    context: int | None = None
    """Overrides the preset's block size; 1 is the memoryless baseline (each window is cut into
    single observations, so the same data and network see no history)."""
    observations: str = "full"
    """The observation set the model reads (hmg.mocapact.observations): full (MoCapAct's 206 dims),
    no_activation (without actuator_activation, the filtered past actions) or robot (what a real humanoid
    measures); recorded in the checkpoint and the window cache's key."""
    history_dropout: float = 0.0
    """Probability that a training position sees only its own observation, its past masked out of
    attention (history dropout, against copying the past); 0: off. Validation and control see the history."""
    freeze: str = "none"
    """finetune: none, trunk, or all-but-last-K."""
    head_first: int = 0
    """finetune: the first this many steps train the new head alone, the trunk frozen, then every weight
    `freeze` leaves free (LP-FT: linear probing, then fine-tuning); 0: `freeze` from the first step."""
    loss: str = "mse"
    """mse (mean) or gaussian_nll (MoCapAct: fixed σ = 0.1, summed over batch, time and action dims)."""
    steps: int = 2000
    """Optimiser steps."""
    batch_size: int = 64
    """Global batch (split over DDP processes)."""
    lr: float = 1e-3
    """Peak learning rate of AdamW."""
    schedule: str = "cosine"
    """cosine (linear warm-up, then cosine to min_lr_ratio · lr over `steps`) or constant (linear warm-up,
    then lr: the schedule of a run that stops early; MoCapAct's, with warmup 0)."""
    warmup: int = 100
    """Steps of linear warm-up."""
    min_lr_ratio: float = 0.1
    """The cosine schedule ends at this share of lr."""
    weight_decay: float = 0.1
    """AdamW weight decay, on Linear weights only."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    grad_clip: float = 1.0
    """Gradient norm clip."""
    upsample: bool = False
    """MoCapAct's clip-length up-sampling of training windows."""
    obs_var_floor: float = 0.0
    """Lower bound on the normalisation variance (0: MoCapAct's (x - μ)/sqrt(var + 1e-8))."""
    val_interval: int = 200
    """Steps between validations (and best.pt updates)."""
    patience: int = 0
    """Early stopping: the run stops after this many validations without a new best validation MSE
    (`steps` is then the cap); 0: it trains all `steps`."""
    patience_share: float = 0.0
    """Early stopping on a long run: the run also waits at least this share of its best validation's step
    (0.25: a best at step 4000 waits 1000 steps), so that it does not stop on a bump (hmg.learn.stopping)."""
    patience_progress: float = 0.0
    """Early stopping on a long run: the run also waits until its best validation MSE has fallen by less than
    this share over the last third of its steps (0.01: 1 %), so that it stops once its trend has flattened,
    not on a bump (hmg.learn.stopping)."""
    patience_trend: float = 0.0
    """Early stopping on a long run: the run also waits until a straight line through its validation MSE
    against log(step), fitted on the last half of its steps, predicts a fall of less than this share of its
    best by 1.5 x its steps (0.03: 3 %, the calibration's check), so that it stops once going on would gain
    less than that (hmg.learn.stopping)."""
    snapshot_from: int = 0
    """Keep the weights at log-spaced steps, snapshot_from · 2^k up to the run's last step
    (snapshots/step-<s>.pt, each validated): the closed-loop learning curves; 0: none."""
    val_windows: int = 2048
    """Validation windows drawn once per run (a fixed subset)."""
    checkpoint_interval: int = 500
    """Steps between last.pt checkpoints (what a killed run resumes from)."""
    log_interval: int = 20
    """Steps between log.jsonl lines."""
    seed: int = 0
    """Initial weights, batches and dropout follow it."""
    threads: int = 1
    """torch threads per process."""
    compile: bool = False
    """torch.compile the model (off on CPU by default)."""

    def __post_init__(self):
        require(
            (self.regime in REGIMES, f"regime: {self.regime!r}, expected one of {', '.join(REGIMES)}"),
            (bool(self.data), "data: empty, expected small, large or a directory"),
            (0 < self.fraction <= 1, f"fraction: {self.fraction}, expected 0 < fraction <= 1"),
            (self.preset in GPT_PRESETS, f"preset: {self.preset!r}, expected one of {', '.join(GPT_PRESETS)}"),
            (self.dropout is None or 0 <= self.dropout < 1, f"dropout: {self.dropout}, expected 0 <= dropout < 1"),
            (
                self.context is None or (self.context > 0 and CONTEXT % self.context == 0),
                f"context: {self.context}, expected a divisor of the {CONTEXT}-step windows",
            ),
            (
                self.observations in OBSERVATION_SETS,
                f"observations: {self.observations!r}, expected an observation set: {', '.join(OBSERVATION_SETS)}",
            ),
            (
                0 <= self.history_dropout < 1,
                f"history_dropout: {self.history_dropout}, expected 0 <= history_dropout < 1",
            ),
            (
                re.fullmatch(r"none|trunk|all-but-last-\d+", self.freeze) is not None,
                f"freeze: {self.freeze!r}, expected none, trunk or all-but-last-K",
            ),
            (self.loss in ("mse", "gaussian_nll"), f"loss: {self.loss!r}, expected mse or gaussian_nll"),
            (self.schedule in ("cosine", "constant"), f"schedule: {self.schedule!r}, expected cosine or constant"),
            *positive(self, "steps", "batch_size", "lr", "grad_clip"),
            *positive(self, "val_interval", "val_windows", "checkpoint_interval", "log_interval"),
            *at_least(self, 0, "warmup", "weight_decay", "obs_var_floor", "seed", "patience", "snapshot_from"),
            *at_least(self, 0, "patience_share", "patience_progress", "patience_trend", "head_first"),
            *at_least(self, 1, "threads"),
            (0 <= self.min_lr_ratio <= 1, f"min_lr_ratio: {self.min_lr_ratio}, expected 0 <= ratio <= 1"),
            (all(0 <= b < 1 for b in self.betas), f"betas: {self.betas}, expected two values in [0, 1)"),
            (self.regime != "finetune" or bool(self.init), "init: missing, finetune needs --init (a pretraining run)"),
            (self.regime == "finetune" or self.freeze == "none", f"freeze: {self.freeze!r} applies to finetune only"),
            (
                self.regime == "finetune" or not self.head_first,
                f"head_first: {self.head_first} applies to finetune only",
            ),
            (self.regime != "pretrain" or self.loss == "mse", f"loss: {self.loss!r}, pretraining uses mse"),
            (self.regime != "finetune" or self.context is None, "context: finetune keeps the pretrained context"),
        )

    @property
    def head(self) -> str:
        return "observation" if self.regime == "pretrain" else "action"

    @property
    def name(self) -> str:
        """The run directory's name."""
        return run_name(
            self.regime, self.data, self.fraction, self.context, self.seed, self.observations, self.history_dropout
        )


def run_name(
    regime: str,
    data: str,
    fraction: float = 1.0,
    context: int | None = None,
    seed: int = 0,
    observations: str = "full",
    history_dropout: float = 0.0,
) -> str:
    """A run directory's name, e.g. finetune-small-f0.25-s0, scratch-large-c1-s0, or
    scratch-large-ono_activation-s0 (another observation set), scratch-large-hd0.5-s0 (history dropout)."""
    frac = "" if fraction == 1 else f"-f{fraction:g}"
    ctx = "" if context is None else f"-c{context}"
    obs = "" if observations == "full" else f"-o{observations}"
    drop = "" if history_dropout == 0 else f"-hd{history_dropout:g}"
    return f"{regime}-{Path(data).name}{frac}{ctx}{obs}{drop}-s{seed}"


# small_data: the settings of every run whose action data is Small or a share of it (HMG and MoCapAct-Small,
# on all of Small or a share): early stopping, with its own step cap, where train.budget sets the others'.
TRAIN_SECTIONS = ("common", *REGIMES, "small_data")
# The paper's budget rule (its Table 1): pretraining and both from-scratch baselines take the same N
# optimiser steps (2 M), fine-tuning N/5 (400 K). train.budget sets N for a scale.
BUDGET_DIVISOR = {"pretrain": 1, "scratch": 1, "finetune": 5}


def budget_steps(budget: int, regime: str) -> int:
    """A regime's optimiser steps under the budget rule."""
    return max(1, budget // BUDGET_DIVISOR[regime])
