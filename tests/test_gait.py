"""Footstep plans and the stepping expert: what the plan promises, and how far the expert gets."""

import mujoco
import numpy as np
import pandas as pd
import pytest

from hmg.config import LOCOMOTION_FAMILIES, load_params
from hmg.mocapact.layout import CONTROL_TIMESTEP
from hmg.paths import FIGURES
from hmg.sim import clips as C
from hmg.sim import gait
from hmg.sim.balance import Footprint, Statics
from hmg.sim.expert import SHIPPED_STEPPING_EXPERT, STEPPING_EXPERTS, Reference, build_standing, fallen
from hmg.sim.humanoid import Humanoid, is_leg_or_spine
from hmg.sim.tracking import track

STAND = {"l": Footprint(0.0, 0.1, 0.05), "r": Footprint(0.0, -0.1, -0.2)}
TIMING = gait.Timing()


def make_plan(steps):
    n = int(round(TIMING.seconds(steps) / CONTROL_TIMESTEP)) + 1
    return gait.plan(STAND, steps, TIMING, n)


def airborne(plan, side):
    return plan.feet[side][:, 3] > 0.0


def test_march_plan_lifts_each_foot_in_turn_over_the_other():
    plan = make_plan((("l", 0.0, 0.1, 0.05), ("r", 0.0, -0.1, -0.2)))
    for side, stance_load in (("l", 0.0), ("r", 1.0)):
        up = airborne(plan, side)
        assert up.sum() * CONTROL_TIMESTEP >= 0.3  # off the floor for at least 0.3 s
        assert plan.feet[side][:, 3].max() == pytest.approx(TIMING.lift, abs=1e-3)
        assert np.all(plan.left_load[up] == stance_load)  # the other foot carries all of it
        stance = "r" if side == "l" else "l"
        heading = np.array([np.cos(STAND[stance].yaw), np.sin(STAND[stance].yaw)])
        toward_other = np.array([heading[1], -heading[0]]) * (1.0 if stance == "l" else -1.0)
        target = (
            np.array([STAND[stance].x, STAND[stance].y]) + gait.COM_AHEAD * heading + gait.COM_INWARD * toward_other
        )
        np.testing.assert_allclose(plan.com[up], np.tile(target, (up.sum(), 1)), atol=1e-9)
    assert not (airborne(plan, "l") & airborne(plan, "r")).any()
    np.testing.assert_allclose(plan.com[-1], [0.0, 0.0], atol=1e-9)  # back between the feet
    for side in "lr":  # landed where it stood
        np.testing.assert_allclose(plan.feet[side][-1], [STAND[side].x, STAND[side].y, STAND[side].yaw, 0.0])


def test_walk_and_turn_plans_reach_their_footholds():
    walk = make_plan((("l", 0.12, 0.1, 0.05), ("r", 0.12, -0.1, -0.2)))
    assert walk.feet["l"][-1, 0] == pytest.approx(0.12) and walk.feet["r"][-1, 0] == pytest.approx(0.12)
    assert walk.com[-1, 0] == pytest.approx(0.12)
    angle = 0.25
    turned = {s: (-STAND[s].y * np.sin(angle), STAND[s].y * np.cos(angle), STAND[s].yaw + angle) for s in "lr"}
    turn = make_plan((("l", *turned["l"]), ("r", *turned["r"])))
    assert turn.heading[0] == pytest.approx(0.0) and turn.heading[-1] == pytest.approx(angle)


def test_plan_refuses_bad_input():
    with pytest.raises(ValueError, match="at least one step"):
        gait.plan(STAND, (), TIMING, 400)
    with pytest.raises(ValueError, match="2 steps need"):
        gait.plan(STAND, (("l", 0, 0.1, 0), ("r", 0, -0.1, 0)), TIMING, 100)


