"""The standing equilibrium and the closed-loop expert: it balances because of its feedback."""
import numpy as np
import pytest

from hmg.balance import Statics
from hmg.expert import Reference, TrackingExpert, build_standing, fallen
from hmg.humanoid import Humanoid


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    h = Humanoid()
    return h, Statics(h), build_standing(h, cache_dir=tmp_path_factory.mktemp("standing"))


def standing_reference(h, standing, n):
    return Reference(np.tile(standing.qpos, (n, 1)), np.zeros((n, h.model.nv)),
                     np.tile(standing.ctrl, (n, 1)), np.tile(standing.ctrl, (n, 1)))


def test_equilibrium_is_flat_footed_and_carried_by_the_contacts(rig):
    h, statics, standing = rig
    residual = statics.inverse(standing.qpos)
    assert np.abs(residual[:6]).max() < 1e-2  # N and N·m on the free joint: the floor carries 70 kg
    statics.kinematics(standing.qpos)
    for side in "lr":
        assert np.ptp(statics.sole(side)[:, 2]) < 1e-4  # all 7 sole points at one height
    assert np.abs(standing.gain[:, :2]).max() < 1e-6  # translation-invariant: no root x/y feedback


def test_cached_standing_is_reused(rig, tmp_path):
    h, _, standing = rig
    first = build_standing(h, cache_dir=tmp_path)
    again = build_standing(h, cache_dir=tmp_path)
    np.testing.assert_array_equal(first.gain, again.gain)
    np.testing.assert_allclose(first.gain, standing.gain, atol=1e-9)


def run(h, expert, steps, noise, seed, feedback=True):
    d = h.new_data()
    expert.reset(d, 0)
    rng = np.random.default_rng(seed)
    for k in range(steps):
        a = expert.label(d, k) if feedback else expert.feedforward(k)
        h.step(d, np.clip(a + noise * rng.standard_normal(56), -1, 1))
        if fallen(h, d):
            return k + 1
    return steps


def test_feedback_keeps_it_standing_under_noise_where_feedforward_falls(rig):
    h, _, standing = rig
    steps = 200  # 6 s
    expert = TrackingExpert(h, standing, standing_reference(h, standing, steps))
    assert all(run(h, expert, steps, 0.1, seed) == steps for seed in range(2))
    assert run(h, expert, steps, 0.1, 0, feedback=False) < steps
    # Same seed, same rollout.
    assert run(h, expert, 60, 0.1, 5) == run(h, expert, 60, 0.1, 5)
