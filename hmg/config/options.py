"""The command line's options from a config section: one per field, its help the field's docstring."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap


def field_docs(cls) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string literal that follows its line)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body, docs = tree.body[0].body, {}
    for node, after in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _bool(text: str) -> bool:
    if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() in ("true", "1", "yes")


def _count(text: str) -> int | str:
    if text != "auto" and not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected auto or an integer, got {text!r}")
    return text if text == "auto" else int(text)


def add_arguments(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> list[str]:
    """One option per field of `cls` (`--batch-size`), its help the field's docstring and default; each
    defaults to None, meaning "as the params file says". Returns the fields added."""
    docs, added = field_docs(cls), []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        kind = str(f.type).split(" ")[0]
        default = f.default if f.default is not dataclasses.MISSING else None
        help_text = f"{docs.get(f.name, f.name)} (default: the params file's value, else {default})"
        option = f"--{f.name.replace('_', '-')}"
        if f.type == "int | str":  # a process count: an integer or auto
            parser.add_argument(option, dest=f.name, default=None, help=help_text, type=_count)
        elif kind.startswith("tuple"):
            parser.add_argument(
                option, dest=f.name, type=float if "float" in kind else int, nargs="+", default=None, help=help_text
            )
        else:
            parser.add_argument(
                option,
                dest=f.name,
                default=None,
                help=help_text,
                type={"bool": _bool, "int": int, "float": float}.get(kind, str),
            )
        added.append(f.name)
    return added
