"""Early stopping: when a run has waited long enough after its best validation.

One rule for the training loop and for the calibration that chose it (which replays candidate rules on
the validation curves of runs that trained on well past their best): a run stops at a validation step
that lies `patience` validations and `share` of the best's step beyond its best validation, none of them
better. A fixed patience (share 0) suits a short run; on a long one, whose validation MSE falls by less per
few hundred steps than it wobbles, the wait grows with the steps it took to get there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class StoppingRule:
    patience: int
    """Validations without a new best (0: the run trains to its cap)."""
    share: float = 0.0
    """The wait is also at least this share of the best's step."""
    interval: int = 50
    """Steps between validations."""

    def wait(self, best_step: int) -> float:
        """Steps a run waits after its best validation before it stops."""
        return max(self.patience * self.interval, self.share * best_step)

    def stops(self, step: int, best_step: int) -> bool:
        """Whether a run at `step` (after its validation there) whose best is at `best_step` stops."""
        return (
            self.patience > 0
            and best_step >= 0
            and step % self.interval == 0
            and step - best_step >= self.wait(best_step)
        )

    @property
    def name(self) -> str:
        fixed = f"patience {self.patience}"
        return fixed if not self.share else f"{fixed} or {self.share:.0%} of the best's step, the longer"


def replay(rule: StoppingRule, curve: list[tuple[int, float]]) -> dict | None:
    """Where `rule` would have stopped a run whose validations are `curve` ((step, MSE), in order): its stop,
    its best then, and what the run found by half as many steps again (the check: `gain`, the share by which
    the best fell after the stop; `covered`, whether the curve reaches 1.5 x the stop). None: the rule does
    not stop within the curve."""
    best, best_step = math.inf, -1
    for step, mse in curve:
        if mse < best:
            best, best_step = mse, step
        if rule.stops(step, best_step):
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
