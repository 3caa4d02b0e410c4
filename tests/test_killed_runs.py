"""A killed run leaves nothing behind: real runs of the entry points, SIGKILLed (the whole process group) while a
temporary exists, then rerun; the outputs equal an uninterrupted run's and no temporary is left in the runs tree.
And the rule itself: a dead writer's temporaries go, a live writer's stay."""

import ast
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import TINY

from hmg.io import TEMPORARY, atomic_path, reclaim_temporaries, temporary_sibling

HOOK = Path(__file__).parent / "kill_hook"
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HOOK)}
TRAIN = (
    "--preset nano --batch-size 8 --val-interval 10 --val-windows 64 --log-interval 5 --checkpoint-interval 10 "
    "--warmup 5 --obs-var-floor 1e-4 --quiet --data large"
).split()


def hmg(*args, kill_at=None, nth=1, tmp=None):
    """`python -m hmg ARGS` in a session of its own; with `kill_at`, SIGKILLed at the `nth` rename of a
    temporary matching that glob (tests/kill_hook). Returns the exit status."""
    env = dict(ENV)
    if kill_at:
        env |= {"HMG_KILL_AT": kill_at, "HMG_KILL_NTH": str(nth), "HMG_KILL_COUNTER": str(tmp / f"count-{kill_at}")}
    proc = subprocess.run(
        [sys.executable, "-m", "hmg", *args], env=env, capture_output=True, text=True, start_new_session=True
    )
    assert proc.returncode == (-signal.SIGKILL if kill_at else 0), proc.stderr[-3000:]
    return proc


def temporaries(root):
    return sorted(str(p.relative_to(root)) for p in Path(root).rglob("*") if TEMPORARY.search(p.name))


def fresh_root(tiny_runs, tmp_path):
    """A runs root of its own holding a copy of the tiny collected data, so that what a test leaves is its own."""
    paths, _ = tiny_runs
    root = tmp_path / "runs"
    for part in ("data", "clips"):
        shutil.copytree(paths.root / part, root / "smoke" / part)
    shutil.copy(paths.root / "DATA_FINGERPRINT", root / "smoke")
    return root


def h5_values(directory):
    out = {}
    for path in sorted(Path(directory).rglob("*.hdf5")):
        with h5py.File(path, "r") as f:
            f.visititems(lambda k, v: out.__setitem__(f"{path.name}/{k}", v[()]) if isinstance(v, h5py.Dataset) else 0)
    return out


def test_a_dead_writers_temporaries_go_and_a_live_writers_stay(tmp_path):
    live = subprocess.Popen(["sleep", "60"])
    dead = subprocess.Popen(["true"])
    dead.wait()
    try:
        kept = tmp_path / f"SYN_a.hdf5.tmp-{live.pid}"
        kept.write_bytes(b"being written")
        left = [tmp_path / f"SYN_b.hdf5.tmp-{dead.pid}", tmp_path / f".rec.tmp-{dead.pid}.npz"]
        for p in left:
            p.write_bytes(b"half")
        (tmp_path / f"windows-abc.tmp-{dead.pid}").mkdir()  # a killed cache build's directory
        (tmp_path / f"windows-abc.tmp-{dead.pid}" / "obs.npy").write_bytes(b"rows")
        nested = tmp_path / "models" / "run"
        nested.mkdir(parents=True)
        (nested / f"last.pt.tmp-{dead.pid}").write_bytes(b"half")
        (nested / "last.pt").write_bytes(b"whole")
        assert reclaim_temporaries(tmp_path) == 3  # this directory only
        assert kept.exists() and (nested / f"last.pt.tmp-{dead.pid}").exists()
        assert reclaim_temporaries(tmp_path, recursive=True) == 1
        assert kept.exists() and (nested / "last.pt").read_bytes() == b"whole"
        # This process's own temporary is kept while it writes it, reclaimed once nobody does.
        with temporary_sibling(tmp_path / "table.csv") as ours:
            ours.write_text("x")
            assert reclaim_temporaries(tmp_path) == 0 and ours.exists()
        assert not ours.exists()
        stale = tmp_path / f"table.csv.tmp-{os.getpid()}"  # left by a dead process that had our id
        stale.write_text("x")
        assert reclaim_temporaries(tmp_path) == 1
    finally:
        live.kill()
        live.wait()
    assert temporaries(tmp_path) == [kept.name]
    with atomic_path(tmp_path / "next.txt") as t:  # the next writer in a directory reclaims it
        t.write_text("y")
    assert temporaries(tmp_path) == [] and (tmp_path / "next.txt").read_text() == "y"


def test_linked_data_is_never_swept(tmp_path):
    elsewhere = tmp_path / "release" / "large"
    elsewhere.mkdir(parents=True)
    theirs = elsewhere / "CMU_001.hdf5.tmp-999999999"  # a name like ours in the user's own directory
    theirs.write_bytes(b"theirs")
    (tmp_path / "runs" / "data").mkdir(parents=True)
    (tmp_path / "runs" / "data" / "large").symlink_to(elsewhere)
    assert reclaim_temporaries(tmp_path / "runs", recursive=True) == 0 and theirs.exists()


