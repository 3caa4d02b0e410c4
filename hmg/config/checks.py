"""The checks every config section runs: a YAML value against a field's type, and ranges, each error
naming the file, the section, the key and what was expected."""

from __future__ import annotations

import dataclasses
import os
import re
import types
import typing


def require(*checks: tuple[bool, str]) -> None:
    """Raise ValueError with the message of the first failed (condition, message) check."""
    for ok, message in checks:
        if not ok:
            raise ValueError(message)


def distinct(values: tuple) -> bool:
    return len(set(values)) == len(values)


def at_least(config, low: int, *names: str) -> list[tuple[bool, str]]:
    """`require` checks that each named field of `config` is >= `low`."""
    return [(getattr(config, n) >= low, f"{n}: {getattr(config, n)}, expected >= {low}") for n in names]


def cores() -> int:
    """The cores this process may use (its CPU affinity): what a count of `auto` stands for."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def counts(config, *names: str) -> list[tuple[bool, str]]:
    """Each named field of a frozen `config` that counts processes: `auto` becomes `cores()`; `require` checks
    that each is then an integer >= 1."""
    for n in names:
        if getattr(config, n) == "auto":
            object.__setattr__(config, n, cores())
    return [
        (isinstance(getattr(config, n), int) and getattr(config, n) >= 1, f"{n}: {getattr(config, n)!r}, expected auto "
         "(the cores this process may use) or an integer >= 1")
        for n in names
    ]  # fmt: skip


def positive(config, *names: str) -> list[tuple[bool, str]]:
    """`require` checks that each named field of `config` is > 0."""
    return [(getattr(config, n) > 0, f"{n}: {getattr(config, n)}, expected > 0") for n in names]


# A type in words for error messages: (one, several).
_WORDS = {
    bool: ("true or false", "booleans"),
    int: ("an integer", "integers"),
    float: ("a number", "numbers"),
    str: ("a string", "strings"),
    dict: ("a mapping", "mappings"),
}


def _expected(hint) -> str:
    """A type hint in words, for error messages."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _expected(a) for a in args)
    if origin is tuple:
        several = _WORDS[args[0]][1]
        return f"a list of {several}" if args[1:] == (Ellipsis,) else f"a list of {len(args)} {several}"
    return _WORDS[hint][0]


def _typed(value, hint):
    """`value` as `hint` (lists become tuples, integers floats where a float is expected), or TypeError."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in (a for a in args if a is not type(None)):
            try:
                return _typed(value, a)
            except TypeError:
                pass
        raise TypeError
    if origin is tuple:
        variadic = len(args) == 2 and args[1] is Ellipsis
        if not isinstance(value, (list, tuple)) or (not variadic and len(value) != len(args)):
            raise TypeError
        return tuple(_typed(v, args[0] if variadic else a) for v, a in zip(value, args if not variadic else value))
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, bool):
        raise TypeError
    if not isinstance(value, hint):
        raise TypeError
    return value


def shown(value) -> str:
    """A YAML value as it reads in the file, and why a number may have come out as text."""
    if isinstance(value, str) and re.fullmatch(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+", value):
        return f"{value!r} (text: YAML reads a number with an exponent as a float only with a dot, e.g. 1.0e-3)"
    return repr(value)


def check_section(cls, section, where: str) -> dict:
    """The keys of a YAML section checked against the fields of `cls`: unknown keys and values of the
    wrong type are a ValueError naming `where` (the file and section), the key and what was expected."""
    if not isinstance(section, dict):
        raise ValueError(f"{where}: {shown(section)}, expected a mapping of {cls.__name__} keys")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in section if k not in names]
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r}, expected one of {', '.join(names)}")
    values = {}
    for key, value in section.items():
        try:
            values[key] = _typed(value, hints[key])
        except TypeError:
            raise ValueError(f"{where}: {key}: {shown(value)}, expected {_expected(hints[key])}") from None
    return values


def build_config(cls, section, where: str):
    """A config dataclass from a YAML section, every key and value checked (errors name `where`)."""
    try:
        return cls(**check_section(cls, section, where))
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith(where) else f"{where}: {e}") from None
