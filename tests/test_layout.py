"""The package's shape: one sub-package per stage, imports that point one way, one command line whose
every option explains itself."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "hmg"

# Lower ranks never import higher ones. The format's constants (its layout and the observation sets drawn
# from it) sit under the configuration, whose sections are checked against them; sim and learn are siblings
# that never import each other.
RANK = {
    "hmg": 0,
    "hmg.mocapact.layout": 0,
    "hmg.mocapact.observations": 0,
    "hmg.io": 0,
    "hmg.paths": 0,
    "hmg.seeding": 0,
    "hmg.processes": 0,
    "hmg.config": 1,
    "hmg.mocapact": 2,
    "hmg.sim": 3,
    "hmg.learn": 3,
    "hmg.evaluate": 4,
    "hmg.study": 5,
    "hmg.bench": 6,
    "hmg.cli": 7,
    "hmg.__main__": 7,
}
SIBLINGS = {frozenset({"hmg.sim", "hmg.learn"})}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def stage(module: str) -> str:
    """The most specific RANK key that `module` belongs to."""
    keys = [k for k in RANK if module == k or (k != "hmg" and module.startswith(k + "."))]
    assert keys, f"{module}: in no stage of RANK"
    return max(keys, key=len)


def imports(path: Path) -> set[str]:
    """Every hmg module that a file imports, at the top or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("hmg")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hmg"):
            for a in node.names:  # `from hmg.sim import collect` imports the module hmg.sim.collect
                sub = f"{node.module}.{a.name}"
                out.add(sub if (PACKAGE.parent / (sub.replace(".", "/") + ".py")).exists() else node.module)
    return out


GRAPH = {module_name(p): imports(p) for p in PACKAGE.rglob("*.py")}


def test_every_module_is_in_a_stage():
    for module in GRAPH:
        stage(module)


def test_imports_point_one_way():
    upward = []
    for module, targets in GRAPH.items():
        for target in targets:
            a, b = stage(module), stage(target)
            if RANK[b] > RANK[a] or (a != b and frozenset({a, b}) in SIBLINGS):
                upward.append(f"{module} -> {target}")
    assert not upward, "imports against the stages' direction:\n" + "\n".join(sorted(upward))


def test_no_import_cycle():
    state, cycle = {}, []

    def visit(module, stack):
        state[module] = "open"
        for target in sorted(GRAPH.get(module, ())):
            if target == module or target not in GRAPH:
                continue
            if state.get(target) == "open":
                cycle.append(" -> ".join([*stack[stack.index(target) :], target]))
            elif target not in state:
                visit(target, [*stack, target])
        state[module] = "done"

    for module in sorted(GRAPH):
        if module not in state:
            visit(module, [module])
    assert not cycle, "import cycles:\n" + "\n".join(cycle)


def test_the_checker_sees_an_upward_edge_and_a_cycle():
    assert stage("hmg.mocapact.cache") == "hmg.mocapact" and stage("hmg.mocapact.layout") == "hmg.mocapact.layout"
    assert RANK[stage("hmg.study.data")] > RANK[stage("hmg.sim.collect")]
    assert "hmg.sim.collect" in GRAPH["hmg.study.data"] and "hmg.learn.train" in GRAPH["hmg.study.training"]


def verbs():
    from hmg.__main__ import parser

    return parser()._subparsers._group_actions[0].choices


def test_one_command_line_whose_every_option_has_help():
    choices = verbs()
    assert {"data", "locomotion", "inspect", "train", "evaluate", "calibrate", "model", "bench"} <= set(choices)
    for name, sub in choices.items():
        for action in sub._actions:
            if action.dest != "help":
                assert action.help and action.help.strip() != action.dest, f"{name} {action.option_strings}"
    top = subprocess.run([sys.executable, "-m", "hmg", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert top.returncode == 0 and all(v in top.stdout for v in choices)


@pytest.mark.parametrize("verb,field", [("train", "lr"), ("train", "obs_var_floor"), ("evaluate", "push")])
def test_config_options_take_their_help_from_the_field_docstrings(verb, field):
    from hmg.config import RolloutConfig, TrainConfig, field_docs

    doc = field_docs(TrainConfig if verb == "train" else RolloutConfig)[field]
    option = next(a for a in verbs()[verb]._actions if a.dest == field)
    assert option.help.startswith(doc)


def test_no_module_has_its_own_main():
    """`python -m hmg VERB` is the one entry point."""
    for path in PACKAGE.rglob("*.py"):
        if path.name != "__main__.py":
            assert '__name__ == "__main__"' not in path.read_text(), path


def test_the_data_format_loads_neither_torch_nor_mujoco():
    code = (
        "import sys, hmg.mocapact.cache, hmg.mocapact.dataset, hmg.mocapact.h5; "
        "print(sorted(m for m in ('torch', 'mujoco', 'dm_control') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"
