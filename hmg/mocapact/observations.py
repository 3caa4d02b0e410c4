"""Observation sets: which of the GPT's observables a model reads (a named choice, `train.observations`).

`full` is MoCapAct's 206-dim observation. The others drop what a real humanoid could not give a policy:
`no_activation` drops `actuator_activation` (56 dims, a filtered copy of the past actions, through which a
model with history can read the expert's previous actions off its inputs); `robot` keeps only what a real
humanoid measures (joint angles and velocities, gyro, velocimeter and the gravity direction in the body
frame). A set is recorded in each window cache's key and meta and in each checkpoint's model config, so a
model is refused on data of another set (`check_same_set`).
"""

from __future__ import annotations

import numpy as np

from hmg.mocapact.layout import GPT_OBSERVABLES

OBSERVATION_SETS: dict[str, tuple[str, ...]] = {
    "full": tuple(name for name, _ in GPT_OBSERVABLES),
    "no_activation": tuple(name for name, _ in GPT_OBSERVABLES if name != "actuator_activation"),
    "robot": ("joints_pos", "joints_vel", "sensors_velocimeter", "sensors_gyro", "world_zaxis"),
}
FULL = "full"


class ObservationSetMismatch(ValueError):
    """A model and its data (or a fine-tuning run and its pretrained trunk) read different observation sets."""


def require_set(name: str, where: str = "observations") -> str:
    if name not in OBSERVATION_SETS:
        raise ValueError(f"{where}: {name!r}, expected an observation set: {', '.join(OBSERVATION_SETS)}")
    return name


def observables(name: str) -> tuple[tuple[str, int], ...]:
    """(observable, dim) of a set, in the GPT's order."""
    kept = OBSERVATION_SETS[require_set(name)]
    return tuple((n, d) for n, d in GPT_OBSERVABLES if n in kept)


def columns(name: str) -> np.ndarray:
    """The set's columns in the GPT's 206-dim observation vector."""
    kept, out, start = OBSERVATION_SETS[require_set(name)], [], 0
    for n, d in GPT_OBSERVABLES:
        if n in kept:
            out.extend(range(start, start + d))
        start += d
    return np.asarray(out, dtype=np.int64)


def dim(name: str) -> int:
    return sum(d for _, d in observables(name))


def groups(name: str) -> dict[str, slice]:
    """Each observable's columns in the set's own vector."""
    out, start = {}, 0
    for n, d in observables(name):
        out[n] = slice(start, start + d)
        start += d
    return out


def check_same_set(model_set: str, data_set: str, model: str, data: str) -> None:
    """ObservationSetMismatch naming both unless a model (`model`: its file) and its data read the same set."""
    if model_set != data_set:
        raise ObservationSetMismatch(
            f"{model}: the model reads the observation set {model_set!r}, but {data} holds {data_set!r}; "
            "train on (or evaluate with) data of the model's own set"
        )
