"""python -m hmg VERB: the one command line (`python -m hmg --help` lists the verbs, `VERB --help` their
options). Every verb takes `--scale` as a scale name (`params/<name>.yaml`) or a params file; the runs
of either live under `runs/<the file's scale:>/`. Bad input ends with one `error: ...` line and exit
status 2."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import re
import sys
from pathlib import Path

from hmg.config import (
    FAMILIES,
    LOCOMOTION_FAMILIES,
    REGIMES,
    RolloutConfig,
    TrainConfig,
    add_arguments,
    load_params,
)
from hmg.io import reclaim_temporaries
from hmg.paths import MissingStep, RunPaths, shown

BAD_INPUT = 2


class BadInput(Exception):
    """A command line that cannot run; main prints it as one `error: ...` line."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str):
        raise BadInput(f"{self.prog}: {message}")


def _common(p: argparse.ArgumentParser, quiet: bool = True) -> None:
    p.add_argument(
        "--scale",
        default="smoke",
        help="a scale (smoke, default, paper: params/<scale>.yaml) or a params file *.yaml; either way the runs "
        "go to <runs>/<the file's scale:>/ (default: smoke)",
    )
    p.add_argument("--runs", default=None, help="root of the run directories (default: runs/)")
    if quiet:
        p.add_argument("--quiet", action="store_true", help="no progress bars")


def _runs(params, args: argparse.Namespace) -> RunPaths:
    """The runs tree of a verb that writes there, cleared first of what a killed run left in it."""
    paths = RunPaths.for_scale(params.scale, args.runs)
    reclaim_temporaries(paths.root, recursive=True)
    return paths


def _overrides(args: argparse.Namespace, fields: list[str]) -> tuple[str, dict]:
    """The config fields given on the command line (those left at None come from the params file), and
    where they came from, for error messages."""
    given = {f: getattr(args, f) for f in fields if getattr(args, f) is not None}
    options = ", ".join(f"--{f.replace('_', '-')}" for f in given)
    return (f" with the command line's {options}" if given else ""), given


# -- the verbs -------------------------------------------------------------------------------------------
def data(args) -> int:
    from hmg.sim import collect  # noqa: PLC0415 (a verb loads only its own stage)
    from hmg.sim.quality import expert_quality_table  # noqa: PLC0415

    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    params = load_params(args.scale)
    paths = _runs(params, args)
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


def standin(args) -> int:
    from hmg.sim.standin import write_standin  # noqa: PLC0415

    params = load_params(args.scale)
    if params.data.mocapact_dir:
        raise ValueError(f"--scale {args.scale}: its data is linked MoCapAct data; a stand-in is made of embedded data")
    paths = _runs(params, args)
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


def locomotion(args) -> int:
    from hmg.sim import collect  # noqa: PLC0415
    from hmg.sim.expert import STEPPING_EXPERTS  # noqa: PLC0415
    from hmg.sim.quality import expert_quality_table  # noqa: PLC0415

    params = load_params(args.scale)
    paths = _runs(params, args)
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


def train(args) -> int:
    from hmg.learn.train import train as train_run  # noqa: PLC0415

    params = load_params(args.scale)
    source, given = _overrides(args, args.config_fields)
    cfg = params.train_config(args.regime, source, **given)
    paths = _runs(params, args)
    if cfg.data in ("small", "large"):
        paths.require_data()
    if cfg.init and not Path(cfg.init).exists():
        pretrain = f"`python -m hmg train pretrain --scale {params.scale}`"
        raise MissingStep(
            f"no pretraining run at {shown(cfg.init)}: train one with {paths.make_command('pretrain', pretrain)}"
        )
    out = Path(args.out) if args.out else paths.models / cfg.name
    record = train_run(cfg, out, paths, progress=not args.quiet)
    if int(os.environ.get("RANK", 0)) == 0:
        print(json.dumps({"out": str(out), **record}))
    return 0


