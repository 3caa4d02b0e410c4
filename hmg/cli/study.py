"""The study's verbs: the recipe sweep, a rerun's check against the committed figures, and the executed notebooks
copied beside the figures."""

from __future__ import annotations

from pathlib import Path

from hmg.cli import common
from hmg.config import load_params
from hmg.paths import RunPaths


def calibrate(args) -> int:
    from hmg.study.calibrate import calibrate as sweep  # noqa: PLC0415
    from hmg.study.study import open_study  # noqa: PLC0415

    study = open_study(args.scale, args.runs)
    study.paths.require_data()
    print(sweep(study, progress=not args.quiet).to_string(index=False))
    return 0


def add_calibrate(verb) -> None:
    """`calibrate` and its options."""
    p = verb(calibrate, "the sweep that chose the scale's training recipe (make calibrate)")
    common(p)


def verify(args) -> int:
    from hmg.study.verify import Reference, summary  # noqa: PLC0415
    from hmg.study.verify import verify as compare  # noqa: PLC0415

    params = load_params(args.scale)
    committed = RunPaths.for_scale(params.scale, args.runs).figures
    figures = Path(args.figures) if args.figures else committed
    spec = args.reference or ("git:HEAD" if params.scale == "default" else None)
    if spec is None:
        raise ValueError(
            f"--scale {args.scale}: its figures are not committed; give --reference DIR "
            "(tests/fixtures/smoke_figures holds a smoke run's)"
        )
    result = compare(figures, Reference(spec, committed))
    print(summary(result))
    return 0 if result.same_verdicts else 1


def add_verify(verb) -> None:
    """`verify` and its options."""
    p = verb(verify, "compare regenerated figures with the committed ones: verdicts, intervals, files (make verify)")
    common(p, quiet=False)
    p.add_argument("--figures", default=None, help="the figures to check (default: the scale's figures directory)")
    p.add_argument(
        "--reference",
        default=None,
        help="a directory of figures, or git:REV for the figures committed at REV (default for the default scale: "
        "git:HEAD)",
    )


def publish(args) -> int:
    from hmg.study.publish import publish_notebook  # noqa: PLC0415

    params = load_params(args.scale)
    figures = RunPaths.for_scale(params.scale, args.runs).figures
    for notebook in args.notebooks:
        print(publish_notebook(notebook, figures))
    return 0


def add_publish(verb) -> None:
    """`publish` and its options."""
    p = verb(
        publish,
        "copy executed notebooks into the scale's figures/notebooks/ with their paths made relative, to read in "
        "JupyterLab (make figures does it)",
    )
    p.add_argument("notebooks", nargs="+", metavar="NOTEBOOK", help="executed notebooks (runs/<scale>/notebooks/)")
    common(p, quiet=False)


def progress(args) -> int:
    from hmg.study import progress as make_progress  # noqa: PLC0415

    params = load_params(args.scale)
    paths = RunPaths.for_scale(params.scale, args.runs)
    paths.notebooks.mkdir(parents=True, exist_ok=True)
    if args.action == "start":
        print(make_progress.start(args.step, paths.figures, paths.notebooks, args.steps), flush=True)
    else:
        seconds = make_progress.done(args.step, paths.figures, paths.notebooks)
        print(f"make: {args.step} took {seconds / 60:.1f} min")
    return 0


def add_progress(verb) -> None:
    """`progress` and its options."""
    p = verb(
        progress,
        "a step of make starts or ends: the whole make's time left from the last make's step times "
        "(<figures>/make_times.*), which each step's end updates (make runs it)",
    )
    p.add_argument(
        "action", choices=("start", "done"), help="the step starts (write its plan) or ends (record its time)"
    )
    p.add_argument("step", help="data or a notebook's name (03_models)")
    p.add_argument(
        "--steps", nargs="+", default=None, help="the make's steps in order (default: data and every notebook)"
    )
    common(p, quiet=False)
