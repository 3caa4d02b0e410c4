"""Synthetic behaviours: deterministic, planted, and real dm_control mocap clips."""

from dataclasses import replace

import numpy as np
import pytest
from dm_control import composer
from dm_control.locomotion.arenas import floors
from dm_control.locomotion.mocap import loader
from dm_control.locomotion.tasks.reference_pose import tracking, types
from dm_control.locomotion.walkers import cmu_humanoid

from hmg.config import DataConfig
from hmg.mocapact.layout import MOCAPACT_OBSERVABLES, MOCAPACT_PROPRIO_DIM, SNIPPET_MAX
from hmg.sim import clips as C
from hmg.sim.balance import Statics
from hmg.sim.expert import build_reference, build_standing
from hmg.sim.humanoid import Humanoid


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    h = Humanoid()
    statics = Statics(h)
    standing = build_standing(h, cache_dir=tmp_path_factory.mktemp("standing"))
    return h, statics, standing


def test_every_family_draws_a_named_deterministic_behaviour():
    for family in C.IN_PLACE_FAMILIES:
        a = C.sample_behaviour(family, 3, seed=7, duration=8.0)
        assert a == C.sample_behaviour(family, 3, seed=7, duration=8.0)
        assert a.name == f"SYN_{family}_003" and a.n_frames == 268
        assert C.Behaviour.from_json(a.to_json()) == a
        moves = a.channels or a.squat[0] or any(a.com[:2])
        assert moves, family
    assert C.sample_behaviour("wave", 0, 0, 8.0) != C.sample_behaviour("wave", 1, 0, 8.0)
    shrunk = C.shrink(C.sample_behaviour("wave", 0, 0, 8.0))
    assert shrunk.scale == pytest.approx(0.7)
    with pytest.raises(ValueError, match="unknown behaviour family"):
        C.sample_behaviour("moonwalk", 0, 0, 8.0)


def test_snippets_follow_mocapact():
    assert C.snippet_bounds(150) == [(0, 149)]
    bounds = C.snippet_bounds(334)
    assert bounds == [(0, 210), (177, 333)]
    assert all(e - s <= SNIPPET_MAX for s, e in bounds)
    assert C.snippet_name("SYN_wave_003", 0, 210) == "SYN_wave_003-0-210"


def test_ik_keeps_feet_flat_and_centre_of_mass_on_target(rig):
    h, statics, standing = rig
    b = C.sample_behaviour("weight_shift", 0, seed=0, duration=3.0)
    poses = C.solve_poses(h, statics, standing, b)
    joints, pelvis, com = C.targets(h, standing.qpos, b)
    statics.kinematics(standing.qpos)
    com0 = statics.com()[:2]
    assert np.abs(com).max() > 0.005  # the behaviour really shifts the weight
    for k in range(0, len(poses), C.KEYFRAME_EVERY):
        statics.kinematics(poses[k])
        for side in "lr":
            assert np.abs(statics.sole(side)[:, 2] - standing.feet[side].z).max() < 1e-4
            fp = statics.footprint(side)
            assert abs(fp.x - standing.feet[side].x) < 1e-4 and abs(fp.y - standing.feet[side].y) < 1e-4
        np.testing.assert_allclose(statics.com()[:2], com0 + com[k], atol=1e-4)
        assert statics.d.xpos[h.root_body, 2] == pytest.approx(pelvis[k], abs=1e-4)


def test_a_wide_stance_keeps_both_soles_flat_on_bent_knees(rig):
    """A side step's stance (one foot 9 cm out) under the stepping IK: without the knee bound the
    knees straighten onto their limit and the IK stalls 0.8 mm off flat."""
    h, statics, standing = rig
    feet = dict(standing.feet, r=replace(standing.feet["r"], y=standing.feet["r"].y - 0.09))
    centre = 0.5 * np.array([feet["l"].x + feet["r"].x, feet["l"].y + feet["r"].y])
    q, err = C.solve_stepping_pose(statics, standing.qpos, feet, centre)
    assert err < 1e-5
    statics.kinematics(q)
    for side in "lr":
        assert np.abs(statics.sole(side)[:, 2] - feet[side].z).max() < 1e-5
    for joint, (low, high, _) in C.STEPPING_BOUNDS.items():
        angle = q[h.qpos_idx[h.joint_names.index(joint)]]
        assert low - 0.02 < angle < high + 0.02, joint


