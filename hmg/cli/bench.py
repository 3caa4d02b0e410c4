"""The measurements: how far a small difference travels, the benchmarks and the GPU check."""

from __future__ import annotations

import json
import os
from pathlib import Path

from hmg.cli import common, require_checkpoint
from hmg.config import load_params
from hmg.paths import RunPaths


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


def add_divergence(verb) -> None:
    """`divergence` and its options."""
    p = verb(divergence, "how far a small difference in the state travels in the expert's rollouts (make divergence)")
    common(p, quiet=False)
    p.add_argument("--clips", nargs="+", default=None, help="clips (default: the first training clip of each family)")
    p.add_argument("--seconds", type=float, default=30.0, help="length of each pair of rollouts (default: 30)")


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
    require_checkpoint(args.policy, "trained model", "`make models SCALE=<its scale>`")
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


def add_bench(verb) -> None:
    """`bench` and its options."""
    p = verb(bench, "the benchmarks (make bench; run them alone on an idle machine)")
    p.add_argument("--data", default=None, help="a MoCapAct-layout directory (default: runs/smoke/data/large)")
    p.add_argument("--seconds", type=float, default=10.0, help="seconds per collection measurement (default: 10)")
    p.add_argument("--policy", default=None, help="a run directory with an action head, for the rollout benchmark")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the training benchmark (default: 1)")


def bench_levers(args) -> int:
    from hmg.bench.levers import bench_levers as measure  # noqa: PLC0415
    from hmg.study.study import open_study  # noqa: PLC0415

    if args.steps < 1:
        raise ValueError(f"--steps {args.steps}: expected >= 1")
    table = measure(open_study(args.scale, args.runs), args.steps, args.compile)
    print(table.to_markdown(index=False, floatfmt=".3g"))
    return 0


def add_bench_levers(verb) -> None:
    """`bench-levers` and its options."""
    p = verb(
        bench_levers,
        "what buys training steps per second: validation interval and windows, threads, runs at once, "
        "torch.compile, on the scale's Large set (make bench; alone on an idle machine)",
        "bench-levers",
    )
    common(p)
    p.add_argument("--steps", type=int, default=200, help="steps of each measured run (default: 200)")
    p.add_argument(
        "--no-compile", dest="compile", action="store_false", help="leave out the rows with the network compiled"
    )


def bench_stream(args) -> int:
    from hmg.bench.stream import bench_stream as measure  # noqa: PLC0415
    from hmg.bench.stream import markdown  # noqa: PLC0415

    if min(args.workers) < 1:
        raise ValueError(f"--workers {' '.join(map(str, args.workers))}: expected >= 1")
    rows = measure(args.dirs, args.workers, args.tmp, args.evict)
    print(markdown(rows))
    print(json.dumps({"bench_stream": rows}))
    return 0


def add_bench_stream(verb) -> None:
    """`bench-stream` and its options."""
    stream_help = (
        "window-cache build throughput: a fresh cache of each directory in a child process; input GB, wall s, "
        "GB/s and peak RSS (make bench-stream DIRS=...; run it alone on an idle machine)"
    )
    p = verb(bench_stream, stream_help, "bench-stream")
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


def add_gpu_check(verb) -> None:
    """`gpu-check` and its options."""
    gpu_help = "the paper-scale GPT on one GPU: training steps/s, control steps/s, peak memory (make gpu-check)"
    p = verb(gpu_check, gpu_help, "gpu-check")
    p.add_argument("--device", default="cuda", help="cuda, cuda:N, or cpu for a trial run (default: cuda)")
    p.add_argument(
        "--seconds", type=float, default=20.0, help="timed seconds per measurement, after its warm-up (default: 20)"
    )
    p.add_argument("--batch", type=int, default=256, help="training batch (default: 256, the paper's)")
    p.add_argument("--preset", default="paper", help="GPT preset: nano, tiny, micro, mini or paper (default: paper)")
    p.add_argument(
        "--rollout-batch",
        type=int,
        default=64,
        help="humanoids stepped in lock-step in the control measurement; 0 skips it (default: 64)",
    )
    p.add_argument(
        "--no-compile", action="store_true", help="skip the torch.compile variants (eager fp32 and bf16 only)"
    )
