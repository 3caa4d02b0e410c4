"""The study of one scale: its parameters, loaded once, its run directories, and the models it trains
(name -> regime, data, fraction, context). Every step takes a `Study`."""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from pathlib import Path

from hmg.config import (
    EXTRA_ANALYSES,
    Params,
    RolloutConfig,
    StudyConfig,
    TrainConfig,
    load_params,
    run_name,
)
from hmg.evaluate.rollout import plan_release
from hmg.io import reclaim_temporaries
from hmg.mocapact import h5
from hmg.mocapact.dataset import clip_files, clip_frames, read_split
from hmg.mocapact.layout import CONTEXT
from hmg.paths import MissingStep, RunPaths, shown
from hmg.sim import collect


# The paper's models and ours: name -> how it is trained (hmg.learn.train's regime, data, fraction, context).
@dataclass(frozen=True)
class ModelSpec:
    regime: str
    data: str
    fraction: float = 1.0
    context: int | None = None
    """1: the memoryless baseline (the same GPT, one observation of context)."""
    observations: str = "full"
    """The observation set (hmg.mocapact.observations)."""
    history_dropout: float = 0.0
    """History dropout in training (TrainConfig.history_dropout)."""


PSEUDO_LABELLED = "idm-labelled-large"
"""The dataset of Large's observations with an inverse-dynamics model's actions (hmg.study.pseudo), not the expert's."""
RIVAL = "IDM-Large"
"""The GPT cloned on PSEUDO_LABELLED: the rival use of Large's observations."""

MODELS = {
    "HMG": ModelSpec("finetune", "small"),
    "MoCapAct-Large": ModelSpec("scratch", "large"),
    "MoCapAct-Small": ModelSpec("scratch", "small"),
    "HMG-quarter": ModelSpec("finetune", "small", 0.25),
    "HMG-half": ModelSpec("finetune", "small", 0.5),
    "Memoryless-Large": ModelSpec("scratch", "large", context=1),
    RIVAL: ModelSpec("scratch", PSEUDO_LABELLED),
}
MAIN = ("HMG", "MoCapAct-Large", "MoCapAct-Small")
PRETRAIN = ModelSpec("pretrain", "large")


def pretraining_spec(spec: ModelSpec) -> ModelSpec:
    """The pretraining run that a fine-tuned model starts from: on Large, in the model's observation set."""
    return replace(PRETRAIN, observations=spec.observations)


@functools.lru_cache
def _files_rollouts(data_dir: Path) -> int:
    """S + R of a MoCapAct directory's first clip file, read once per directory (`Study.models` asks often)."""
    first = clip_files(data_dir)[0]
    with h5.open_clip(first) as f:
        return sum(h5.rollout_counts(f, first))


