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
    upto = curve(values)
    assert not rule.stops(upto[:29]) and rule.stops(upto[:30])  # steps 1450 and 1500
    assert not rule.stops([*upto[:30], (1525, 0.5)])  # only at a validation interval
    assert replay(StoppingRule(patience=0), curve(values)) is None  # patience 0: to the cap


def test_a_rule_that_never_fires_within_the_curve_says_so():
    assert replay(StoppingRule(patience=4), curve([5, 4, 3, 2, 1])) is None


def test_a_rule_with_progress_waits_until_the_trend_has_flattened():
    """A slowly falling curve with bumps: patience alone stops on the first bump; with `progress` the run
    goes on while its best falls by more than that share over the last third of its steps."""
    trend = [1 + 10 / (10 + i) for i in range(300)]  # falls fast, then slowly, towards 1
    values = [v * (1.05 if i % 6 == 5 else 1.0) for i, v in enumerate(trend)]  # a bump every sixth validation
    patience = replay(StoppingRule(patience=1, interval=50), curve(values))
    flat = replay(StoppingRule(patience=1, interval=50, progress=0.02), curve(values))
    assert patience["stop"] < flat["stop"]
    steps = [s for s, _ in curve(values)]
    at = steps.index(flat["stop"])
    earlier = min(v for s, v in curve(values)[: at + 1] if s <= flat["stop"] * 2 / 3)
    assert flat["best"] >= 0.98 * earlier  # it stopped with less than 2 % over the last third
    before = steps.index(flat["stop"]) - 1
    assert not StoppingRule(patience=1, interval=50, progress=0.02).stops(curve(values)[: before + 1])
    assert "over the last third" in StoppingRule(4, progress=0.01).name


def test_progress_alone_does_not_stop_a_run_without_patience():
    assert replay(StoppingRule(patience=0, progress=0.5), curve([1.0] * 50)) is None


def test_a_rule_with_a_trend_waits_until_its_last_half_predicts_less_than_its_share():
    """A curve like a / sqrt(t) + c with bumps: the straight line through MSE against log(step) over the last
    half predicts the fall to 1.5 x the steps; the run stops once that is under `trend` of its best, where
    patience alone stops on an early bump."""
    from hmg.learn.stopping import predicted_fall

    steps = [50 * (i + 1) for i in range(400)]
    values = [(1 + 2 / (s / 50) ** 0.5) * (1.04 if i % 7 == 6 else 1.0) for i, s in enumerate(steps)]
    rule = StoppingRule(patience=1, interval=50, trend=0.03)
    r = replay(rule, list(zip(steps, values)))
    at = steps.index(r["stop"])
    assert predicted_fall(list(zip(steps, values))[: at + 1], 50) < 0.03 * r["best"]
    assert predicted_fall(list(zip(steps, values))[:at], 50) >= 0.03 * min(values[:at])  # not one validation sooner
    assert r["gain"] < 0.03  # and what going on finds agrees with the prediction, on a curve of that shape
    assert replay(StoppingRule(patience=1, interval=50), list(zip(steps, values)))["stop"] < r["stop"]
    flat = [(50 * (i + 1), 1.0) for i in range(10)]
    assert predicted_fall(flat, 50) == pytest.approx(0.0, abs=1e-12) and predicted_fall(flat[:2], 50) == float("inf")
    assert "trend predicts < 3%" in rule.name