def evaluate(args) -> int:
    from hmg.evaluate import metrics, records, rollout  # noqa: PLC0415
    from hmg.learn.checkpoint import load_checkpoint, resolve_checkpoint  # noqa: PLC0415
    from hmg.mocapact.dataset import clip_frames, read_split  # noqa: PLC0415
    from hmg.sim import collect  # noqa: PLC0415

    params = load_params(args.scale)
    source, given = _overrides(args, args.config_fields)
    cfg = params.rollout_config(source, **given)
    protocol = args.protocol or f"cli-{args.split}"
    if not re.fullmatch(r"[\w.]+(-[\w.]+)*", protocol) or re.fullmatch(r"train|val|long|push[\d.]+", protocol):
        raise ValueError(
            f"--protocol {protocol!r}: expected a name of letters, digits, _ . or - that is none of the "
            "study's protocols (train, val, push<N>, long), so the study never overwrites the record"
        )
    paths = _runs(params, args)
    paths.require_data()
    if args.model and not Path(args.model).exists():
        models = f"`python -m hmg train REGIME --scale {params.scale}`"
        raise MissingStep(
            f"no trained model at {shown(args.model)}: train it with {paths.make_command('models', models)}"
        )
    data_dir = paths.dataset("large")
    names = read_split(data_dir, args.split)
    run, training_seed = "expert", None
    if args.model:
        checkpoint = resolve_checkpoint(args.model)  # a run's best.pt or last.pt is named by its run directory
        run = checkpoint.parent.name if checkpoint.name in ("best.pt", "last.pt") else checkpoint.stem
        training_seed = load_checkpoint(checkpoint)["train_config"]["seed"]
    if collect.is_linked(paths, params.data):  # MoCapAct data: its clip experts or replays
        data = params.data if args.prompt == "expert" else dataclasses.replace(params.data, experts_dir=None)
        if args.prompt == "expert" and not data.experts_dir:
            raise ValueError(
                f"--prompt expert: {params.path} gives no data.experts_dir (MoCapAct's clip experts); "
                "give it, or --prompt replay"
            )
        plan = rollout.plan_release(data_dir, names, cfg, data, whole=args.model is None)
    else:
        plan = {"episodes": rollout.plan_replays(data_dir, names, cfg) if args.prompt == "replay" else None}
    recs = rollout.evaluate(args.model, clip_frames(data_dir, names), paths.clips, cfg, not args.quiet, **plan)
    out = Path(args.out) if args.out else records.record_path(paths.evaluation, run, protocol, cfg.seed)
    made_by = {"model": args.name or run, "run": run, "training_seed": training_seed}
    made_by |= {"protocol": protocol, "rollout_seed": cfg.seed, "split": args.split}
    records.save_records(recs, out, made_by, config=dataclasses.asdict(cfg))
    print(
        json.dumps(
            {
                "out": str(out),
                "episodes": len(recs),
                "mean_length_s": float(metrics.seconds(recs).mean()),
                "fell": int(sum(r["fell"] for r in recs)),
                "ends_on": sorted({r["ends_on"] for r in recs}),
            }
        )
    )
    return 0


def calibrate(args) -> int:
    from hmg.study.calibrate import calibrate as sweep  # noqa: PLC0415
    from hmg.study.study import open_study  # noqa: PLC0415

    study = open_study(args.scale, args.runs)
    study.paths.require_data()
    print(sweep(study, progress=not args.quiet).to_string(index=False))
    return 0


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


def divergence(args) -> int:
    from hmg.bench.divergence import THRESHOLDS, divergence_table  # noqa: PLC0415
    from hmg.io import save_table  # noqa: PLC0415
    from hmg.mocapact.dataset import read_split  # noqa: PLC0415
    from hmg.sim.clips import family_of  # noqa: PLC0415

    params = load_params(args.scale)
    paths = RunPaths.for_scale(params.scale, args.runs)
    paths.require_data()
    if args.seconds <= 0:
        raise ValueError(f"--seconds {args.seconds}: expected > 0")
    clips = args.clips
    if not clips:  # the first training behaviour of each family
        names = read_split(paths.dataset("large"), "train")
        clips = [next(c for c in names if family_of(c) == f) for f in dict.fromkeys(map(family_of, names))]
    table = divergence_table(paths, clips, args.seconds, (0.0, params.data.noise), params.data.seed)
    caption = (
        f"How far a small difference travels (scale `{params.scale}`): the expert's rollout from each clip's first "
        "reference state beside the same rollout with one joint angle nudged (one ULP, or 1e-6 rad) and the same "
        "execution noise; "
        f"when the largest joint-angle difference first exceeds {', '.join(f'{x:g}' for x in THRESHOLDS)} rad, and "
        f"when each falls (empty: it stands for {args.seconds:g} s). `python -m hmg divergence`."
    )
    save_table(table, paths.figures, "divergence", caption)
    print(table.to_string(index=False))
    return 0


def model(args) -> int:
    from hmg.learn.model import GPT, preset  # noqa: PLC0415

    print(f"parameters: {GPT(preset(args.preset), args.head).n_params()}")
    return 0


