"""Configuration of the study's steps, read from `params/<scale>.yaml`."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from hmg.paths import PARAMS


@dataclass(frozen=True)
class DataConfig:
    """How the embedded expert dataset is built (or where the real MoCapAct data lies)."""
    families: tuple[str, ...] = ("stand", "wave", "arm_swing", "arms_raise", "reach", "head", "twist",
                                 "side_bend", "fwd_bend", "squat", "weight_shift", "sway", "combo")
    """Behaviour families in the dataset (see hmg.clips.FAMILIES)."""
    train_per_family: int = 4
    """Training behaviours drawn per family."""
    val_per_family: int = 1
    """Held-out validation behaviours per family (split by behaviour, like MoCapAct's val clips)."""
    duration: tuple[float, float] = (6.0, 10.0)
    """Clip length range in seconds; each behaviour draws its own."""
    small_rollouts: int = 2
    """Small set: S = R = this many start and RSI rollouts per snippet."""
    large_rollouts: int = 20
    """Large set: S = R = this many (MoCapAct: 10 x Small)."""
    noise: float = 0.1
    """Std of the Gaussian action noise executed during collection (the label stays clean)."""
    quality_rollouts: int = 3
    """Noisy 10-s rollouts per behaviour for the expert-quality table (plus one clean)."""
    seed: int = 0
    workers: int = 2
    """Processes over clips; results do not depend on it."""
    mocapact_dir: str | None = None
    """Paper scale: a directory with the real MoCapAct `small/` and `large/` rollout files."""

    def __post_init__(self):
        from hmg.clips import FAMILIES  # noqa: PLC0415 (keeps MuJoCo out of configuration reading)

        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown:
            raise ValueError(f"data.families: unknown {unknown}; expected some of {FAMILIES}")
        if self.large_rollouts < self.small_rollouts or self.small_rollouts < 1:
            raise ValueError("data: expected 1 <= small_rollouts <= large_rollouts, got "
                             f"{self.small_rollouts} and {self.large_rollouts}")
        if not (0 < self.duration[0] <= self.duration[1]):
            raise ValueError(f"data.duration: expected 0 < min <= max seconds, got {self.duration}")


def _build(cls, section: dict, where: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(section) - set(names))
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; expected some of {sorted(names)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in section.items()}
    return cls(**values)


@dataclass(frozen=True)
class Params:
    scale: str
    data: DataConfig = field(default_factory=DataConfig)
    train: dict = field(default_factory=dict)
    """train.common, train.pretrain, train.finetune, train.scratch: TrainConfig fields (hmg.train)."""


def load_params(scale_or_path: str) -> Params:
    """Parameters of a scale (`smoke`, `default`, `paper`) or of a YAML file."""
    path = Path(scale_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = PARAMS / f"{scale_or_path}.yaml"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such parameter file (scales: "
                                f"{sorted(p.stem for p in PARAMS.glob('*.yaml'))})")
    raw = yaml.safe_load(path.read_text()) or {}
    train = raw.get("train", {}) or {}
    unknown = sorted(set(train) - {"common", "pretrain", "finetune", "scratch"})
    if unknown:
        raise ValueError(f"{path}: train: unknown sections {unknown}; expected common, pretrain, finetune, scratch")
    return Params(scale=raw.get("scale", path.stem),
                  data=_build(DataConfig, raw.get("data", {}), f"{path}: data"), train=train)