def test_locomotion_behaviours_are_deterministic_and_last_their_plan():
    for family in LOCOMOTION_FAMILIES:
        for i in range(6):
            b = C.sample_behaviour(family, i, seed=3, duration=7.0)
            assert b == C.sample_behaviour(family, i, seed=3, duration=7.0)
            assert C.Behaviour.from_json(b.to_json()) == b
            assert bool(b.channels) == (family == "march_gesture")
            assert b.duration == pytest.approx(C.timing(family).seconds(b.steps), abs=CONTROL_TIMESTEP)
            if family == "side_step":  # out and back with one foot, then with the other
                assert [s[0] for s in b.steps][::2] == [s[0] for s in b.steps][1::2] and len(b.steps) == 4
                assert b.steps[1][1:] == b.steps[3][1:] == (0.0, 0.0, 0.0)
            else:  # the feet alternate, 3-5 steps
                assert C.STEPS[0] <= len(b.steps) <= C.STEPS[1]
                assert all(a[0] != c[0] for a, c in zip(b.steps, b.steps[1:]))
    # A march with a gesture: the march's footholds, and channels on arms or head, never on the legs or spine.
    for i in range(10):
        b = C.sample_behaviour("march_gesture", i, seed=0, duration=7.0)
        assert [s[1:] for s in b.steps] == [(0.0, 0.0, 0.0)] * len(b.steps)
        assert b.channels and not any(is_leg_or_spine(c.joint) for c in b.channels)
        assert all(0.0 < abs(c.amp) + abs(c.bias) for c in b.channels)
    # Walks go forward or backward by 10-15 cm a step, the other foot closing up each time.
    directions = set()
    for i in range(8):
        walk = C.sample_behaviour("walk", i, 0, 8.0)
        length = walk.steps[0][1]
        assert 0.10 <= abs(length) <= 0.15 and walk.steps[1][1] == length
        assert walk.steps[2][1] == pytest.approx(2 * length)
        directions.add(np.sign(length))
    assert directions == {-1.0, 1.0}
    assert C.shrink(walk).steps[0][1] == pytest.approx(0.7 * walk.steps[0][1])
    assert C.timing("walk").swing < C.timing("march").swing
    # A turn rotates both feet a pair at a time, further with each pair.
    turn = C.sample_behaviour("turn", 0, 0, 8.0)
    assert turn.steps[0][3] == turn.steps[1][3] and 0.075 <= abs(turn.steps[0][3]) <= 0.15
    assert turn.steps[2][3] == pytest.approx(2 * turn.steps[0][3])


@pytest.fixture(scope="module")
def march(tmp_path_factory):
    h = Humanoid()
    statics = Statics(h)
    standing = build_standing(h, cache_dir=tmp_path_factory.mktemp("standing"))
    behaviour = C.sample_behaviour("march", 0, seed=0, duration=8.0)
    return h, statics, standing, behaviour, track(h, statics, standing, behaviour)


def test_single_support_pose_is_flat_footed_with_the_centre_of_mass_on_target(march):
    h, statics, standing, behaviour, _ = march
    plan = C.step_plan(standing, behaviour)
    poses = C.solve_poses(h, statics, standing, behaviour)
    swing = behaviour.steps[0][0]
    stance = "r" if swing == "l" else "l"
    k = int(np.flatnonzero(plan.feet[swing][:, 3] >= TIMING.lift - 1e-9)[0]) // C.KEYFRAME_EVERY * C.KEYFRAME_EVERY
    statics.kinematics(poses[k])
    assert np.abs(statics.sole(stance)[:, 2]).max() < 1e-4  # all 7 points on the floor
    assert np.abs(statics.sole(swing)[:, 2] - plan.feet[swing][k, 3]).max() < 1e-4  # lifted flat
    np.testing.assert_allclose(statics.com()[:2], plan.com[k], atol=1e-4)


def clean_rollout(h, tracked):
    """The whole clip with the clean label; per frame whether each foot touches the floor, the
    pelvis heading (its forward axis in the ground plane), the feet's and the pelvis's ground position."""
    d = h.new_data()
    tracked.expert.reset(d, 0)
    touching, heading, feet, pelvis = [], [], [], []
    foot_bodies = [h.body_names.index(f"{s}foot") for s in "lr"]
    for k in range(tracked.behaviour.n_frames - 1):
        h.step(d, tracked.expert.label(d, k))
        assert not fallen(h, d), f"{tracked.behaviour.name} fell at {k * CONTROL_TIMESTEP:.2f} s"
        pairs = list(zip(d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]))
        touching.append(
            [
                any(
                    (a in h.sole_geoms[s] and b in h.floor_geoms) or (b in h.sole_geoms[s] and a in h.floor_geoms)
                    for a, b in pairs
                )
                for s in "lr"
            ]
        )
        forward = d.xmat[h.root_body].reshape(3, 3)[:, 2]  # the pelvis's z axis points forward
        heading.append(np.arctan2(forward[1], forward[0]))
        feet.append(d.xpos[foot_bodies, :2].copy())
        pelvis.append(d.xpos[h.root_body, :2].copy())
    return np.array(touching), np.unwrap(heading), np.array(feet), np.array(pelvis)


def longest_run(mask):
    """(length, end) of the longest run of True."""
    best, run, end = 0, 0, 0
    for i, m in enumerate(mask):
        run = run + 1 if m else 0
        if run > best:
            best, end = run, i + 1
    return best, end