def bench(args) -> int:
    from hmg.bench.data import bench_reading  # noqa: PLC0415
    from hmg.bench.rollout import bench_rollout  # noqa: PLC0415
    from hmg.bench.simulation import bench_collection, bench_stepping_expert  # noqa: PLC0415
    from hmg.bench.train import bench_all_training  # noqa: PLC0415
    from hmg.learn.checkpoint import resolve_checkpoint  # noqa: PLC0415
    from hmg.mocapact.dataset import clip_files, clip_frames  # noqa: PLC0415

    if args.seconds <= 0 or args.threads < 1:
        raise ValueError(f"--seconds {args.seconds} and --threads {args.threads}: expected > 0 and >= 1")
    if not args.data:
        RunPaths.for_scale("smoke").require_data()
    data_dir = Path(args.data) if args.data else RunPaths.for_scale("smoke").dataset("large")
    clip_files(data_dir)  # bad input fails before the first benchmark, not minutes into them
    if args.policy and not Path(args.policy).exists():
        raise MissingStep(f"no trained model at {shown(args.policy)}: train it with `make models SCALE=...`")
    if args.policy:
        resolve_checkpoint(args.policy)
    result = {
        "collection": bench_collection(args.seconds),
        "stepping_expert": bench_stepping_expert(),
        "reading": bench_reading(data_dir),
    }
    if args.policy:
        result["rollout"] = bench_rollout(args.policy, data_dir.parent.parent / "clips", clip_frames(data_dir))
    result["training"] = bench_all_training(data_dir, args.threads)
    print(json.dumps(result))
    return 0


def bench_stream(args) -> int:
    from hmg.bench.stream import bench_stream as measure  # noqa: PLC0415
    from hmg.bench.stream import markdown  # noqa: PLC0415

    if min(args.workers) < 1:
        raise ValueError(f"--workers {' '.join(map(str, args.workers))}: expected >= 1")
    rows = measure(args.dirs, args.workers, args.tmp, args.evict)
    print(markdown(rows))
    print(json.dumps({"bench_stream": rows}))
    return 0


def gpu_check(args) -> int:
    from hmg.bench import gpu  # noqa: PLC0415

    device = gpu.resolve_device(args.device)  # no GPU: one error line before anything runs
    os.environ["MUJOCO_GL"] = "disable"  # nothing is rendered: the check must not need the machine's EGL
    result = gpu.run_check(
        device,
        seconds=args.seconds,
        batch=args.batch,
        preset_name=args.preset,
        rollout_batch=args.rollout_batch,
        compile=not args.no_compile,
    )
    print(gpu.markdown(result), end="")
    print(f"wrote {gpu.output_path()}")
    return 0


