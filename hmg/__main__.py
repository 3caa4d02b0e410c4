"""python -m hmg VERB: the one command line (`python -m hmg --help` lists the verbs, `VERB --help` their
options). Every verb takes `--scale` as a scale name (`params/<name>.yaml`) or a params file; the runs
of either live under `runs/<the file's scale:>/`. Bad input ends with one `error: ...` line and exit
status 2."""

from __future__ import annotations

import argparse
import os
import sys

from hmg.cli import BAD_INPUT, BadInput, Parser, bench, data, evaluate, learn, study

# The verbs in the order `--help` lists them, each added with its options by its stage's module (hmg.cli).
VERBS = (
    data.add_data,
    data.add_standin,
    data.add_locomotion,
    data.add_inspect,
    learn.add_train,
    evaluate.add_evaluate,
    study.add_calibrate,
    study.add_verify,
    study.add_publish,
    study.add_progress,
    bench.add_divergence,
    learn.add_model,
    bench.add_bench,
    bench.add_bench_levers,
    bench.add_bench_stream,
    bench.add_gpu_check,
)


def parser() -> argparse.ArgumentParser:
    top = Parser(prog="python -m hmg", description=__doc__.split("\n\n")[0])
    verbs = top.add_subparsers(dest="verb", required=True, metavar="VERB", parser_class=Parser)

    def verb(fn, help_text: str, name: str | None = None) -> argparse.ArgumentParser:
        p = verbs.add_parser(name or fn.__name__, help=help_text, description=help_text)
        p.set_defaults(run=fn)
        return p

    for add in VERBS:
        add(verb)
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