def test_a_held_pelvis_keeps_the_narrow_stance_posture_where_a_free_one_straightens_the_knees(rig):
    """A foot set 6 cm out: with the pelvis free the stepping IK lifts it 3 cm onto straight knees
    (and in single support bends the spine sideways); at the narrow stance's height, as a side step's
    reference holds it, the knees stay as bent as in the narrow stance."""
    h, statics, standing = rig
    knees = [h.qpos_idx[h.joint_names.index(f"{s}tibiarx")] for s in "lr"]
    spine = [h.qpos_idx[h.joint_names.index(j)] for j in C.SPINE_ROLL]

    def centre(feet):
        return 0.5 * np.array([feet["l"].x + feet["r"].x, feet["l"].y + feet["r"].y])

    narrow, _ = C.solve_stepping_pose(statics, standing.qpos, standing.feet, centre(standing.feet))
    feet = dict(standing.feet, r=replace(standing.feet["r"], y=standing.feet["r"].y - 0.06))
    over_left = C.gait._stance_target(np.array([feet["l"].x, feet["l"].y, feet["l"].yaw, 0.0]), "l")
    free, err = C.solve_stepping_pose(statics, narrow, feet, centre(feet))
    assert err < 1e-5 and free[2] > narrow[2] + 0.02 and free[knees].min() < 0.25
    held, err = C.solve_stepping_pose(statics, narrow, feet, centre(feet), pelvis_z=narrow[2])
    assert err < 1e-5 and held[2] == pytest.approx(narrow[2], abs=1e-4)
    np.testing.assert_allclose(held[knees], narrow[knees], atol=0.03)
    alone_free, _ = C.solve_stepping_pose(statics, narrow, feet, over_left)
    alone_held, err = C.solve_stepping_pose(statics, narrow, feet, over_left, pelvis_z=narrow[2])
    assert err < 1e-5 and abs(alone_held[spine].sum()) < abs(alone_free[spine].sum()) - 0.1


def test_ik_refuses_a_preference_on_a_joint_it_does_not_move(rig):
    h, statics, standing = rig
    centre = np.zeros(2)
    with pytest.raises(ValueError, match="'lowerbackrz' is not moved by the IK"):
        statics.solve(standing.qpos, standing.feet, centre, None, bounds={"lowerbackrz": (-0.1, 0.1, 1.0)})
    with pytest.raises(ValueError, match="'lhumerusrz' is not moved by the IK"):
        statics.solve(standing.qpos, standing.feet, centre, None, preferences={"lhumerusrz": (0.0, 1.0)})


def test_mocap_file_loads_in_dm_control_tracking(rig, tmp_path):
    h, statics, standing = rig
    b = C.sample_behaviour("wave", 0, seed=0, duration=2.0)
    ref = build_reference(h, statics, C.solve_poses(h, statics, standing, b), 0.03)
    path = tmp_path / "mocap.h5"
    C.write_mocap_file(path, {b.name: C.mocap_features(h, ref.qpos, ref.qvel)})
    trajectory = loader.HDF5TrajectoryLoader(str(path)).get_trajectory(b.name)
    assert trajectory.num_steps == b.n_frames

    task = tracking.MultiClipMocapTracking(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
        arena=floors.Floor(),
        ref_path=str(path),
        ref_steps=(1, 2, 3, 4, 5),
        dataset=types.ClipCollection(ids=(b.name,)),
        min_steps=10,
        reward_type="comic",
        always_init_at_clip_start=True,
    )
    for name, obs in task._walker.observables.as_dict().items():  # MoCapAct's `enable_all_proprios`
        obs.enabled = not any(s in name for s in ("prev_action", "camera"))
    env = composer.Environment(task, random_state=0, strip_singleton_obs_buffer_dim=True)
    timestep = env.reset()
    # The reference state is the clip's first frame: the tracking error starts at zero.
    np.testing.assert_allclose(env.physics.data.qpos[7:], ref.qpos[0, 7:], atol=1e-6)
    for _ in range(3):
        timestep = env.step(np.zeros(56))
    assert np.isfinite(timestep.reward)
    # With the observables MoCapAct logged, the layout of the released files comes out exactly.
    dims = {k: np.size(v) for k, v in timestep.observation.items() if np.size(v) > 0 and k != "walker/clip_id"}
    assert dims == {"walker/" + n: d for n, d in MOCAPACT_OBSERVABLES}
    assert sum(dims.values()) == MOCAPACT_PROPRIO_DIM


def test_split_files(tmp_path):
    C.write_splits(tmp_path, ["SYN_a_000", "SYN_b_000"], ["SYN_c_000"])
    assert (tmp_path / "train_clips.txt").read_text().split() == ["SYN_a_000", "SYN_b_000"]
    assert (tmp_path / "val_clips.txt").read_text().split() == ["SYN_c_000"]
    train, val = C.draw_catalogue(DataConfig(("stand", "wave"), 2, 1, duration=(6.0, 10.0)))
    assert [b.name for b in val] == ["SYN_stand_002", "SYN_wave_002"]
    assert len(train) == 4 and all(6.0 <= b.duration <= 10.0 for b in train + val)
    # Fewer in-place behaviours than stepping ones, as most of MoCapAct's clips locomote.
    train, val = C.draw_catalogue(DataConfig(("march", "squat"), 3, 2, in_place_per_family=(1, 1)))
    assert [b.name for b in train] == ["SYN_march_000", "SYN_march_001", "SYN_march_002", "SYN_squat_000"]
    assert [b.name for b in val] == ["SYN_march_003", "SYN_march_004", "SYN_squat_001"]
    assert [C.family_of(b.name) for b in val] == ["march", "march", "squat"]
    assert C.family_of("CMU_016_22") is None and C.family_of("SYN_nothing_000") is None
