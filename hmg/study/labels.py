"""The labelled set of the pseudo-labelling rival (hmg.study.pseudo): the inverse-dynamics model trained on
Small, then Large's observations written with its actions. Training a model on that set makes it first
(`hmg.study.training.train_models`), as a fine-tuned model's pretraining runs."""

from __future__ import annotations

from hmg.learn.idm import IDMConfig, load_idm, train_idm
from hmg.mocapact.relabel import relabel_directory
from hmg.study.study import PSEUDO_LABELLED, Study

IDM_RUN = "idm-small-s0"


def idm_config(study: Study) -> IDMConfig:
    """The IDM of every scale (the network and recipe are fixed; hmg.learn.idm), with the scale's threads."""
    return IDMConfig(threads=study.params.train_config("scratch").threads)


def pseudo_labels(study: Study, progress: bool = True) -> dict:
    """Train the IDM on Small, then write Large's training and validation observations with its actions as
    the dataset `idm-labelled-large`; both are reused while the IDM and Large are unchanged. Returns the
    IDM's record."""
    paths, run = study.paths, study.paths.models / IDM_RUN
    record = train_idm(idm_config(study), paths.dataset("small"), paths.cache, run, progress)
    idm = load_idm(run)
    relabel_directory(
        paths.dataset("large"),
        paths.dataset(PSEUDO_LABELLED),
        idm.label,
        idm.weights_id(),
        {
            "labels": "pseudo-labels: the inverse-dynamics model's actions from (o_t, o_t+1), not the expert's",
            "idm": str(run),
            "idm_trained_on": record["data"],
            "idm_val_mse": record["best_val_mse"],
        },
        progress=progress,
    )
    return record
