"""A study notebook's parameters, checked before it runs: papermill only warns about a parameter the
notebook does not declare and runs on with the defaults, so a typo would give results of settings
nobody asked for. Each notebook calls `check_parameters(globals())` right after its parameters."""

from __future__ import annotations

import ast

# papermill's first line of the cell it injects right after the notebook's `parameters` cell.
INJECTED = "# Parameters"


def _assignments(source: str) -> dict[str, object]:
    """name -> value of a cell's top-level `name = literal` lines (the value None where not a literal)."""
    out = {}
    for node in ast.parse(source).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            try:
                out[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                out[node.targets[0].id] = None
    return out


def check_parameters(namespace: dict) -> None:
    """Refuse parameters that the notebook does not declare, and values whose type differs from the
    declared default's. `namespace`: the notebook's `globals()`, whose `In` (IPython's input history) holds
    the sources of the cells run so far, in which papermill's injected cell directly follows the parameters
    cell; without one (run by hand, or outside IPython) there is nothing to check."""
    cells = namespace.get("In", [])
    injected = [i for i, source in enumerate(cells) if i > 0 and source.startswith(INJECTED)]
    if not injected:
        return
    declared, given = _assignments(cells[injected[-1] - 1]), _assignments(cells[injected[-1]])
    names = ", ".join(declared)
    unknown = [name for name in given if name not in declared]
    if unknown:
        raise ValueError(f"parameter {unknown[0]!r}: not a parameter of this notebook, expected one of {names}")
    for name in given:
        default, value = declared[name], namespace[name]
        if default is not None and value is not None and type(value) is not type(default):
            raise ValueError(
                f"parameter {name!r}: {value!r} is a {type(value).__name__}, expected a {type(default).__name__} "
                f"like its default {default!r}"
            )