# -- the parser ------------------------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    top = Parser(prog="python -m hmg", description=__doc__.split("\n\n")[0])
    verbs = top.add_subparsers(dest="verb", required=True, metavar="VERB", parser_class=Parser)

    def verb(fn, help_text: str) -> argparse.ArgumentParser:
        p = verbs.add_parser(fn.__name__, help=help_text, description=help_text)
        p.set_defaults(run=fn)
        return p

    p = verb(data, "build the embedded expert dataset of a scale (make data), or link the real MoCapAct files")
    _common(p)
    p.add_argument(
        "--mocapact-dir",
        default=None,
        help="a directory with the real MoCapAct small/ and large/ (overrides data.mocapact_dir of the params file)",
    )
    p = verb(standin, "write a scale's embedded rollouts in the MoCapAct release's layout, 2868 columns (make standin)")
    _common(p)
    p.add_argument("--out", default=None, help="the stand-in directory (default: runs/<scale>/standin)")
    p.add_argument(
        "--copies", type=int, default=1, help="each clip file this many times, as <clip>_copy<k> (default: 1)"
    )
    p.add_argument("--repeat", type=int, default=1, help="each snippet's rollouts this many times (default: 1)")
    p.add_argument("--workers", type=int, default=2, help="processes over clip files (default: 2)")
    p = verb(locomotion, "measure the expert on locomotion families without writing a dataset (make locomotion)")
    _common(p)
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
    p = verb(train, "train one run: pretrain, finetune or scratch (resumes a killed run)")
    p.add_argument(
        "regime",
        choices=REGIMES,
        help="pretrain (observations -> next observation), finetune (from --init, new action head) or scratch",
    )
    _common(p)
    p.add_argument("--out", default=None, help="run directory (default: runs/<scale>/models/<run name>)")
    p.set_defaults(config_fields=add_arguments(p, TrainConfig, skip=("regime",)))
    p = verb(evaluate, "motion completion of a model (or of the expert) on a split's behaviours")
    _common(p)
    p.add_argument(
        "--model",
        default=None,
        help="a run directory or checkpoint with an action head; omitted: the expert continues after the prompt (Real)",
    )
    p.add_argument("--name", default=None, help="model name in the records (default: the run directory)")
    p.add_argument(
        "--protocol",
        default=None,
        help="the protocol's name in the record's file name <run>-<protocol>-r<rollout seed>.npz (default: "
        "cli-<split>; the study's own, train, val, push<N> and long, are refused)",
    )
    p.add_argument("--split", default="val", choices=("train", "val"), help="behaviours to evaluate on (default: val)")
    p.add_argument(
        "--out", default=None, help="the record file (default: runs/<scale>/evaluation/<run>-<protocol>-r<seed>.npz)"
    )
    p.add_argument(
        "--prompt",
        default="expert",
        choices=("expert", "replay"),
        help="expert: the clip's expert drives the prompt (MoCapAct data: its clip experts, data.experts_dir); "
        "replay: a start-rollout's recorded actions from its first state",
    )
    p.set_defaults(config_fields=add_arguments(p, RolloutConfig))
    p = verb(calibrate, "the sweep that chose the scale's training recipe (make calibrate)")
    _common(p)
    p = verb(verify, "compare regenerated figures with the committed ones: verdicts, intervals, files (make verify)")
    _common(p, quiet=False)
    p.add_argument("--figures", default=None, help="the figures to check (default: the scale's figures directory)")
    p.add_argument(
        "--reference",
        default=None,
        help="a directory of figures, or git:REV for the figures committed at REV (default for the default scale: "
        "git:HEAD)",
    )
    p = verb(divergence, "how far a small difference in the state travels in the expert's rollouts (make divergence)")
    _common(p, quiet=False)
    p.add_argument("--clips", nargs="+", default=None, help="clips (default: the first training clip of each family)")
    p.add_argument("--seconds", type=float, default=30.0, help="length of each pair of rollouts (default: 30)")
    p = verb(model, "print a GPT preset's parameter count")
    p.add_argument("--preset", default="micro", help="nano, micro, mini or paper (default: micro)")
    p.add_argument("--head", default="action", help="observation or action (default: action)")
    p = verb(bench, "the benchmarks (make bench; run them alone on an idle machine)")
    p.add_argument("--data", default=None, help="a MoCapAct-layout directory (default: runs/smoke/data/large)")
    p.add_argument("--seconds", type=float, default=10.0, help="seconds per collection measurement (default: 10)")
    p.add_argument("--policy", default=None, help="a run directory with an action head, for the rollout benchmark")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the training benchmark (default: 1)")
    stream_help = (
        "window-cache build throughput: a fresh cache of each directory in a child process; input GB, wall s, "
        "GB/s and peak RSS (make bench-stream DIRS=...; run it alone on an idle machine)"
    )
    p = verbs.add_parser("bench-stream", help=stream_help, description=stream_help)
    p.set_defaults(run=bench_stream)
    p.add_argument("dirs", nargs="+", metavar="DIR", help="directories of MoCapAct-layout clip files")
    p.add_argument(
        "--workers",
        type=int,
        nargs="+",
        default=[2],
        metavar="N",
        help="processes over clip files; several numbers measure each in turn (default: 2)",
    )
    p.add_argument(
        "--tmp",
        default=None,
        metavar="DIR",
        help="where the temporary caches go, with room for a tenth of the input (default: the system's temp dir)",
    )
    p.add_argument(
        "--evict",
        action="store_true",
        help="drop the clip files' pages from the page cache before each build, so that it reads the disk",
    )
    gpu_help = "the paper-scale GPT on one GPU: training steps/s, control steps/s, peak memory (make gpu-check)"
    p = verbs.add_parser("gpu-check", help=gpu_help, description=gpu_help)
    p.set_defaults(run=gpu_check)
    p.add_argument("--device", default="cuda", help="cuda, cuda:N, or cpu for a trial run (default: cuda)")
    p.add_argument(
        "--seconds", type=float, default=20.0, help="timed seconds per measurement, after its warm-up (default: 20)"
    )
    p.add_argument("--batch", type=int, default=256, help="training batch (default: 256, the paper's)")
    p.add_argument("--preset", default="paper", help="GPT preset: nano, micro, mini or paper (default: paper)")
    p.add_argument(
        "--rollout-batch",
        type=int,
        default=64,
        help="humanoids stepped in lock-step in the control measurement; 0 skips it (default: 64)",
    )
    p.add_argument(
        "--no-compile", action="store_true", help="skip the torch.compile variants (eager fp32 and bf16 only)"
    )
    return top


def main(argv: list[str] | None = None) -> int:
    from hmg.learn.checkpoint import TrainingError  # noqa: PLC0415

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless told otherwise
    try:
        args = parser().parse_args(argv)
        return args.run(args)
    except (BadInput, ValueError, FileNotFoundError, TrainingError) as e:  # DataError is a ValueError
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
