"""MoCapAct's data layout: the observables of a rollout file and the GPT's observation vector.

Facts, not choices: the released files concatenate every float observable of the tracking
environment in alphabetical key order into one 2868-column `proprioceptive` array, and the GPT
reads 10 of them, in the order below, as a 206-dim vector (MoCapAct's
`HIGH_LEVEL_OBSERVABLES_SANS_REFERENCE`).
"""

from __future__ import annotations

import numpy as np

PREFIX = "walker/"

# Every observable of the released MoCapAct files (name without prefix, dim), alphabetical.
MOCAPACT_OBSERVABLES: tuple[tuple[str, int], ...] = (
    ("actuator_activation", 56),
    ("appendages_pos", 15),
    ("body_height", 1),
    ("end_effectors_pos", 12),
    ("gyro_anticlockwise_spin", 1),
    ("gyro_backward_roll", 1),
    ("gyro_control", 3),
    ("gyro_rightward_roll", 1),
    ("head_height", 1),
    ("joints_pos", 56),
    ("joints_vel", 56),
    ("joints_vel_control", 56),
    ("orientation", 9),
    ("position", 3),
    ("reference_appendages_pos", 75),
    ("reference_ego_bodies_quats", 620),
    ("reference_rel_bodies_pos_global", 465),
    ("reference_rel_bodies_pos_local", 465),
    ("reference_rel_bodies_quats", 620),
    ("reference_rel_joints", 280),
    ("reference_rel_root_pos_local", 15),
    ("reference_rel_root_quat", 20),
    ("sensors_accelerometer", 3),
    ("sensors_gyro", 3),
    ("sensors_torque", 6),
    ("sensors_touch", 10),
    ("sensors_velocimeter", 3),
    ("time_in_clip", 1),
    ("torso_xvel", 1),
    ("torso_yvel", 1),
    ("veloc_forward", 1),
    ("veloc_strafe", 1),
    ("veloc_up", 1),
    ("velocimeter_control", 3),
    ("world_zaxis", 3),
)
MOCAPACT_PROPRIO_DIM = sum(d for _, d in MOCAPACT_OBSERVABLES)  # 2868

# The GPT's observation, in this order (not alphabetical).
GPT_OBSERVABLES: tuple[tuple[str, int], ...] = (
    ("joints_pos", 56),
    ("joints_vel", 56),
    ("sensors_velocimeter", 3),
    ("sensors_gyro", 3),
    ("end_effectors_pos", 12),
    ("world_zaxis", 3),
    ("actuator_activation", 56),
    ("sensors_touch", 10),
    ("sensors_torque", 6),
    ("body_height", 1),
)
OBS_DIM = sum(d for _, d in GPT_OBSERVABLES)  # 206
ACT_DIM = 56
CONTROL_TIMESTEP = 0.03
PHYSICS_TIMESTEP = 0.005
CONTEXT = 32  # GPT context and motion-completion prompt, in control steps
SNIPPET_MAX = 210  # a snippet: at most 210 frames of its clip, overlapping the next by 33
SNIPPET_OVERLAP = 33
REF_LOOKAHEAD = 5  # an episode stops 5 frames before its snippet's end (the reference looks ahead)
TERMINATION_ERROR = 0.3  # dm_control's tracking error at which an episode ends

# What our embedded dataset stores: the GPT observables plus a few cheap extras that the
# evaluation and plots use (absolute pose, head height). Alphabetical, as MoCapAct stores them.
EMBEDDED_OBSERVABLES: tuple[tuple[str, int], ...] = tuple(
    sorted(
        set(GPT_OBSERVABLES)
        | {
            ("appendages_pos", 15),
            ("head_height", 1),
            ("orientation", 9),
            ("position", 3),
            ("sensors_accelerometer", 3),
        }
    )
)


def observable_indices(observables: tuple[tuple[str, int], ...]) -> dict[str, np.ndarray]:
    """Column indices of each observable (with the `walker/` prefix) in a concatenated row."""
    indices, start = {}, 0
    for name, dim in observables:
        indices[PREFIX + name] = np.arange(start, start + dim, dtype=np.int64)
        start += dim
    return indices


def gpt_columns(indices: dict[str, np.ndarray]) -> np.ndarray:
    """Columns of the GPT's 206-dim vector inside a `proprioceptive` row with these indices."""
    missing = [PREFIX + n for n, _ in GPT_OBSERVABLES if PREFIX + n not in indices]
    if missing:
        raise KeyError(f"observable_indices lacks {', '.join(missing)}")
    return np.concatenate([np.asarray(indices[PREFIX + n], dtype=np.int64) for n, _ in GPT_OBSERVABLES])
