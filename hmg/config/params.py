"""A scale's parameters: `params/<scale>.yaml` loaded once into typed sections (Params)."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import yaml

from hmg.config.checks import build_config, check_section, shown
from hmg.config.data import DataConfig
from hmg.config.study import CalibrationConfig, RolloutConfig, StudyConfig
from hmg.config.train import REGIMES, TRAIN_SECTIONS, TrainConfig, budget_steps
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.paths import PARAMS

SECTIONS = ("scale", "data", "train", "rollout", "study", "calibration")


@dataclass(frozen=True)
class Params:
    """A scale's parameters, each section typed."""

    scale: str
    path: str = ""
    """The YAML file they were read from (named in error messages)."""
    data: DataConfig = DataConfig()
    train: dict = dataclasses.field(default_factory=dict)
    """train.common, train.pretrain, train.finetune, train.scratch: TrainConfig fields (checked when
    loaded); `train_config` combines them into one run's configuration."""
    budget: int | None = None
    """train.budget: N, the optimiser steps of pretraining and of every from-scratch run; fine-tuning
    takes N/5 (BUDGET_DIVISOR), unless train.small_data sets the steps of the runs on Small. None: each
    regime's own `steps`."""
    rollout: RolloutConfig = RolloutConfig()
    study: StudyConfig = StudyConfig()
    calibration: CalibrationConfig = CalibrationConfig()

    def train_config(self, regime: str, source: str = "", **overrides) -> TrainConfig:
        """train.common, then train.<regime> (its steps from train.budget), then train.small_data where the
        run's data is Small, then `overrides` (from `source`, named in errors)."""
        return build_config(
            TrainConfig,
            {**self._regime_values(regime, overrides.get("data")), **overrides, "regime": regime},
            f"{self.path}: train.{regime}{source}",
        )

    def _regime_values(self, regime: str, data: str | None = None) -> dict:
        values = {**self.train.get("common", {}), **self.train.get(regime, {})}
        if self.budget is not None:
            values["steps"] = budget_steps(self.budget, regime)
        if (data or values.get("data", TrainConfig.data)) == "small":
            values |= self.train.get("small_data", {})
        return values

    def rollout_config(self, source: str = "", **overrides) -> RolloutConfig:
        """The scale's motion-completion settings, then `overrides` (from `source`, named in errors)."""
        values = {**dataclasses.asdict(self.rollout), **overrides}
        return build_config(RolloutConfig, values, f"{self.path}: rollout{source}")

    @property
    def cap_seconds(self) -> float:
        """The paper's protocol's episode cap in seconds, prompt included."""
        return self.rollout.max_steps * CONTROL_TIMESTEP


def params_file(scale_or_path: str) -> Path:
    """`--scale`: a scale's name (params/<name>.yaml) or the path of a params file (*.yaml)."""
    path = Path(scale_or_path)
    scales = ", ".join(sorted(p.stem for p in PARAMS.glob("*.yaml")))
    if path.suffix not in (".yaml", ".yml"):
        if not re.fullmatch(r"[\w-]+", scale_or_path):
            raise ValueError(f"--scale {scale_or_path!r}: expected a scale ({scales}) or a params file *.yaml")
        path = PARAMS / f"{scale_or_path}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such params file (--scale takes a scale, {scales}, or a *.yaml file)")
    return path


def load_params(scale_or_path: str) -> Params:
    """The parameters of a scale or of a params file, every section checked. Either way the runs live
    under runs/<the file's `scale:`>; a scale's own file must carry its name."""
    path = params_file(scale_or_path)
    try:
        with path.open() as stream:  # a stream, so that YAML's errors name the file
            raw = yaml.safe_load(stream)
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML: {' '.join(str(e).split())}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: {shown(raw)}, expected a mapping with the sections {', '.join(SECTIONS)}")
    unknown = [k for k in raw if k not in SECTIONS]
    if unknown:
        raise ValueError(f"{path}: unknown section {unknown[0]!r}, expected some of {', '.join(SECTIONS)}")
    scale = raw.get("scale")
    if not (isinstance(scale, str) and re.fullmatch(r"[\w-]+", scale)):
        raise ValueError(f"{path}: scale: {shown(scale)}, expected a name of letters, digits, _ or - (the runs' root)")
    if path.parent == PARAMS and path.stem != scale:
        raise ValueError(f"{path}: scale: {scale!r}, expected {path.stem!r} (the file's own name)")
    section = lambda name: {} if raw.get(name) is None else raw[name]  # noqa: E731
    train = section("train")
    if not isinstance(train, dict):
        raise ValueError(f"{path}: train: {shown(train)}, expected a mapping of budget, {', '.join(TRAIN_SECTIONS)}")
    budget = train.pop("budget", None)
    if budget is not None and not (isinstance(budget, int) and not isinstance(budget, bool) and budget > 0):
        raise ValueError(f"{path}: train.budget: {shown(budget)}, expected an integer > 0 (optimiser steps)")
    unknown = [k for k in train if k not in TRAIN_SECTIONS]
    if unknown:
        raise ValueError(
            f"{path}: train: unknown section {unknown[0]!r}, expected some of budget, {', '.join(TRAIN_SECTIONS)}"
        )
    train = {name: check_section(TrainConfig, value or {}, f"{path}: train.{name}") for name, value in train.items()}
    if budget is not None:
        fixed = [name for name, values in train.items() if "steps" in values and name != "small_data"]
        if fixed:
            raise ValueError(
                f"{path}: train.{fixed[0]}: steps: {train[fixed[0]]['steps']}, but train.budget ({budget}) sets every "
                "regime's steps (pretraining and scratch N, fine-tuning N/5; train.small_data may cap the runs on "
                "Small); remove one of them"
            )
    params = Params(scale=scale, path=str(path), train=train, budget=budget)
    for regime in REGIMES:  # ranges now, not when a run starts; a fine-tuning run's init comes at run time
        for data in ("large", "small") if "small_data" in train else ("large",):
            values = {"init": "(at run time)"} if regime == "finetune" else {}
            values |= {**params._regime_values(regime, data), "data": data, "regime": regime}
            extra = " + train.small_data" if data == "small" else ""
            build_config(TrainConfig, values, f"{path}: train.common + train.{regime}{extra}")
    return dataclasses.replace(
        params,
        data=build_config(DataConfig, section("data"), f"{path}: data"),
        rollout=build_config(RolloutConfig, section("rollout"), f"{path}: rollout"),
        study=build_config(StudyConfig, section("study"), f"{path}: study"),
        calibration=build_config(CalibrationConfig, section("calibration"), f"{path}: calibration"),
    )