@pytest.mark.slow
def test_killed_collection(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    params = tmp_path / "tiny.yaml"
    smoke = (Path(__file__).parents[1] / "params" / "smoke.yaml").read_text()
    data = {**TINY, "families": list(TINY["families"]), "duration": list(TINY["duration"])}
    params.write_text(smoke[: smoke.index("data:")] + f"data: {data}\n" + smoke[smoke.index("train:") :])
    root = tmp_path / "runs"
    args = ("data", "--scale", str(params), "--runs", str(root), "--quiet")
    hmg(*args, kill_at="*.hdf5.tmp-*", nth=3, tmp=tmp_path)
    assert temporaries(root)  # killed with a clip file written but not yet renamed
    assert not (root / "smoke" / "data" / ".done").exists()
    out = hmg(*args)
    assert "left by a killed run" in out.stderr
    assert temporaries(root) == []
    for name in ("small", "large"):
        ours, theirs = h5_values(root / "smoke" / "data" / name), h5_values(paths.dataset(name))
        assert ours.keys() == theirs.keys()
        for k in theirs:
            np.testing.assert_array_equal(ours[k], theirs[k], err_msg=k)


def cache_files(cache):
    return {p.name: p.read_bytes() for p in sorted(cache.iterdir()) if p.name != "meta.json"}


@pytest.mark.slow
def test_killed_cache_build_and_training(tiny_runs, tmp_path):
    root = fresh_root(tiny_runs, tmp_path)
    train = ("train", "scratch", "--scale", "smoke", "--runs", str(root), *TRAIN, "--steps", "40")
    hmg(*train, "--out", str(tmp_path / "whole"))
    shutil.move(root / "smoke" / "cache", tmp_path / "whole-cache")  # the uninterrupted build's
    hmg(*train, kill_at="windows-*.tmp-*", tmp=tmp_path)  # the cache's directory built, not yet renamed
    assert any(t.startswith(f"smoke{os.sep}cache{os.sep}windows-") for t in temporaries(root))
    hmg(*train, kill_at="last.pt.tmp-*", nth=2, tmp=tmp_path)  # a checkpoint written, not yet renamed
    run = root / "smoke" / "models" / "scratch-large-s0"
    assert any(t.startswith(f"{run.name}{os.sep}last.pt.tmp-") for t in temporaries(run.parent))
    assert torch.load(run / "last.pt", weights_only=False)["step"] == 10
    hmg(*train)
    assert temporaries(root) == []
    final, whole = (torch.load(d / "last.pt", weights_only=False) for d in (run, tmp_path / "whole"))
    assert final["done"] and final["step"] == 40
    for k in whole["model"]:
        torch.testing.assert_close(final["model"][k], whole["model"][k], rtol=0, atol=0, msg=k)
    assert (run / "log.jsonl").read_text().count("\n") == (tmp_path / "whole" / "log.jsonl").read_text().count("\n")
    caches = sorted((root / "smoke" / "cache").glob("windows-*"))
    assert [c.name for c in caches] == [c.name for c in sorted((tmp_path / "whole-cache").glob("windows-*"))]
    for cache in caches:
        assert cache_files(cache) == cache_files(tmp_path / "whole-cache" / cache.name)


@pytest.mark.slow
def test_killed_evaluation(tiny_runs, tmp_path):
    root = fresh_root(tiny_runs, tmp_path)
    hmg("train", "scratch", "--scale", "smoke", "--runs", str(root), *TRAIN, "--steps", "10")
    model = root / "smoke" / "models" / "scratch-large-s0"
    evaluate = ("evaluate", "--scale", "smoke", "--runs", str(root), "--model", str(model), "--split", "val")
    evaluate += ("--episodes-per-clip", "1", "--max-steps", "40", "--quiet")
    hmg(*evaluate, "--protocol", "whole")
    hmg(*evaluate, "--protocol", "killed", kill_at=".*.tmp-*.npz", tmp=tmp_path)  # the CSV is in, the NPZ not
    left = temporaries(root)
    assert len(left) == 1 and left[0].endswith(".npz")
    hmg(*evaluate, "--protocol", "killed")
    assert temporaries(root) == []
    records = root / "smoke" / "evaluation"
    whole, killed = (records / f"scratch-large-s0-{p}-r0" for p in ("whole", "killed"))
    assert (
        whole.with_suffix(".csv").read_text().replace(",whole,", ",killed,") == killed.with_suffix(".csv").read_text()
    )
    with np.load(whole.with_suffix(".npz")) as a, np.load(killed.with_suffix(".npz")) as b:
        assert a.files == b.files
        for k in a.files:
            if k not in ("meta", "table"):
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# -- every writer goes through a temporary --------------------------------------------------------------------
PACKAGE = Path(__file__).resolve().parents[1] / "hmg"
# Calls that write a file, and which argument is the file (method calls: the object they are called on).
WRITERS = {
    "save": 1,  # torch.save(obj, path); np.save(path, ...) is matched below
    "savefig": 0,
    "write_text": "self",
    "write_bytes": "self",
    "to_csv": 0,
    "copyfile": 1,
    "copytree": 1,
    "move": 1,
    "write_video": 0,
    "symlink_to": "self",
}
NUMPY = {"save": 0, "savez": 0, "savez_compressed": 0}
OPENERS = {"open": 1, "File": 1, "ZipFile": 1}  # (path, mode): a writing mode has w, a, x or +
TEMPORARIES = {"atomic_path", "temporary_sibling"}
# Writes that need no temporary of their own, and why.
EXEMPT = {
    ("learn/train.py", "loop", "open"): "the log is appended a line at a time; a resumed run drops a cut last line",
    ("mocapact/cache.py", "_preallocate", "open"): "inside the build's temporary directory (build_cache)",
    ("mocapact/cache.py", "_copy_clip", "open"): "positioned writes inside the build's temporary directory",
    ("mocapact/cache.py", "_write_npz", "ZipFile"): "inside the build's temporary directory",
    ("mocapact/cache.py", "_write_npz", "open"): "an entry of that zip file",
    ("sim/collect.py", "link_mocapact", "symlink_to"): "a link is made whole by one system call",
}


def _writes(tree):
    """(function, call name, target expression) of every write in a module, with the names that the
    enclosing `with` blocks bound to temporaries."""
    out = []

    def visit(node, function, temporary):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            function = node.name
        if isinstance(node, (ast.With, ast.AsyncWith)):
            temporary = set(temporary)
            for item in node.items:
                call = item.context_expr
                named = isinstance(call, ast.Call) and _name(call.func) in TEMPORARIES
                if isinstance(item.optional_vars, ast.Name) and (named or _names(call) & temporary):
                    temporary.add(item.optional_vars.id)  # a temporary, or a handle opened on one
        if isinstance(node, ast.Call):
            target = _target(node)
            if target is not None:
                out.append((function, _name(node.func), target, temporary))
        for child in ast.iter_child_nodes(node):
            visit(child, function, temporary)

    visit(tree, "<module>", set())
    return out


def _name(func):
    return func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None


def _names(node):
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}


