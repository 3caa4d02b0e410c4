"""Early stopping: when a run has waited long enough after its best validation.

One rule for the training loop and for the calibration that chose it (which replays candidate rules on
the validation curves of runs that trained on well past their best): a run stops at a validation step
that lies `patience` validations and `share` of the best's step beyond its best validation, none of them
better, and (with `progress`) once its best has fallen by less than that share over the last third of its
steps, and (with `trend`) once the trend of its last half predicts less than that share over half as many
steps again. A fixed patience suits a short run; on a long one, whose validation MSE falls by less per few
hundred steps than it wobbles, the wait grows with the steps it took to get there, or the run waits until its
trend has flattened, so that it does not stop on a bump.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hmg.config.train import STOPPING_FIELDS

PROGRESS_WINDOW = 1 / 3
"""The share of its steps over which a run's progress is measured: the last third, as long as two thirds of
the half-again that the calibration's check continues a stopped run for."""

TREND_WINDOW = 1 / 2
"""The share of its steps that a run's trend is fitted on: the last half, so that a plateau of a few
validations between two descents does not read as the end (docs/decision-log.md, 2026-12-24)."""
CHECK_SPAN = 1.5
"""The calibration's check continues a stopped run to this multiple of its steps."""


@dataclass(frozen=True)
class StoppingRule:
    patience: int
    """Validations without a new best (0: the run trains to its cap)."""
    share: float = 0.0
    """The wait is also at least this share of the best's step."""
    interval: int = 50
    """Steps between validations."""
    progress: float = 0.0
    """The run also waits until its best validation MSE has fallen by less than this share over the last
    third of its steps (0: it does not)."""
    trend: float = 0.0
    """The run also waits until a straight line through its validation MSE against the log of the step, fitted
    on the last half of its steps, predicts a fall of less than this share of its best by 1.5 x its steps, the
    span of the calibration's check (0: it does not)."""

    @classmethod
    def of(cls, settings: dict, interval: int) -> StoppingRule:
        """The rule of a run's settings (a TrainConfig's STOPPING_FIELDS, as a dict; absent: off)."""
        patience, share, progress, trend = (settings.get(f, 0) for f in STOPPING_FIELDS)
        return cls(patience, share, interval, progress, trend)

    def wait(self, best_step: int) -> float:
        """Steps a run waits after its best validation before it stops."""
        return max(self.patience * self.interval, self.share * best_step)

    def earliest_stop(self, best_step: int, step: int) -> float:
        """The first validation after `step` at which a run whose best is at `best_step` can stop: the wait past
        its best, and never before its next validation (progress and trend may hold it longer); inf where the
        rule never stops a run (patience 0)."""
        if self.patience <= 0:
            return float("inf")
        waited = best_step + self.wait(best_step)
        return max(step // self.interval + 1, -int(-waited // self.interval)) * self.interval

    def stops(self, validations: list[tuple[int, float]]) -> bool:
        """Whether a run whose validations so far are `validations` ((step, MSE), in order; the last one
        just made) stops there."""
        if self.patience <= 0 or not validations or validations[-1][0] % self.interval:
            return False
        step = validations[-1][0]
        best, best_step = min((mse, s) for s, mse in validations)  # ties: the earliest, as training keeps it
        if step - best_step < self.wait(best_step):
            return False
        if self.progress:
            earlier = [mse for s, mse in validations if s <= step * (1 - PROGRESS_WINDOW)]
            if not earlier or best < (1 - self.progress) * min(earlier):
                return False
        return not self.trend or predicted_fall(validations, self.interval) < self.trend * best

    @property
    def name(self) -> str:
        name = f"patience {self.patience}"
        if self.share:
            name += f" or {self.share:.0%} of the best's step, the longer"
        if self.progress:
            name += f", once the best fell by < {self.progress:.0%} over the last third"
        if self.trend:
            name += f", once the last half's trend predicts < {self.trend:.0%} by 1.5 x the steps"
        return name


def predicted_fall(validations: list[tuple[int, float]], interval: int) -> float:
    """How far the validation MSE falls from the last validation's step to CHECK_SPAN times it, by a least-squares
    line through MSE against log(step) over the validations at `interval` in the last TREND_WINDOW of the steps
    (inf: fewer than three of them, too few for a trend)."""
    step = validations[-1][0]
    recent = [(s, mse) for s, mse in validations if s >= step * (1 - TREND_WINDOW) and s % interval == 0]
    if len(recent) < 3:
        return float("inf")
    x, y = np.log([s for s, _ in recent]), np.array([mse for _, mse in recent])
    slope = np.polyfit(x, y, 1)[0]
    return float(-slope * np.log(CHECK_SPAN))


def replay(rule: StoppingRule, curve: list[tuple[int, float]]) -> dict | None:
    """Where `rule` would have stopped a run whose validations are `curve` ((step, MSE), in order): its stop,
    its best then, and what the run found by half as many steps again (the check: `gain`, the share by which
    the best fell after the stop; `covered`, whether the curve reaches 1.5 x the stop). None: the rule does
    not stop within the curve."""
    for i, (step, _) in enumerate(curve):
        if rule.stops(curve[: i + 1]):
            best, best_step = min((mse, s) for s, mse in curve[: i + 1])
            later = [m for s, m in curve if step < s <= CHECK_SPAN * step]
            after = min([best, *later])
            return {
                "stop": step,
                "best step": best_step,
                "best": best,
                "best by 1.5 x stop": after,
                "gain": 1 - after / best,
                "covered": curve[-1][0] >= CHECK_SPAN * step,
            }
    return None
