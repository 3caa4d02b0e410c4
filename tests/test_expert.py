"""The standing equilibrium and the closed-loop expert: it balances because of its feedback."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from hmg.sim import expert
from hmg.sim.balance import Statics
from hmg.sim.expert import (
    STEPPING_EXPERTS,
    LQRConfig,
    Reference,
    SteppingConfig,
    TrackingExpert,
    build_standing,
    fallen,
    foot_load_jacobian,
    foot_loads,
    linearise,
    lqr_gain,
    solve_riccati,
)
from hmg.sim.humanoid import Humanoid


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    h = Humanoid()
    return h, Statics(h), build_standing(h, cache_dir=tmp_path_factory.mktemp("standing"))


def standing_reference(h, standing, n):
    return Reference(
        np.tile(standing.qpos, (n, 1)),
        np.zeros((n, h.model.nv)),
        np.tile(standing.ctrl, (n, 1)),
        np.tile(standing.ctrl, (n, 1)),
    )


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


def test_foot_loads_carry_the_weight_and_their_jacobian_predicts_a_sinking_body(rig):
    h, _, standing = rig
    d = h.new_data()
    h.set_state(d, standing.qpos, act=standing.ctrl)
    centre = np.array([d.xpos[h.body_names.index(f"{s}foot"), :2] for s in "lr"])
    loads = foot_loads(h, h.model, d, centre)
    weight = h.model.body_subtreemass[h.root_body] * 9.81
    assert loads[0] + loads[3] == pytest.approx(weight, rel=0.05)
    assert loads[0] == pytest.approx(loads[3], rel=0.2)
    F = foot_load_jacobian(h, h.model, standing.qpos, standing.ctrl)
    assert F.shape == (6, 2 * h.model.nv + h.model.na)
    # The whole body 0.1 mm lower: both feet press harder, by what the Jacobian's root-z column says.
    sunk = standing.qpos.copy()
    sunk[2] -= 1e-4
    h.set_state(d, sunk, act=standing.ctrl)
    change = foot_loads(h, h.model, d, centre) - loads
    assert change[0] > 5.0 and change[3] > 5.0
    np.testing.assert_allclose(change, -1e-4 * F[:, 2], rtol=0.05, atol=0.05)


def at_standing(rig):
    """linearise's and lqr_gain's first arguments: the standing equilibrium, the default LQR."""
    h, statics, standing = rig
    return h, statics, standing.qpos, standing.ctrl, LQRConfig()


def test_relative_swing_foot_cost_leaves_a_rigidly_displaced_body_alone(rig):
    h, statics, standing = rig
    shift = np.zeros(2 * h.model.nv + h.model.na)
    shift[1] = 0.01  # the whole body 1 cm sideways
    cost = {}
    for relative in (False, True):
        stepping = SteppingConfig(swing_foot_relative=relative)
        _, _, Q, _, _ = linearise(*at_standing(rig), load={"l": 1.0, "r": 0.0}, floating="r", stepping=stepping)
        cost[relative] = shift @ Q @ shift
    assert cost[False] == pytest.approx(SteppingConfig().swing_foot_weight * 1e-4, rel=1e-3)
    assert abs(cost[True]) < 1e-6 * cost[False]


def test_force_aware_gain_penalises_the_foot_loads_and_still_solves_its_riccati_equation(rig):
    h, statics, standing = rig
    load = {"l": 0.5, "r": 0.5}
    kwargs = dict(load=load, ctrl=standing.ctrl)
    plain = lqr_gain(*at_standing(rig), **kwargs)
    aware = STEPPING_EXPERTS["force_aware"]
    _, _, _, R, N = linearise(*at_standing(rig), stepping=aware, **kwargs)
    assert np.abs(R - np.eye(h.model.nu)).max() > 1e-3 and np.abs(N).max() > 1e-3
    gain = lqr_gain(*at_standing(rig), stepping=aware, **kwargs)
    assert np.linalg.norm(gain - plain) > 0.1 * np.linalg.norm(plain)
    unweighted = replace(aware, contact_force_weight=0.0, swing_foot_relative=False)
    np.testing.assert_array_equal(lqr_gain(*at_standing(rig), stepping=unweighted, **kwargs), plain)


def test_riccati_by_doubling_matches_scipys_qz_and_refuses_an_unstabilisable_system(rig, monkeypatch):
    h, statics, standing = rig
    load, aware = {"l": 0.5, "r": 0.5}, STEPPING_EXPERTS["force_aware"]
    A, B, Q, R, N = linearise(*at_standing(rig), load=load, ctrl=standing.ctrl, stepping=aware)
    g = np.sqrt(LQRConfig().discount)
    P_qz = solve_discrete_are(g * A, g * B, Q, R, s=N)
    with monkeypatch.context() as m:  # doubling alone: the QZ fallback would fail loudly
        m.setattr(expert, "solve_discrete_are", lambda *a, **k: pytest.fail("fell back on QZ"))
        P, K = solve_riccati(g * A, g * B, Q, R, N)
    assert np.abs(P - P_qz).max() < 1e-8 * np.abs(P_qz).max()
    assert np.abs(np.linalg.eigvals(g * (A - B @ K))).max() < 1.0
    # An unstable mode that the input cannot reach: no stabilising solution exists.
    with pytest.raises(np.linalg.LinAlgError):
        solve_riccati(np.diag([1.2, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))
