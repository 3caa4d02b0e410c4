"""Early stopping: when a run has waited long enough after its best validation.

One rule for the training loop and for the calibration that chose it (which replays candidate rules on
the validation curves of runs that trained on well past their best): a run stops at a validation step
that lies `patience` validations and `share` of the best's step beyond its best validation, none of them
better, and (with `progress`) once its best has fallen by less than that share over the last third of its
steps. A fixed patience suits a short run; on a long one, whose validation MSE falls by less per few hundred
steps than it wobbles, the wait grows with the steps it took to get there, or the run waits until its trend
has flattened, so that it does not stop on a bump.
"""

from __future__ import annotations

from dataclasses import dataclass

PROGRESS_WINDOW = 1 / 3
"""The share of its steps over which a run's progress is measured: the last third, as long as two thirds of
the half-again that the calibration's check continues a stopped run for."""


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

    def wait(self, best_step: int) -> float:
        """Steps a run waits after its best validation before it stops."""
        return max(self.patience * self.interval, self.share * best_step)

    def stops(self, validations: list[tuple[int, float]]) -> bool:
        """Whether a run whose validations so far are `validations` ((step, MSE), in order; the last one
        just made) stops there."""
        if self.patience <= 0 or not validations or validations[-1][0] % self.interval:
            return False
        step = validations[-1][0]
        best, best_step = min((mse, s) for s, mse in validations)  # ties: the earliest, as training keeps it
        if step - best_step < self.wait(best_step):
            return False
        if not self.progress:
            return True
        earlier = [mse for s, mse in validations if s <= step * (1 - PROGRESS_WINDOW)]
        return bool(earlier) and best >= (1 - self.progress) * min(earlier)

    @property
    def name(self) -> str:
        name = f"patience {self.patience}"
        if self.share:
            name += f" or {self.share:.0%} of the best's step, the longer"
        if self.progress:
            name += f", once the best fell by < {self.progress:.0%} over the last third"
        return name


def replay(rule: StoppingRule, curve: list[tuple[int, float]]) -> dict | None:
    """Where `rule` would have stopped a run whose validations are `curve` ((step, MSE), in order): its stop,
    its best then, and what the run found by half as many steps again (the check: `gain`, the share by which
    the best fell after the stop; `covered`, whether the curve reaches 1.5 x the stop). None: the rule does
    not stop within the curve."""
    for i, (step, _) in enumerate(curve):
        if rule.stops(curve[: i + 1]):
            best, best_step = min((mse, s) for s, mse in curve[: i + 1])
            later = [m for s, m in curve if step < s <= 1.5 * step]
            after = min([best, *later])
            return {
                "stop": step,
                "best step": best_step,
                "best": best,
                "best by 1.5 x stop": after,
                "gain": 1 - after / best,
                "covered": curve[-1][0] >= 1.5 * step,
            }
    return None
