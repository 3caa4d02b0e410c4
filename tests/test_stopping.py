"""The stopping rule: the one the training loop applies and the calibration replays on saved curves."""

import pytest

from hmg.learn.stopping import StoppingRule, replay


def curve(values, interval=50):
    return [(interval * (i + 1), v) for i, v in enumerate(values)]


def test_a_fixed_patience_stops_that_many_validations_after_the_best():
    rule = StoppingRule(patience=2, interval=50)
    r = replay(rule, curve([5, 4, 3, 3.5, 3.2, 1.0]))
    assert (r["stop"], r["best step"], r["best"]) == (250, 150, 3)  # 2 validations without a better one
    assert r["best by 1.5 x stop"] == 1.0  # steps 300 .. 375: the 1.0 at 300 counts
    assert r["covered"] is False  # the curve ends at 300 < 375


def test_the_check_measures_what_going_on_would_have_found():
    rule = StoppingRule(patience=2, interval=50)
    r = replay(rule, curve([5, 4, 3, 3.5, 3.2, 1.5, 9, 9, 9]))
    assert r["best by 1.5 x stop"] == 1.5 and r["gain"] == pytest.approx(0.5) and r["covered"]


def test_a_growing_patience_waits_a_share_of_the_steps_to_the_best():
    rule = StoppingRule(patience=2, share=0.5, interval=50)
    assert rule.wait(100) == 100 and rule.wait(1000) == 500
    values = [10 - i for i in range(20)] + [0.5] * 12  # best at step 1000, then flat
    r = replay(rule, curve(values))
    assert (r["best step"], r["stop"]) == (1000, 1500)
    assert not rule.stops(1450, 1000) and rule.stops(1500, 1000)
    assert not rule.stops(1525, 1000)  # only at a validation interval
    assert replay(StoppingRule(patience=0), curve(values)) is None  # patience 0: to the cap


def test_a_rule_that_never_fires_within_the_curve_says_so():
    assert replay(StoppingRule(patience=4), curve([5, 4, 3, 2, 1])) is None
