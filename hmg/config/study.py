"""The evaluation's and the study's sections (rollout, study, calibration)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from hmg.config.checks import at_least, check_section, counts, distinct, positive, require
from hmg.config.train import STOPPING_FIELDS, TrainConfig
from hmg.mocapact.layout import CONTEXT
from hmg.mocapact.observations import OBSERVATION_SETS


@dataclass(frozen=True)
class RolloutConfig:
    """Motion completion (`params/<scale>.yaml` rollout, then the command line)."""

    episodes_per_clip: int = 4
    """Episodes (prompt start frames) per behaviour."""
    prompt_steps: int = CONTEXT
    """Control steps that the expert drives before the policy takes over."""
    max_steps: int = 500
    """Episode cap in control steps, prompt included (500 = 15 s)."""
    start: str = "random"
    """random (a frame drawn in the clip, MoCapAct's --noalways_init_at_clip_start) or clip_start."""
    dropout: bool = False
    """Dropout on at evaluation (MoCapAct's --nodeterministic)."""
    batch_size: int = 16
    """Episodes stepped in lock-step by one process."""
    noise: float = 0.0
    """Std of the Gaussian noise added to every executed action after the prompt (then clipped)."""
    push: float = 0.0
    """Impulse in N·s on the pelvis, horizontal, spread over the first policy step."""
    seed: int = 0
    """Start frames, pushes and noise are drawn from (seed, clip, episode)."""
    workers: int | str = "auto"
    """Processes over batches of episodes (auto: the cores this process may use); results do not depend on it."""

    def __post_init__(self):
        require(
            *at_least(self, 1, "episodes_per_clip", "batch_size"),
            *counts(self, "workers"),
            *at_least(self, 0, "noise", "push", "seed"),
            (
                0 < self.prompt_steps < self.max_steps,
                f"prompt_steps, max_steps: {self.prompt_steps}, {self.max_steps}, "
                "expected 0 < prompt_steps < max_steps",
            ),
            (self.start in ("random", "clip_start"), f"start: {self.start!r}, expected random or clip_start"),
        )


# The analyses beyond the paper's, each an opt-in of its own (StudyConfig.extras), in the order the study runs them.
EXTRA_ANALYSES = {
    "history": "the history study (notebook 06): the memoryless GPT, MoCapAct-Large's context cut without training, "
    "the copycat measures",
    "contexts": "the context curve's other trained contexts (study.context_lengths: Context-<k>)",
    "reduced_observations": "MoCapAct-Large, the memoryless GPT and HMG trained again on the reduced observation set "
    "(study.reduced_observations)",
    "history_dropout": "MoCapAct-Large trained with history dropout (study.history_dropout)",
    "rival": "IDM-Large, the GPT cloned on an inverse-dynamics model's labels of Large",
    "scaling": "the scaling curve's sizes from scratch other than Small and Large (study.scaling_rollouts)",
}
HISTORY_ARMS = ("contexts", "reduced_observations", "history_dropout")
"""The history study's extra arms: each needs the history study itself."""


@dataclass(frozen=True)
class StudyConfig:
    """`params/<scale>.yaml` study: seeds, training parallelism, and the evaluation protocols."""

    seeds: tuple[int, ...] = (0,)
    """Training seeds of HMG and MoCapAct-Small (the two sides of the data-efficiency claim)."""
    large_seeds: tuple[int, ...] = ()
    """Training seeds of MoCapAct-Large and of IDM-Large, the GPT on Large's pseudo-labels (empty: `seeds`)."""
    pretrain_seeds: tuple[int, ...] = (0,)
    """Pretraining runs; fine-tuning seed s starts from pretrain_seeds[s mod their number], so that HMG's
    interval holds the pretraining's own variance."""
    ablation_seeds: tuple[int, ...] = (0,)
    """Training seeds of every other model: HMG on 1/4 and 1/2 of Small, the memoryless baseline and the
    other sizes of the scaling curve."""
    jobs: int | str = "auto"
    """Training runs at once, each with train.threads torch threads (auto: the cores this process may use);
    a run's numbers do not depend on it."""
    train_prompts: int = 2
    """The paper's protocol: episodes per training behaviour and model (prompt start frames)."""
    val_prompts: int = 2
    """... per validation behaviour and model."""
    pushes: tuple[float, ...] = ()
    """Stress protocol: pelvis impulses (N·s) at the prompt's end; empty: no push protocol."""
    push_seconds: float = 3.0
    """Survival is counted this long after the push."""
    long_seconds: float = 0.0
    """Stress protocol: a long horizon (s, prompt included) with execution noise; 0: none."""
    long_noise: float = 0.1
    """Std of the execution noise of the long-horizon condition."""
    long_splits: tuple[str, ...] = ("val",)
    """Behaviours of the long-horizon condition (its episodes are long: validation behaviours only by default)."""
    curve_prompts: int = 2
    """Closed-loop learning curves: episodes per validation behaviour at each checkpoint of a run."""
    stress_prompts: int = 1
    """Episodes per behaviour in the stress protocols (the pushes: every behaviour)."""
    continuation_seconds: float = 3.0
    """The continuation metric: joint error to the reference over this long after the prompt."""
    gain_windows: int = 256
    """Validation windows of the feedback gains (‖∂a/∂o‖; one backward pass per action dimension), and of the
    history study's gradient shares."""
    offline_windows: int = 2048
    """Validation windows of the history study's offline errors (the same for every model of a set)."""
    scaling_rollouts: tuple[float, ...] = ()
    """The data-scaling curve: rollouts per snippet (start- and random-start ones together) of each
    from-scratch size, nested subsets of Large (Small and Large among them); empty: no curve."""
    finetune_rollouts: tuple[float, ...] = ()
    """... of each size fine-tuned from the one pretraining run (HMG on Small and on its shares)."""
    context_lengths: tuple[int, ...] = ()
    """The context-length curve: contexts of the GPT trained on Large (32 is MoCapAct-Large, 1 the memoryless
    GPT; the others are trained as `Context-<k>`); empty: no curve."""
    context_seeds: tuple[int, ...] = ()
    """Training seeds of the curve's other contexts (empty: ablation_seeds)."""
    context_cuts: tuple[int, ...] = ()
    """MoCapAct-Large evaluated with its context cut to its last k observations, without training."""
    reduced_observations: str | None = None
    """The partial-observability ablation: an observation set (hmg.mocapact.observations, e.g. no_activation)
    on which MoCapAct-Large, the memoryless GPT and HMG (pretraining included) are trained again; null: none."""
    history_dropout: float = 0.0
    """The remedy against copying the past: MoCapAct-Large trained with this history dropout
    (`History-dropout-Large`); 0: none."""
    extras: bool | tuple[str, ...] = True
    """The analyses that the paper does not make (EXTRA_ANALYSES), by name: true all, false none (the paper's
    analyses alone: the default scale's `make`; `make extras` runs them all, `make extras-<name>` one). A history
    arm implies `history`; an arm left out is as if its field were unset (`in_effect`)."""
    scaling_stress: bool = True
    """Every size of the scaling curve through the stress protocol too (False: the curve on the paper's
    protocol alone; the stress protocol still runs on the models that the claims compare)."""

    def __post_init__(self):
        self._name_extras()
        require(
            *(
                (len(v) > 0 and distinct(v) and min(v) >= 0, f"{k}: {v}, expected distinct seeds >= 0")
                for k, v in (
                    ("seeds", self.seeds),
                    ("pretrain_seeds", self.pretrain_seeds),
                    ("ablation_seeds", self.ablation_seeds),
                )
            ),
            (
                distinct(self.large_seeds) and all(s >= 0 for s in self.large_seeds),
                f"large_seeds: {self.large_seeds}, expected distinct seeds >= 0 (or none: seeds)",
            ),
            *at_least(self, 1, "train_prompts", "val_prompts", "stress_prompts", "curve_prompts"),
            *counts(self, "jobs"),
            *(
                (distinct(v) and all(r > 0 for r in v), f"{k}: {v}, expected distinct rollout counts > 0")
                for k, v in (("scaling_rollouts", self.scaling_rollouts), ("finetune_rollouts", self.finetune_rollouts))
            ),
            *positive(self, "push_seconds", "continuation_seconds", "gain_windows", "offline_windows"),
            (
                all(0 < k and CONTEXT % k == 0 for k in (*self.context_lengths, *self.context_cuts)),
                f"context_lengths, context_cuts: {self.context_lengths}, {self.context_cuts}, expected divisors of "
                f"the {CONTEXT}-step windows",
            ),
            (
                distinct(self.context_seeds) and all(s >= 0 for s in self.context_seeds),
                f"context_seeds: {self.context_seeds}, expected distinct seeds >= 0 (or none: ablation_seeds)",
            ),
            (
                self.reduced_observations in (None, *OBSERVATION_SETS) and self.reduced_observations != "full",
                f"reduced_observations: {self.reduced_observations!r}, expected null or a reduced observation set: "
                f"{', '.join(k for k in OBSERVATION_SETS if k != 'full')}",
            ),
            (0 <= self.history_dropout < 1, f"history_dropout: {self.history_dropout}, expected 0 <= p < 1"),
            *at_least(self, 0, "long_noise"),
            (all(p > 0 for p in self.pushes), f"pushes: {self.pushes}, expected impulses > 0"),
            (self.long_seconds >= 0, f"long_seconds: {self.long_seconds}, expected >= 0 (0: no long condition)"),
            (
                len(self.long_splits) > 0 and set(self.long_splits) <= {"train", "val"},
                f"long_splits: {self.long_splits}, expected some of train, val",
            ),
        )

    def _name_extras(self) -> None:
        """`extras` as the tuple of the analyses' names, in EXTRA_ANALYSES' order, `history` added to an arm."""
        names = tuple(EXTRA_ANALYSES) if self.extras is True else () if self.extras is False else self.extras
        unknown = [n for n in names if not (isinstance(n, str) and n in EXTRA_ANALYSES)]
        require(
            (
                not unknown and distinct(names),
                f"extras: {self.extras!r}, expected true, false or distinct names of {', '.join(EXTRA_ANALYSES)}",
            )
        )
        if set(names) & set(HISTORY_ARMS):
            names = (*names, "history")
        object.__setattr__(self, "extras", tuple(n for n in EXTRA_ANALYSES if n in names))

    def includes(self, analysis: str) -> bool:
        """Whether the study runs this analysis beyond the paper's (a name of EXTRA_ANALYSES)."""
        if analysis not in EXTRA_ANALYSES:
            raise ValueError(f"analysis {analysis!r}: expected one of {', '.join(EXTRA_ANALYSES)}")
        return analysis in self.extras

    def in_effect(self) -> StudyConfig:
        """This config as the study runs it: the fields of the history study's parts that `extras` leaves out
        unset (no history study: no context curve, no cuts; no `contexts`: the curve's ends 1 and 32 alone)."""
        history, lengths = self.includes("history"), self.context_lengths
        if not self.includes("contexts"):
            lengths = tuple(k for k in lengths if k in (1, CONTEXT))
        return dataclasses.replace(
            self,
            context_lengths=lengths if history else (),
            context_cuts=self.context_cuts if history else (),
            reduced_observations=self.reduced_observations if self.includes("reduced_observations") else None,
            history_dropout=self.history_dropout if self.includes("history_dropout") else 0.0,
        )


@dataclass(frozen=True)
class CalibrationConfig:
    """`make calibrate`: the sweep that chose the training recipe and the stopping rule (hmg.study.calibrate)."""

    jobs: int | str = "auto"
    """Training runs at once (auto: the cores this process may use)."""
    prompts: int = 2
    """Episodes per training behaviour, run and point (the closed-loop criterion)."""
    points: tuple[dict, ...] = ()
    """Candidates, one training run per seed each: a regime, a data set, and TrainConfig overrides (lr, freeze,
    head_first, ...), and optionally their own `seeds`; fine-tuning points start from the calibration's own
    pretraining run of their seed."""
    seeds: tuple[int, ...] = (100,)
    """Training seeds of every point: ones that the study does not use, so that nothing is chosen on its runs."""
    pretrain_seeds: tuple[int, ...] = ()
    """The calibration's pretraining runs (empty: one per seed); fine-tuning seed seeds[i] starts from
    pretrain_seeds[i mod their number], as HMG's seeds do in the study."""
    watch: dict = dataclasses.field(default_factory=dict)
    """TrainConfig overrides (patience, patience_share, patience_progress, patience_trend, steps) under which
    the calibration's pretraining and from-scratch runs train on past their best, so that the candidate stopping
    rules can be replayed on their validation curves (the fine-tuning candidates train under the scale's own
    rule)."""
    pretrain_watch: dict = dataclasses.field(default_factory=dict)
    """TrainConfig overrides on top of `watch` for the pretraining runs (a lower `steps`: a curve that creeps on
    by a fraction of a percent would otherwise take the whole watch)."""
    stopping: tuple[dict, ...] = ()
    """Candidate stopping rules ({patience, patience_share, patience_progress, patience_trend}), replayed on
    every calibration run's curve."""
    tolerance: float = 0.03
    """The stopping rule's check: a run continued for half as many steps again finds a best validation MSE at
    most this share lower."""

    def __post_init__(self):
        require(
            *at_least(self, 1, "prompts"),
            *counts(self, "jobs"),
            (len(self.seeds) > 0 and distinct(self.seeds), f"seeds: {self.seeds}, expected distinct seeds"),
            (distinct(self.pretrain_seeds), f"pretrain_seeds: {self.pretrain_seeds}, expected distinct seeds"),
            (0 < self.tolerance < 1, f"tolerance: {self.tolerance}, expected a share in (0, 1)"),
        )
        for i, point in enumerate(self.points):
            require(({"regime", "data"} <= set(point), f"points[{i}]: {point}, expected a regime and a data set"))
            seeds = point.get("seeds", self.seeds)
            require(
                (
                    isinstance(seeds, (list, tuple)) and len(seeds) > 0 and distinct(tuple(seeds)),
                    f"points[{i}]: seeds: {seeds!r}, expected distinct seeds",
                )
            )
            check_section(TrainConfig, {k: v for k, v in point.items() if k != "seeds"}, f"points[{i}]")
        check_section(TrainConfig, self.watch, "watch")
        check_section(TrainConfig, self.pretrain_watch, "pretrain_watch")
        for i, rule in enumerate(self.stopping):
            require(
                (
                    set(rule) <= set(STOPPING_FIELDS),
                    f"stopping[{i}]: {rule}, expected {', '.join(STOPPING_FIELDS)}",
                )
            )
            check_section(TrainConfig, rule, f"stopping[{i}]")