def test_march_lifts_each_foot_clear_and_lands_it_while_the_expert_stays_up(march):
    h, statics, _, behaviour, tracked = march
    touching, _, feet, _ = clean_rollout(h, tracked)
    assert touching[:30].all()  # both feet planted before the first step
    for i, side in enumerate("lr"):
        airborne, landed = longest_run(~touching[:, i])
        assert airborne * CONTROL_TIMESTEP >= 0.3, side  # off the floor for 0.3 s
        assert touching[landed : landed + 17, i].all(), side  # then down again for 0.5 s
    # ... where it stood: the swing foot is tracked, not used as a counterweight (5-11 cm off then)
    statics.kinematics(tracked.expert.ref.qpos[-1])
    planned = [statics.d.xpos[h.body_names.index(f"{s}foot"), :2] for s in "lr"]
    assert np.abs(feet[-1] - planned).max() < 0.02


def stepped(march, family):
    """A clean rollout of `family`'s first behaviour that lifts each foot for 0.3 s: (behaviour,
    heading, pelvis) as `clean_rollout` gives them."""
    h, statics, standing, _, _ = march
    behaviour = C.sample_behaviour(family, 0, seed=0, duration=8.0)
    touching, heading, _, pelvis = clean_rollout(h, track(h, statics, standing, behaviour))
    assert all(longest_run(~touching[:, i])[0] * CONTROL_TIMESTEP >= 0.3 for i in range(2))
    return behaviour, heading, pelvis


def test_turn_changes_the_heading_by_the_planned_angle(march):
    behaviour, heading, _ = stepped(march, "turn")
    planned = behaviour.steps[-1][3]  # the last pair's
    assert abs(heading[-1] - heading[0] - planned) < 0.25 * abs(planned)


def test_walk_moves_the_pelvis_by_the_planned_distance(march):
    behaviour, _, pelvis = stepped(march, "walk")
    planned = 0.5 * (behaviour.steps[-1][1] + behaviour.steps[-2][1])  # between the last two footholds
    assert abs(pelvis[-1, 0] - pelvis[0, 0] - planned) < 0.25 * abs(planned)
    assert abs(pelvis[-1, 1] - pelvis[0, 1]) < 0.25 * abs(planned)  # along the heading, not sideways


