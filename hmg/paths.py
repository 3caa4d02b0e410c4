"""Where every artefact of a scale lives: one place, so notebooks, Make and tests agree."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PARAMS = ROOT / "params"
FIGURES = ROOT / "figures"


def project_path(path: str | os.PathLike) -> Path:
    """A path that a params file gives: absolute, or relative to the project's root."""
    return ROOT / Path(path).expanduser()


def expert_reference(clips_dir: str | os.PathLike, clip: str) -> Path:
    """A behaviour's tracking reference and gains, written by the collection (`<clip>.expert.npz`)."""
    return Path(clips_dir) / f"{clip}.expert.npz"


@dataclass(frozen=True)
class RunPaths:
    scale: str
    root: Path

    @staticmethod
    def for_scale(scale: str, runs: str | os.PathLike | None = None) -> "RunPaths":
        base = Path(runs) if runs is not None else Path(os.environ.get("HMG_RUNS", ROOT / "runs"))
        return RunPaths(scale, base / scale)

    @property
    def clips(self) -> Path:
        """Reference behaviours: dm_control mocap files and the expert's tracking references."""
        return self.root / "clips"

    @property
    def data(self) -> Path:
        return self.root / "data"

    def dataset(self, name: str) -> Path:
        """A MoCapAct-layout rollout directory (`small` or `large`)."""
        return self.data / name

    @property
    def models(self) -> Path:
        """Training runs, one directory each."""
        return self.root / "models"

    @property
    def evaluation(self) -> Path:
        """Saved evaluation records."""
        return self.root / "evaluation"

    @property
    def calibration(self) -> Path:
        """`make calibrate`'s training runs."""
        return self.root / "calibration"

    @property
    def notebooks(self) -> Path:
        """Executed notebooks (Make's targets)."""
        return self.root / "notebooks"

    def made_from_data(self) -> tuple[Path, ...]:
        """What is trained or evaluated on the data: stale once the data is rebuilt."""
        return self.models, self.evaluation, self.calibration, self.notebooks

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    @property
    def figures(self) -> Path:
        """The default scale's figures are the committed ones; other scales keep their own."""
        return FIGURES if self.scale == "default" else self.root / "figures"
