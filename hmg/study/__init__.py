"""The study: the steps the notebooks call (`steps`), REPORT.md (`report`), the recipe sweep
(`calibrate`) and the figures (`plots`).

    from hmg import study
    s = study.open_study("default")
    study.build_data(s)
"""

from hmg.study.parameters import check_parameters
from hmg.study.report import write_report
from hmg.study.scaling import data_worth, scaling_names, scaling_table
from hmg.study.steps import (
    MAIN,
    MODELS,
    PRETRAIN,
    ModelSpec,
    Study,
    build_data,
    continuation_table,
    dataset_size_figure,
    episode_length_tables,
    evaluate_models,
    evaluate_stress,
    feedback_gains,
    humanoid_picture,
    learning_curves_figure,
    models_table,
    observables_table,
    open_study,
    pooled,
    prediction_scores_table,
    pretraining_curve,
    qualitative_figure,
    qualitative_groups,
    stress_figures,
    train_model,
    train_models,
)

__all__ = [
    "MAIN",
    "MODELS",
    "PRETRAIN",
    "ModelSpec",
    "Study",
    "build_data",
    "check_parameters",
    "continuation_table",
    "data_worth",
    "dataset_size_figure",
    "episode_length_tables",
    "evaluate_models",
    "evaluate_stress",
    "feedback_gains",
    "humanoid_picture",
    "learning_curves_figure",
    "models_table",
    "observables_table",
    "open_study",
    "pooled",
    "prediction_scores_table",
    "pretraining_curve",
    "qualitative_figure",
    "qualitative_groups",
    "scaling_names",
    "scaling_table",
    "stress_figures",
    "train_model",
    "train_models",
    "write_report",
]
