"""The fast observable path agrees with dm_control's own observables and stepping."""

import mujoco
import numpy as np
import pytest

from hmg.mocapact.layout import ACT_DIM, EMBEDDED_OBSERVABLES, GPT_OBSERVABLES, OBS_DIM
from hmg.sim.humanoid import Humanoid


@pytest.fixture(scope="module")
def humanoid():
    return Humanoid()


def dm_control_observation(humanoid, name):
    observable = humanoid.walker.observables.as_dict()[name]
    value = observable.observation_callable(humanoid.env.physics)()  # corruptor included
    return np.asarray(value, dtype=np.float64).reshape(-1)


def test_model_matches_mocapact(humanoid):
    m = humanoid.model
    assert (m.nq, m.nv, m.nu, m.na) == (63, 62, 56, 56)
    assert m.opt.timestep == pytest.approx(0.005)
    np.testing.assert_array_equal(m.actuator_ctrlrange, np.tile([-1.0, 1.0], (ACT_DIM, 1)))
    assert humanoid.actuator_names[:3] == ("headrx", "headry", "headrz")
    assert sum(d for _, d in GPT_OBSERVABLES) == OBS_DIM == 206


def test_observables_match_dm_control_on_random_states(humanoid):
    rng = np.random.default_rng(0)
    d = humanoid.env.physics.data.ptr  # the composer physics' own MjData
    lo, hi = humanoid.joint_range.T
    for _ in range(5):
        qpos = d.qpos.copy()
        qpos[:3] = [rng.normal(0, 0.3), rng.normal(0, 0.3), rng.uniform(0.2, 1.2)]
        quat = rng.normal(size=4)
        qpos[3:7] = quat / np.linalg.norm(quat)
        qpos[humanoid.qpos_idx] = rng.uniform(lo, hi)
        humanoid.set_state(d, qpos, rng.normal(0, 1, humanoid.model.nv), rng.uniform(-1, 1, ACT_DIM))
        ours = humanoid.observables(d)
        for name, dim in EMBEDDED_OBSERVABLES:
            theirs = dm_control_observation(humanoid, "walker/" + name)
            assert ours[name].shape == (dim,), name
            np.testing.assert_allclose(ours[name], theirs, atol=1e-6, err_msg=name)
        assert humanoid.gpt_observation(d).shape == (OBS_DIM,)


def test_stepping_matches_composer_environment(humanoid):
    env = humanoid.env
    env.reset()
    d = humanoid.new_data()
    composer_data = env.physics.data.ptr
    mujoco.mj_copyData(d, humanoid.model, composer_data)  # warm-start included
    rng = np.random.default_rng(1)
    for _ in range(10):
        action = rng.uniform(-1, 1, ACT_DIM)
        timestep = env.step(action)
        humanoid.step(d, action)
        np.testing.assert_array_equal(d.qpos, composer_data.qpos)
        for name, _ in GPT_OBSERVABLES:
            np.testing.assert_allclose(
                humanoid.observables(d)[name], np.ravel(timestep.observation["walker/" + name]), atol=1e-6, err_msg=name
            )


def test_fall_detection(humanoid):
    d = humanoid.new_data()
    qpos = humanoid.env.physics.data.qpos.copy()
    qpos[2] = 0.0  # at identity orientation the walker lies on its back; sink it onto the floor
    humanoid.set_state(d, qpos)
    assert humanoid.non_foot_ground_contact(d)


def test_leg_and_spine_masks_pick_the_heavy_chain(humanoid):
    heavy = {n for n, leg in zip(humanoid.joint_names, humanoid.leg_or_spine_joints) if leg}
    assert {"lfemurrx", "rtibiarx", "ltoesrx", "lowerbackrz", "thoraxry"} <= heavy
    assert not heavy & {"headrx", "lhumerusrz", "rwristry", "lowerneckrx"}
    assert humanoid.leg_or_spine_actuators.sum() == len(heavy)


def test_model_with_a_foot_lifted_leaves_the_model_untouched(humanoid):
    """Standing on the floor, the lifted foot's sole has no contact in the copy and all of them
    in the humanoid's own model, which the copy does not change."""
    from hmg.sim.balance import Statics
    from hmg.sim.expert import standing_equilibrium

    qpos, _, _ = standing_equilibrium(humanoid, Statics(humanoid))

    def sole_contacts(model, side):
        d = mujoco.MjData(model)
        humanoid.set_state(d, qpos, model=model)
        return sum(
            int(c.geom1 in humanoid.sole_geoms[side] or c.geom2 in humanoid.sole_geoms[side])
            for c in d.contact[: d.ncon]
        )

    lifted = humanoid.model_with_foot_lifted("l")
    assert lifted is humanoid.model_with_foot_lifted("l")  # made once
    assert sole_contacts(lifted, "l") == 0 and sole_contacts(lifted, "r") > 0
    assert sole_contacts(humanoid.model, "l") > 0
    assert humanoid.model.geom_contype[humanoid.sole_geoms["l"]].all()
