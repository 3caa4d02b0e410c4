"""The command line's parts: one module per stage's verbs (`data`, `learn`, `evaluate`, `study`, `bench`), each
verb beside the options it takes; hmg.__main__ puts them together. Bad input ends with one `error: ...` line
and exit status 2."""

from __future__ import annotations

import argparse
from pathlib import Path

from hmg.io import reclaim_temporaries
from hmg.paths import MissingStep, RunPaths, shown

BAD_INPUT = 2


class BadInput(Exception):
    """A command line that cannot run; main prints it as one `error: ...` line."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str):
        raise BadInput(f"{self.prog}: {message}")


def common(p: argparse.ArgumentParser, quiet: bool = True) -> None:
    p.add_argument(
        "--scale",
        default="smoke",
        help="a scale (smoke, default, paper: params/<scale>.yaml) or a params file *.yaml; either way the runs "
        "go to <runs>/<the file's scale:>/ (default: smoke)",
    )
    p.add_argument("--runs", default=None, help="root of the run directories (default: runs/)")
    if quiet:
        p.add_argument("--quiet", action="store_true", help="no progress bars")


def runs(params, args: argparse.Namespace) -> RunPaths:
    """The runs tree of a verb that writes there, cleared first of what a killed run left in it."""
    paths = RunPaths.for_scale(params.scale, args.runs)
    reclaim_temporaries(paths.root, recursive=True)
    return paths


def overrides(args: argparse.Namespace, fields: list[str]) -> tuple[str, dict]:
    """The config fields given on the command line (those left at None come from the params file), and
    where they came from, for error messages."""
    given = {f: getattr(args, f) for f in fields if getattr(args, f) is not None}
    options = ", ".join(f"--{f.replace('_', '-')}" for f in given)
    return (f" with the command line's {options}" if given else ""), given


def require_checkpoint(path: str | None, what: str, command: str) -> None:
    """MissingStep where a checkpoint that a verb was given does not exist, naming the command that makes one."""
    if path and not Path(path).exists():
        raise MissingStep(f"{shown(path)}: no such checkpoint, no {what} there: train one with {command}")