@dataclass(frozen=True)
class Study:
    """One scale's study: its parameters, loaded once, and where its runs and figures live."""

    params: Params
    paths: RunPaths

    @functools.cached_property
    def config(self) -> StudyConfig:
        """The scale's study section as this study runs it (StudyConfig.in_effect: the parts left out unset)."""
        return self.params.study.in_effect()

    @property
    def scale(self) -> str:
        return self.params.scale

    @property
    def figures(self) -> Path:
        return self.paths.figures

    @property
    def models(self) -> dict[str, ModelSpec]:
        """The named models (MODELS), then the scaling curve's other sizes (`Scratch-<r>`, `HMG-<r>`: r
        rollouts per snippet), then the history study's (`history_models`)."""
        out = dict(MODELS)
        for regime, sizes in (("scratch", self.config.scaling_rollouts), ("finetune", self.config.finetune_rollouts)):
            for r in sizes:
                spec = self.sized(regime, r)
                if spec not in out.values():
                    out[f"{'Scratch' if regime == 'scratch' else 'HMG'}-{r:g}"] = spec
        return out | self.history_models

    @property
    def history_models(self) -> dict[str, ModelSpec]:
        """Does the history help? The GPT on Large at the other contexts of the curve (`Context-<k>`), the
        models without the reduced observation set's channels (`<model>-<set>`: MoCapAct-Large, the memoryless
        GPT and HMG, pretrained on that set too) and MoCapAct-Large trained with history dropout."""
        cfg, out = self.config, {}
        for k in cfg.context_lengths:
            if k not in (1, CONTEXT):  # 32 is MoCapAct-Large, 1 the memoryless GPT
                out[f"Context-{k}"] = ModelSpec("scratch", "large", context=k)
        if cfg.reduced_observations:
            for name in ("MoCapAct-Large", "Memoryless-Large", "HMG"):
                out[f"{name}-{cfg.reduced_observations}"] = replace(MODELS[name], observations=cfg.reduced_observations)
        if cfg.history_dropout:
            out["History-dropout-Large"] = replace(MODELS["MoCapAct-Large"], history_dropout=cfg.history_dropout)
        return out

    def sized(self, regime: str, rollouts: float) -> ModelSpec:
        """The model trained on the first `rollouts` rollouts per snippet (start and random-start ones in
        proportion; below one, the first rollout of a share of the snippets): a share of Small where Small
        holds that many, else of Large (Small is nested in Large)."""
        small, large = (self.rollouts_per_snippet(s) for s in ("small", "large"))
        if not 0 < rollouts <= large:
            raise ValueError(f"study: {rollouts} rollouts per snippet, expected 1 to Large's {large}")
        return (
            ModelSpec(regime, "small", rollouts / small)
            if rollouts <= small
            else ModelSpec(regime, "large", rollouts / large)
        )

    @property
    def linked(self) -> bool:
        """Whether the data is linked MoCapAct data (or a stand-in of it): by data.mocapact_dir, or by
        `make data MOCAPACT=DIR`'s links."""
        return collect.is_linked(self.paths, self.params.data)

    def rollouts_of(self, spec: ModelSpec) -> float:
        """Rollouts per snippet of a model's training set (below one: a share of the snippets)."""
        return round(spec.fraction * self.rollouts_per_snippet(spec.data), 9)

    def rollouts_per_snippet(self, name: str) -> int:
        """S + R of a set: the params' for the embedded data, the files' own for linked MoCapAct data (the
        release: 20 and 200)."""
        d = self.params.data
        if not self.linked:
            return 2 * (d.small_rollouts if name == "small" else d.large_rollouts)
        return _files_rollouts(self.paths.dataset(name).resolve())

    def scaling_names(self, regime: str) -> list[str]:
        """The scaling curve's models of a regime, smallest set first (from scratch only MoCapAct-Small and
        MoCapAct-Large, the paper's, unless study.extras includes `scaling`)."""
        sizes = self.config.scaling_rollouts if regime == "scratch" else self.config.finetune_rollouts
        by_spec = {spec: name for name, spec in self.models.items()}
        names = [by_spec[self.sized(regime, r)] for r in sorted(sizes)]
        return names if self.config.includes("scaling") or regime != "scratch" else [n for n in names if n in MAIN]

    def require_extra(self, analysis: str, step: str) -> None:
        """Refuse a step that belongs to an analysis beyond the paper's where this study leaves it out."""
        if not self.config.includes(analysis):
            raise ValueError(
                f"{step}: {EXTRA_ANALYSES[analysis]}, an analysis beyond the paper's, which this run leaves out "
                f"(scale {self.scale!r}, study.extras: {list(self.config.extras)}): run it with "
                f"`make extras-{analysis}` (or `make extras`, every analysis), or the notebook parameter "
                f"extras=[{analysis!r}]"
            )

    def compared_models(self) -> list[str]:
        """The models that the episode-length, stress and metric tables compare: HMG and the two baselines,
        then the memoryless GPT (with the history study) and the rival IDM-Large (study.extras)."""
        cfg = self.config
        return [*MAIN, *["Memoryless-Large"] * cfg.includes("history"), *[RIVAL] * cfg.includes("rival")]

    def release_episodes(self, clips, cfg: RolloutConfig, whole: bool = False) -> dict:
        """`evaluate`'s plan on linked MoCapAct data (`plan_release`: MoCapAct's clip experts or replayed
        start-rollouts, the mocap file as the reference); {} on the embedded data."""
        if not self.linked:
            return {}
        return plan_release(self.paths.dataset("large"), list(clips), cfg, self.params.data, whole)

    def seeds_of(self, name: str, seeds=None) -> tuple[int, ...]:
        """The training seeds of a model: the main ones (or `seeds`), or the ablations'."""
        if name not in self.models:
            raise ValueError(f"model {name!r}: expected one of {', '.join(self.models)}")
        if seeds is not None and not (
            isinstance(seeds, (list, tuple))
            and seeds
            and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds)
        ):
            raise ValueError(f"seeds: {seeds!r}, expected a list of training seeds >= 0, e.g. -y 'seeds: [0, 1]'")
        if name in MAIN and seeds is not None:
            return tuple(seeds)
        if name in ("MoCapAct-Large", RIVAL):
            return self.config.large_seeds or self.config.seeds
        if name.startswith("Context-") and self.config.context_seeds:
            return self.config.context_seeds
        return self.config.seeds if name in MAIN else self.config.ablation_seeds

    def pretraining_of(self, seed: int) -> int:
        """The pretraining run (its seed) that fine-tuning seed `seed` starts from."""
        runs = self.config.pretrain_seeds
        return runs[seed % len(runs)]

    def pretraining_seeds(self, names=None, seeds=None) -> tuple[int, ...]:
        """The pretraining runs that the fine-tuned models of `names` start from (None: all of them)."""
        if names is None:
            return self.config.pretrain_seeds
        return tuple(dict.fromkeys(s for _, s in self.pretraining_runs(names, seeds)))

    def pretraining_runs(self, names, seeds=None) -> list[tuple[ModelSpec, int]]:
        """(pretraining spec, seed) of every run that the fine-tuned models of `names` start from, the full
        observation set's first, then by seed (a model of another observation set is pretrained on that set)."""
        used = {
            (pretraining_spec(self.models[n]), self.pretraining_of(s))
            for n in names
            if self.models[n].regime == "finetune"
            for s in self.seeds_of(n, seeds)
        }
        return sorted(used, key=lambda run: (run[0].observations != PRETRAIN.observations, run[0].observations, run[1]))

    def run_dir(self, spec: ModelSpec, seed: int) -> Path:
        name = run_name(
            spec.regime, spec.data, spec.fraction, spec.context, seed, spec.observations, spec.history_dropout
        )
        return self.paths.models / name

    def trained_run(self, name: str, seed: int) -> Path:
        """The directory of a finished run of the named model (or of `pretrain`); MissingStep naming the step that
        trains it where the run has no record."""
        spec = PRETRAIN if name == "pretrain" else self.models[name]
        run = self.run_dir(spec, seed)
        if not (run / "record.json").is_file():
            steps = {
                "pretrain": "02_pretrain",
                "models": "03_models",
                "ablation": "04_dataset_size",
                "history": "06_history",
            }
            target = (
                "pretrain"
                if name == "pretrain"
                else "history"
                if name in self.history_models
                else "models"
                if name in MODELS and name not in ("HMG-quarter", "HMG-half")
                else "ablation"
            )
            notebook = f"notebooks/{steps[target]}.ipynb with runs={shown(self.paths.root.parent)}"
            raise MissingStep(
                f"no trained run of {name} (seed {seed}) at {shown(run)}: train it with "
                f"{self.paths.make_command(target, notebook)}"
            )
        return run

    def train_config(self, spec: ModelSpec, seed: int, **extra) -> TrainConfig:
        """A model's training configuration: the scale's parameters, then the model's own, then `extra`
        (TrainConfig fields, e.g. a calibration point's lr)."""
        overrides = {"data": spec.data, "fraction": spec.fraction, "seed": seed, **extra}
        if spec.context is not None:
            overrides["context"] = spec.context
        if spec.observations != PRETRAIN.observations:
            overrides["observations"] = spec.observations
        if spec.history_dropout:
            overrides["history_dropout"] = spec.history_dropout
        if spec.regime == "finetune":
            overrides.setdefault("init", str(self.run_dir(pretraining_spec(spec), self.pretraining_of(seed))))
        return self.params.train_config(spec.regime, **overrides)

    def clips(self, splits) -> dict[str, int]:
        """Frame counts of the behaviours of `splits`."""
        self.paths.require_data()
        data_dir = self.paths.dataset("large")
        return clip_frames(data_dir, [c for split in splits for c in read_split(data_dir, split)])


def open_study(scale: str, runs: str | None = None, extras: bool | list[str] | None = None) -> Study:
    """The study of a scale (or of a params file), its runs under `runs` (default: runs/); `extras` overrides
    the scale's study.extras (the analyses beyond the paper's: True all, False none, or a list of their names)."""
    if runs is not None and not isinstance(runs, (str, Path)):
        raise ValueError(f"runs: {runs!r}, expected a directory (None: runs/)")
    if not (extras is None or isinstance(extras, (bool, list, tuple))):
        raise ValueError(
            f"extras: {extras!r}, expected True (every analysis beyond the paper's), False (none), None (the scale's "
            f"study.extras) or a list of some of {', '.join(EXTRA_ANALYSES)}"
        )
    params = load_params(scale)
    if extras is not None:
        extras = extras if isinstance(extras, bool) else tuple(extras)
        params = replace(params, study=replace(params.study, extras=extras))
    paths = RunPaths.for_scale(params.scale, runs)
    reclaim_temporaries(paths.root, recursive=True)  # what a killed run left, before anything reads the tree
    return Study(params, paths)
