"""The verb of evaluation: motion completion of a model, or of the expert, on a split's behaviours."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

from hmg.cli import common, overrides, require_checkpoint, runs
from hmg.config import RolloutConfig, add_arguments, load_params


def evaluate(args) -> int:
    from hmg.evaluate import metrics, records, rollout  # noqa: PLC0415
    from hmg.learn.checkpoint import load_checkpoint, resolve_checkpoint  # noqa: PLC0415
    from hmg.mocapact.dataset import clip_frames, read_split  # noqa: PLC0415
    from hmg.sim import collect  # noqa: PLC0415

    params = load_params(args.scale)
    source, given = overrides(args, args.config_fields)
    cfg = params.rollout_config(source, **given)
    protocol = args.protocol or f"cli-{args.split}"
    if not re.fullmatch(r"[\w.]+(-[\w.]+)*", protocol) or re.fullmatch(r"train|val|long|push[\d.]+", protocol):
        raise ValueError(
            f"--protocol {protocol!r}: expected a name of letters, digits, _ . or - that is none of the "
            "study's protocols (train, val, push<N>, long), so the study never overwrites the record"
        )
    paths = runs(params, args)
    paths.require_data()
    verb = f"`python -m hmg train REGIME --scale {params.scale}`"
    require_checkpoint(args.model, "trained model", paths.make_command("models", verb))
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


def add_evaluate(verb) -> None:
    """`evaluate` and its options."""
    p = verb(evaluate, "motion completion of a model (or of the expert) on a split's behaviours")
    common(p)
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
