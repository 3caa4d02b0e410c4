"""The verbs of learning: train one run, and a GPT preset's size."""

from __future__ import annotations

import json
import os
from pathlib import Path

from hmg.cli import common, overrides, require_checkpoint, runs
from hmg.config import REGIMES, TrainConfig, add_arguments, load_params


def train(args) -> int:
    from hmg.learn.train import train as train_run  # noqa: PLC0415

    params = load_params(args.scale)
    source, given = overrides(args, args.config_fields)
    cfg = params.train_config(args.regime, source, **given)
    paths = runs(params, args)
    if cfg.data in ("small", "large"):
        paths.require_data()
    verb = f"`python -m hmg train pretrain --scale {params.scale}`"
    require_checkpoint(cfg.init, "pretraining run", paths.make_command("pretrain", verb))
    out = Path(args.out) if args.out else paths.models / cfg.name
    record = train_run(cfg, out, paths, progress=not args.quiet)
    if int(os.environ.get("RANK", 0)) == 0:
        print(json.dumps({"out": str(out), **record}))
    return 0


def add_train(verb) -> None:
    """`train` and its options."""
    p = verb(train, "train one run: pretrain, finetune or scratch (resumes a killed run)")
    p.add_argument(
        "regime",
        choices=REGIMES,
        help="pretrain (observations -> next observation), finetune (from --init, new action head) or scratch",
    )
    common(p)
    p.add_argument("--out", default=None, help="run directory (default: runs/<scale>/models/<run name>)")
    p.set_defaults(config_fields=add_arguments(p, TrainConfig, skip=("regime",)))


def model(args) -> int:
    from hmg.learn.model import GPT, preset  # noqa: PLC0415

    print(f"parameters: {GPT(preset(args.preset), args.head).n_params()}")
    return 0


def add_model(verb) -> None:
    """`model` and its options."""
    p = verb(model, "print a GPT preset's parameter count")
    p.add_argument("--preset", default="micro", help="nano, tiny, micro, mini or paper (default: micro)")
    p.add_argument("--head", default="action", help="observation or action (default: action)")
