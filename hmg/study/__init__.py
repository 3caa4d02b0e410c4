"""The study: the steps the notebooks call, one module per step (`data`, `training`, `evaluation`, `gains`,
`history`, `pseudo` over its `labels`, `qualitative`, the closed-loop `curves`, over the `study` they all
take), REPORT.md (`report`, with its `verdicts`), the recipe sweep (`calibrate`), a rerun's check against the
committed figures (`verify`, with the data's `fingerprint`) and the figures (`plots`).

    from hmg import study
    s = study.open_study("default")
    study.build_data(s)
"""

from hmg.study.curves import CURVE_MODELS, curves_table, evaluate_curves
from hmg.study.data import build_data, humanoid_picture, observables_table
from hmg.study.evaluation import (
    continuation_table,
    dataset_size_figure,
    episode_length_tables,
    evaluate_models,
    evaluate_scaling,
    evaluate_stress,
    pooled,
    prediction_scores_table,
    stress_figures,
)
from hmg.study.gains import feedback_gains
from hmg.study.history import context_table, copycat_table, evaluate_history, history_names
from hmg.study.labels import pseudo_labels
from hmg.study.parameters import check_parameters
from hmg.study.pseudo import idm_table
from hmg.study.qualitative import qualitative_figure, qualitative_groups
from hmg.study.report import write_report
from hmg.study.scaling import data_worth, scaling_names, scaling_table
from hmg.study.study import MAIN, MODELS, PRETRAIN, RIVAL, ModelSpec, Study, open_study
from hmg.study.training import (
    learning_curves_figure,
    models_table,
    pretraining_curve,
    train_model,
    train_models,
    train_pretraining,
)

__all__ = [
    "CURVE_MODELS",
    "MAIN",
    "RIVAL",
    "MODELS",
    "PRETRAIN",
    "ModelSpec",
    "Study",
    "build_data",
    "check_parameters",
    "context_table",
    "continuation_table",
    "copycat_table",
    "curves_table",
    "data_worth",
    "dataset_size_figure",
    "episode_length_tables",
    "evaluate_curves",
    "evaluate_history",
    "evaluate_models",
    "evaluate_scaling",
    "evaluate_stress",
    "feedback_gains",
    "history_names",
    "idm_table",
    "humanoid_picture",
    "learning_curves_figure",
    "models_table",
    "observables_table",
    "open_study",
    "pooled",
    "prediction_scores_table",
    "pretraining_curve",
    "pseudo_labels",
    "qualitative_figure",
    "qualitative_groups",
    "scaling_names",
    "scaling_table",
    "stress_figures",
    "train_model",
    "train_models",
    "train_pretraining",
    "write_report",
]
