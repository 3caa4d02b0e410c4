"""The verbs of the data: build or link a scale's data, its stand-in of the release, the expert's locomotion
measurements, and the check of a MoCapAct-layout directory."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

from hmg.cli import common, runs
from hmg.config import FAMILIES, LOCOMOTION_FAMILIES, load_params


def data(args) -> int:
    from hmg.sim import collect  # noqa: PLC0415 (a verb loads only its own stage)
    from hmg.sim.quality import expert_quality_table  # noqa: PLC0415

    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    params = load_params(args.scale)
    paths = runs(params, args)
    mocapact_dir = args.mocapact_dir or params.data.mocapact_dir
    if mocapact_dir:
        collect.link_mocapact(mocapact_dir, paths)
        return 0
    if params.scale == "paper":
        raise ValueError(
            "the paper scale reads the real MoCapAct data: give --mocapact-dir DIR (make data "
            "SCALE=paper MOCAPACT=DIR) with DIR/small and DIR/large"
        )
    rows = collect.collect(params.data, paths, progress=not args.quiet)
    expert_quality_table(rows, paths.figures, params)
    return 0


def add_data(verb) -> None:
    """`data` and its options."""
    p = verb(data, "build the embedded expert dataset of a scale (make data), or link the real MoCapAct files")
    common(p)
    p.add_argument(
        "--mocapact-dir",
        default=None,
        help="a directory with the real MoCapAct small/ and large/ (overrides data.mocapact_dir of the params file)",
    )


def standin(args) -> int:
    from hmg.sim.standin import write_standin  # noqa: PLC0415

    params = load_params(args.scale)
    if params.data.mocapact_dir:
        raise ValueError(f"--scale {args.scale}: its data is linked MoCapAct data; a stand-in is made of embedded data")
    paths = runs(params, args)
    if not (paths.data / ".done").is_file():
        raise FileNotFoundError(
            f"{paths.data}: no finished embedded collection, expected `make data SCALE={params.scale}`"
        )
    if args.workers < 1:
        raise ValueError(f"--workers: {args.workers}, expected >= 1")
    out = Path(args.out) if args.out else paths.root / "standin"
    write_standin(paths.data, paths.clips, out, args.copies, args.repeat, args.workers, progress=not args.quiet)
    print(out)
    return 0


def add_standin(verb) -> None:
    """`standin` and its options."""
    p = verb(standin, "write a scale's embedded rollouts in the MoCapAct release's layout, 2868 columns (make standin)")
    common(p)
    p.add_argument("--out", default=None, help="the stand-in directory (default: runs/<scale>/standin)")
    p.add_argument(
        "--copies", type=int, default=1, help="each clip file this many times, as <clip>_copy<k> (default: 1)"
    )
    p.add_argument("--repeat", type=int, default=1, help="each snippet's rollouts this many times (default: 1)")
    p.add_argument("--workers", type=int, default=2, help="processes over clip files (default: 2)")


def locomotion(args) -> int:
    from hmg.sim import collect  # noqa: PLC0415
    from hmg.sim.expert import STEPPING_EXPERTS  # noqa: PLC0415
    from hmg.sim.quality import expert_quality_table  # noqa: PLC0415

    params = load_params(args.scale)
    paths = runs(params, args)
    if args.expert not in ("shipped", *STEPPING_EXPERTS):
        raise ValueError(f"--expert {args.expert!r}: expected shipped or one of {sorted(STEPPING_EXPERTS)}")
    if args.rollouts < 1:
        raise ValueError(f"--rollouts: expected at least 1, got {args.rollouts}")
    unknown = [f for f in args.families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"--families: unknown {unknown}, expected some of {', '.join(FAMILIES)}")
    params = dataclasses.replace(params, data=dataclasses.replace(params.data, quality_rollouts=args.rollouts))
    rows = collect.measure_candidates(params.data, tuple(args.families), paths, args.expert, not args.quiet)
    name = "locomotion_quality" + ("" if args.expert == "shipped" else f"_{args.expert}")
    print(expert_quality_table(rows, paths.figures, params, name=name, expert=args.expert).to_string())
    return 0


def add_locomotion(verb) -> None:
    """`locomotion` and its options."""
    p = verb(locomotion, "measure the expert on locomotion families without writing a dataset (make locomotion)")
    common(p)
    p.add_argument(
        "--families",
        nargs="+",
        default=list(LOCOMOTION_FAMILIES),
        metavar="FAMILY",
        help=f"the families to measure (default: {' '.join(LOCOMOTION_FAMILIES)})",
    )
    p.add_argument("--rollouts", type=int, default=8, help="noisy 10-s rollouts per behaviour (default: 8)")
    p.add_argument(
        "--expert",
        default="shipped",
        help="shipped (each family's own, the default) or a stepping expert of "
        "hmg.sim.expert.STEPPING_EXPERTS on every family (it writes locomotion_quality_<expert>)",
    )


def inspect(args) -> int:
    from hmg.mocapact.dataset import inspect_directory, summary  # noqa: PLC0415
    from hmg.mocapact.layout import CONTEXT  # noqa: PLC0415

    if args.workers < 1:
        raise ValueError(f"--workers: {args.workers}, expected >= 1")
    infos, values = inspect_directory(args.data_dir, not args.no_values, args.workers)
    info = summary(infos)
    if not args.no_values:
        info["values_checked"] = values
    if args.json:
        print(json.dumps(info))
    else:
        print(
            f"{args.data_dir}: {info['clips']} clips, {info['snippets']} snippets, {info['episodes']} episodes, "
            f"{info['transitions']} transitions, {info['windows']} windows of {CONTEXT} steps; "
            f"obs {info['obs_dim']} of proprio {info['proprio_dims']}, act {info['act_dim']}"
            + ("" if args.no_values else f"; {info['values_checked']} values read, all finite")
        )
    return 0


def add_inspect(verb) -> None:
    """`inspect` and its options."""
    p = verb(
        inspect,
        "check a MoCapAct-layout directory (layout, shapes, finite values) and count its clips, snippets, "
        "episodes and windows",
    )
    p.add_argument("data_dir", help="a directory of MoCapAct-layout clip files")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument(
        "--no-values",
        action="store_true",
        help="check the layout and shapes only, not that every observation and action the GPT reads is finite",
    )
    p.add_argument("--workers", type=int, default=2, help="processes that read the values (default: 2)")