def _target(call):
    """The file a call writes, or None for a call that writes no file."""
    name, func, args = _name(call.func), call.func, call.args
    if name in OPENERS:
        mode = [*args[1:2], *(k.value for k in call.keywords if k.arg == "mode")]
        flags = ast.unparse(args[1]) if name == "open" and len(args) > 1 else ""
        writing = mode and isinstance(mode[0], ast.Constant) and set(str(mode[0].value)) & set("wax+")
        if writing or "O_WRONLY" in flags or "O_RDWR" in flags or "O_CREAT" in flags:
            return args[0]
        return None
    if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id in ("np", "numpy"):
        return args[NUMPY[name]] if name in NUMPY and args else None
    where = WRITERS.get(name, None) if name in WRITERS else None
    if where == "self":
        return func.value if isinstance(func, ast.Attribute) else None
    if isinstance(where, int) and len(args) > where:
        return args[where]
    return None


def _unsafe(source):
    return [
        f"{function}: {name}"
        for function, name, target, temporary in _writes(ast.parse(source))
        if not _names(target) & temporary
    ]


def test_the_writer_search_finds_a_write_without_a_temporary():
    bad = "def f(p, q):\n    p.write_text('x')\n    with open(q, 'w') as fh:\n        np.save(fh, 1)\n"
    assert _unsafe(bad) == ["f: write_text", "f: open", "f: save"]
    good = "def f(p):\n    with atomic_path(p) as tmp, open(tmp, 'wb') as fh:\n        np.savez(fh, a=1)\n"
    assert _unsafe(good) == [] and _unsafe("def f(p):\n    open(p).read()\n") == []


def test_every_writer_goes_through_a_temporary():
    unsafe, seen = [], set()
    for path in sorted(PACKAGE.rglob("*.py")):
        module = str(path.relative_to(PACKAGE))
        for function, name, target, temporary in _writes(ast.parse(path.read_text())):
            if (module, function, name) in EXEMPT:
                seen.add((module, function, name))
            elif not _names(target) & temporary:
                unsafe.append(f"hmg/{module}: {function}: {name}({ast.unparse(target)})")
    assert unsafe == [], "writes without a temporary (hmg.io.atomic_path), or add them to EXEMPT with why"
    assert seen == set(EXEMPT), f"EXEMPT names writes that no longer exist: {set(EXEMPT) - seen}"
