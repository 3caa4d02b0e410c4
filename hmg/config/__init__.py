"""The parameters of a scale: `params/<scale>.yaml` loaded once into typed sections.

Each section is a dataclass whose field docstrings are the documentation of its keys and the help
text of the matching command-line options (`add_arguments`). One module per section: `data` (the
embedded dataset, the only part the data's fingerprint reads), `train` (one training run), `study`
(rollout, study and calibration), `params` (the file and its loading), with the checks every section
runs in `checks` and the command-line options in `options`.
"""

from hmg.config.checks import at_least, build_config, check_section, positive, require
from hmg.config.data import FAMILIES, IN_PLACE_FAMILIES, LOCOMOTION_FAMILIES, DataConfig
from hmg.config.options import add_arguments, field_docs
from hmg.config.params import SECTIONS, Params, load_params, params_file
from hmg.config.study import EXTRA_ANALYSES, CalibrationConfig, RolloutConfig, StudyConfig
from hmg.config.train import (
    BUDGET_DIVISOR,
    GPT_PRESETS,
    REGIMES,
    TRAIN_SECTIONS,
    TrainConfig,
    budget_steps,
    run_name,
)

__all__ = [
    "BUDGET_DIVISOR",
    "EXTRA_ANALYSES",
    "FAMILIES",
    "GPT_PRESETS",
    "IN_PLACE_FAMILIES",
    "LOCOMOTION_FAMILIES",
    "REGIMES",
    "SECTIONS",
    "TRAIN_SECTIONS",
    "CalibrationConfig",
    "DataConfig",
    "Params",
    "RolloutConfig",
    "StudyConfig",
    "TrainConfig",
    "add_arguments",
    "at_least",
    "budget_steps",
    "build_config",
    "check_section",
    "field_docs",
    "load_params",
    "params_file",
    "positive",
    "require",
    "run_name",
]