def test_side_step_sets_the_foot_out_by_the_planned_width_and_back_on_a_held_pelvis(march):
    """The side step ships with the force-aware expert, whose reference keeps the pelvis at one height."""
    h, statics, standing, _, _ = march
    # At 0.7 of its width, as collection resamples it: at full width its clean rollout falls at 17 s.
    behaviour = C.shrink(C.sample_behaviour("side_step", 0, seed=0, duration=8.0))
    tracked = track(h, statics, standing, behaviour)
    assert STEPPING_EXPERTS[SHIPPED_STEPPING_EXPERT["side_step"]].hold_pelvis_height
    # Within 1 cm after the inverse-dynamics re-balance (free, a side step's pelvis height varies by 6 cm).
    assert np.ptp(tracked.expert.ref.qpos[:, 2]) < 0.01
    touching, _, feet, _ = clean_rollout(h, tracked)
    side, _, width, _ = behaviour.steps[0]
    i = "lr".index(side)
    plan = C.step_plan(standing, behaviour)
    out = np.flatnonzero(
        np.isclose(plan.feet[side][:, 1], standing.feet[side].y + width) & (plan.feet[side][:, 3] == 0)
    )
    k = out[len(out) // 2]  # mid-way through the stance on the foot set out
    assert touching[k, i] and abs(feet[k, i, 1] - feet[0, i, 1] - width) < 0.2 * abs(width)
    assert abs(feet[-1, i, 1] - feet[0, i, 1]) < 0.2 * abs(width)  # and back where it stood


def test_every_stepping_family_ships_with_a_named_expert():
    assert set(SHIPPED_STEPPING_EXPERT) == set(LOCOMOTION_FAMILIES)
    assert set(SHIPPED_STEPPING_EXPERT.values()) <= set(STEPPING_EXPERTS)


def test_single_support_leaves_the_stance_ankle_servo_room_to_push(march):
    """The stance foot's twist joint (footrz) carries part of the roll moment of one-leg stance:
    near its limit its servo saturates (activation clipped at 1), the feed-forward is short and no
    feedback is left in that direction."""
    h, _, standing, behaviour, tracked = march
    plan = C.step_plan(standing, behaviour)
    actuators = [h.actuator_names.index(f"{s}footrz") for s in "lr"]
    for i, side in enumerate("lr"):
        alone = plan.left_load == (1.0 if side == "l" else 0.0)  # the other foot in the air
        assert alone.sum() > 10
        assert np.abs(tracked.expert.ref.act[alone, actuators[i]]).max() < 0.97, side


def test_stepping_reference_keeps_its_gains_through_a_file(march, tmp_path):
    h, _, standing, behaviour, tracked = march
    ref = tracked.expert.ref
    assert ref.gains is not None and ref.gains.shape[1:] == (56, 2 * h.model.nv + h.model.na)
    np.savez(tmp_path / "ref.npz", **ref.arrays())
    again = track(h, Statics(h), standing, behaviour, Reference.load(np.load(tmp_path / "ref.npz")))
    d1, d2 = h.new_data(), h.new_data()
    tracked.expert.reset(d1, 40)
    again.expert.reset(d2, 40)
    for k in (40, 100, 101, 250):  # knots and frames between them
        np.testing.assert_array_equal(tracked.expert.label(d1, k), again.expert.label(d2, k))
    # Between two knots the feedback is the linear interpolation of their gains.
    i = len(ref.knots) // 2  # mid-clip: the reference moves there
    a, b = ref.knots[i], ref.knots[i + 1]
    k = (a + b) // 2
    w = (k - a) / (b - a)
    tracked.expert.reset(d1, k - 10)  # a state off frame k's reference
    nv = h.model.nv
    error = np.zeros(2 * nv + h.model.na)
    mujoco.mj_differentiatePos(h.model, error[:nv], 1.0, ref.qpos[k], d1.qpos)
    error[nv : 2 * nv], error[2 * nv :] = d1.qvel - ref.qvel[k], d1.act - ref.act[k]
    gain = (1.0 - w) * ref.gains[i].astype(np.float64) + w * ref.gains[i + 1].astype(np.float64)
    assert 0.0 < w < 1.0 and np.abs(gain @ error).max() > 1e-3
    np.testing.assert_allclose(tracked.expert.label(d1, k), np.clip(ref.ctrl[k] - gain @ error, -1.0, 1.0), atol=1e-9)


def test_make_locomotion_measures_candidates_without_writing_a_dataset(tmp_path, capsys):
    from hmg.__main__ import main

    measure = ["locomotion", "--scale", "smoke", "--runs", str(tmp_path), "--rollouts", "1", "--families"]
    assert main([*measure, "moonwalk"]) == 2
    assert "unknown ['moonwalk']" in capsys.readouterr().err
    assert main([*measure, "march", "--expert", "nobody"]) == 2
    assert "--expert 'nobody'" in capsys.readouterr().err
    assert main([*measure, "march"]) == 0
    figures = tmp_path / "smoke" / "figures"
    table = (figures / "locomotion_quality.md").read_text()
    assert "| march " in table and "build_cpu_s" in table and "without writing a dataset" in table
    per_clip = pd.read_csv(figures / "locomotion_quality_per_clip.csv")
    assert len(per_clip) == 2  # smoke: 1 training + 1 validation behaviour per family
    # A march's reference asks no leg or spine servo for more than it can exert.
    assert (per_clip["leg_spine_feedforward_at_limit"] == 0.0).all()
    # The measured variant goes to its own table, named in its caption.
    assert main([*measure, "march", "--expert", "force_aware"]) == 0
    assert "Stepping expert `force_aware`" in (figures / "locomotion_quality_force_aware.md").read_text()
    assert "force_aware" not in (figures / "locomotion_quality.md").read_text()
    assert not (tmp_path / "smoke" / "data").exists()


# Pass `make locomotion` (experts built without resampling) but not the dataset's own expert-quality
# table: collection shrinks a behaviour whose clean rollout falls over its whole plan, and the shrunk
# side steps and gesture marches fall more often (side step 43/64, march with a gesture 48/64, in the
# 52-behaviour build of docs/decision-log.md, 2026-12-18).
FAIL_ONCE_RESAMPLED = {"side_step", "march_gesture"}


def test_default_dataset_ships_only_the_stepping_families_that_pass():
    """A stepping family belongs in the default dataset when its expert keeps >= 80 % of the noisy
    rollouts up in the committed `make locomotion` table (and in the dataset's expert-quality table,
    where it is resampled as collection does), and not otherwise."""
    table = pd.read_csv(FIGURES / "locomotion_quality.csv").set_index("family").drop("all")
    assert set(table.index) == set(LOCOMOTION_FAMILIES)
    passing = set(table.index[table["noisy survival"] >= 0.8])
    shipped = set(load_params("default").data.families) & set(LOCOMOTION_FAMILIES)
    assert shipped == passing - FAIL_ONCE_RESAMPLED
    quality = pd.read_csv(FIGURES / "expert_quality.csv").set_index("family")
    assert (quality.loc[sorted(shipped), "noisy survival"] >= 0.8).all()
    assert "walk" in shipped
