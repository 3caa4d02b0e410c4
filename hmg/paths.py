"""Where every artefact of a scale lives: one place, so notebooks, Make and tests agree."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PARAMS = ROOT / "params"
FIGURES = ROOT / "figures"
MAKE_STATE = ".make_"
"""The prefix of the files in which a running `make` keeps its plan (hmg.study.progress), in the notebooks
directory: a data rebuild discards the executed notebooks there, not the state of the make that runs it."""


class MissingStep(FileNotFoundError):
    """What a verb or a notebook step reads was never made: one line that names the command that makes it."""


def shown(path: str | os.PathLike) -> str:
    """A path as a message shows it: relative to the project's root where it lies inside."""
    path = Path(path).absolute()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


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

    def make_command(self, target: str, elsewhere: str) -> str:
        """How to make a step's output: the make target where the runs live in the project's runs/, else
        `elsewhere` (a verb or a notebook, for runs kept in another directory)."""
        if self.root.parent.absolute() == (ROOT / "runs").absolute():
            paper_data = (target, self.scale) == ("data", "paper")
            return f"`make {target} SCALE={self.scale}{' MOCAPACT=DIR' if paper_data else ''}`"
        return elsewhere

    def require_data(self) -> None:
        """MissingStep unless the scale's data (Small and Large) was built or linked."""
        missing = next((d for d in (self.data, self.dataset("small"), self.dataset("large")) if not d.exists()), None)
        if missing is not None:
            verb = f"`python -m hmg data --scale {self.scale} --runs {shown(self.root.parent)}`"
            raise MissingStep(f"{shown(missing)} does not exist: build it with {self.make_command('data', verb)}")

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
