"""Bad input at every entry point, case by case: data directories and files, params files, notebook
parameters, checkpoints and command-line values. Each case asserts exit status 2 (papermill: non-zero),
one `error: ...` line that names the culprit, and that nothing was written or left half-written."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import yaml

from hmg.__main__ import main
from hmg.config import GPT_PRESETS
from hmg.learn.model import PRESETS
from hmg.paths import PARAMS

ROOT = Path(__file__).resolve().parents[1]
FAST = "--preset nano --batch-size 8 --val-interval 2 --val-windows 16 --checkpoint-interval 2 --quiet".split()


def snapshot(*roots: Path) -> dict:
    """Every file and directory under `roots`, with its size and modification time."""
    out = {}
    for root in roots:
        for p in [root, *root.rglob("*")] if root.exists() else []:
            st = p.stat()
            out[p] = (st.st_size, st.st_mtime_ns) if p.is_file() else "dir"
    return out


def refused(capsys, argv: list[str], *culprits: str, watch: tuple[Path, ...] = ()) -> str:
    """Run the command line; it exits 2 with one `error:` line naming every culprit and writes nothing."""
    before = snapshot(*watch)
    assert main(argv) == 2, argv
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("error: ") and err.count("\n") == 1, err
    for culprit in culprits:
        assert culprit in err, f"{culprit!r} not in {err!r}"
    assert snapshot(*watch) == before, f"{argv} wrote or left files"
    return err


@pytest.fixture(scope="module")
def world(tiny_runs, tmp_path_factory):
    """The tiny scale's runs root, a copy of its Large set to damage, and one real action-head run."""
    paths, _ = tiny_runs
    tmp = tmp_path_factory.mktemp("bad")
    runs = str(paths.root.parent)
    args = ["train", "scratch", "--scale", "smoke", "--runs", runs, *FAST, "--steps", "2"]
    assert main([*args, "--out", str(tmp / "model")]) == 0
    return paths, tmp


# -- data directories and files -------------------------------------------------------------------------
def _first_episode(f):
    snippet = next(k for k in f if k != "observable_indices" and isinstance(f[k], h5py.Group))
    return snippet, f"{snippet}/0"


def _set(key_suffix, row, column, value):
    def damage(f):
        _, episode = _first_episode(f)
        ds = f[f"{episode}/{key_suffix}"]
        a = ds[()]
        a[row, column] = value
        ds[...] = a
        return f"{episode}/{key_suffix}"

    return damage


def _delete(key_suffix):
    def damage(f):
        _, episode = _first_episode(f)
        del f[f"{episode}/{key_suffix}"]
        return f"{episode}/{key_suffix}"

    return damage


def _narrow_actions(f):
    _, episode = _first_episode(f)
    a = f[f"{episode}/mean_actions"][()]
    del f[f"{episode}/mean_actions"]
    f[f"{episode}/mean_actions"] = a[:, :55]
    return f"{episode}/mean_actions"


# (case, damage of the first clip file -> the key it damaged, what the message must say besides file and key)
DATA_CASES = [
    ("nan observation", _set("observations/proprioceptive", 5, 7, np.nan), ["holds nan", "row 5, column 7"]),
    ("inf action", _set("mean_actions", 3, 2, np.inf), ["holds inf", "index (3, 2)"]),
    ("missing actions", _delete("mean_actions"), ["is missing"]),
    ("55 action columns", _narrow_actions, ["has shape", "expected (T, 56)"]),
]


@pytest.mark.parametrize("case, damage, says", DATA_CASES, ids=[c[0] for c in DATA_CASES])
@pytest.mark.parametrize("verb", ["inspect", "train"])
def test_damaged_clip_files(world, tmp_path, capsys, case, damage, says, verb):
    paths, tmp = world
    data = tmp_path / "large"
    shutil.copytree(paths.dataset("large"), data)
    clip = sorted(data.glob("*.hdf5"))[0]
    with h5py.File(clip, "r+") as f:
        key = damage(f)
    argv = (
        ["inspect", str(data)]
        if verb == "inspect"
        else ["train", "scratch", "--data", str(data), "--runs", str(tmp_path / "runs"), *FAST, "--steps", "2"]
    )
    refused(capsys, argv, str(clip), key, *says, watch=(tmp_path,))


def test_damaged_directories(world, tmp_path, capsys):
    paths, _ = world
    (tmp_path / "empty").mkdir()
    half = tmp_path / "half"
    shutil.copytree(paths.dataset("large"), half)
    truncated = sorted(half.glob("*.hdf5"))[0]
    truncated.write_bytes(truncated.read_bytes()[:4000])
    split = tmp_path / "split"
    shutil.copytree(paths.dataset("large"), split)
    (split / "clip_splits" / "val_clips.txt").write_text("SYN_ghost_000\n")
    metrics = tmp_path / "metrics"
    shutil.copytree(paths.dataset("large"), metrics)
    (metrics / "dataset_metrics.npz").write_bytes(b"not an npz")
    train = ["train", "scratch", "--runs", str(tmp_path / "runs"), *FAST, "--steps", "2", "--data"]
    cases = [
        (["inspect", str(tmp_path / "absent")], [str(tmp_path / "absent"), "directory does not exist"]),
        (["inspect", str(tmp_path / "empty")], [str(tmp_path / "empty"), "no *.hdf5 clip files"]),
        (["inspect", str(half)], [str(truncated), "truncated or corrupt"]),
        ([*train, str(tmp_path / "absent")], ["data: ", str(tmp_path / "absent"), "is not a directory"]),
        ([*train, str(split)], ["val_clips.txt", "SYN_ghost_000"]),
        ([*train, str(metrics)], [str(metrics / "dataset_metrics.npz"), "expected an npz"]),
    ]
    for argv, culprits in cases:
        refused(capsys, argv, *culprits, watch=(tmp_path,))


def test_inspect_reads_the_values_and_says_so(world, capsys):
    paths, _ = world
    assert main(["inspect", str(paths.dataset("large"))]) == 0
    assert "values read, all finite" in capsys.readouterr().out
    assert main(["inspect", str(paths.dataset("large")), "--no-values"]) == 0
    assert "values read" not in capsys.readouterr().out


# -- params files ---------------------------------------------------------------------------------------
SMOKE = yaml.safe_load((PARAMS / "smoke.yaml").read_text())


def _with(section: str, key: str | None, value):
    """The smoke params with one key (or a whole section, key None) replaced."""
    params = {k: (dict(v) if isinstance(v, dict) else v) for k, v in SMOKE.items()}
    if key is None:
        params[section] = value
    elif section == "train.common":
        params["train"] = {**params["train"], "common": {**params["train"]["common"], key: value}}
    else:
        params[section] = {**(params.get(section) or {}), key: value}
    return yaml.safe_dump(params)


# (case, the file's text, what the message names besides the file)
PARAMS_CASES = [
    ("not YAML", "scale: x\ndata: [1, 2\n", ["not valid YAML", "line 2"]),
    ("not a mapping", "- 1\n- 2\n", ["expected a mapping"]),
    ("no scale", yaml.safe_dump({k: v for k, v in SMOKE.items() if k != "scale"}), ["scale: None"]),
    ("bad scale name", _with("scale", None, "a/b"), ["scale: 'a/b'", "letters, digits"]),
    ("unknown section", _with("trian", None, {}), ["unknown section 'trian'"]),
    ("unknown train section", _with("train", None, {"commons": {}}), ["train: unknown section 'commons'"]),
    ("section not a mapping", _with("rollout", None, [1]), ["rollout: [1], expected a mapping"]),
    ("unknown data key", _with("data", "famlies", ["stand"]), ["data: unknown key 'famlies'"]),
    ("unknown family", _with("data", "families", ["stand", "jump"]), ["data: families: unknown ['jump']"]),
    ("text for a number", _with("train.common", "lr", "1e-3"), ["train.common: lr: '1e-3'", "1.0e-3"]),
    ("word for an integer", _with("train.common", "steps", "ten"), ["train.common: steps: 'ten'", "an integer"]),
    ("bool for an integer", _with("rollout", "max_steps", True), ["rollout: max_steps: True", "an integer"]),
    ("pair of one", _with("data", "duration", [3.0]), ["data: duration: [3.0]", "a list of 2 numbers"]),
    ("out of range", _with("train.common", "warmup", -1), ["train.common + train.pretrain: warmup: -1", ">= 0"]),
    ("budget not a count", _with("train", "budget", 0), ["train.budget: 0, expected an integer > 0"]),
    ("steps beside a budget", _with("train.common", "steps", 100), ["train.common: steps: 100, but train.budget (60)"]),
    ("unknown preset", _with("train.common", "preset", "huge"), ["preset: 'huge'", "nano"]),
    ("negative noise", _with("rollout", "noise", -0.1), ["rollout: noise: -0.1", ">= 0"]),
    ("cap below prompt", _with("rollout", "max_steps", 10), ["rollout: prompt_steps, max_steps: 32, 10"]),
    ("no seeds", _with("study", "seeds", []), ["study: seeds: ()", "distinct seeds"]),
    ("repeated seeds", _with("study", "seeds", [1, 1]), ["study: seeds: (1, 1)"]),
    ("unknown split", _with("study", "long_splits", ["test"]), ["study: long_splits"]),
    ("unknown study key", _with("study", "sedes", [0]), ["study: unknown key 'sedes'"]),
    ("calibration point", _with("calibration", "points", [{"regime": "scratch"}]), ["points[0]", "data set"]),
    (
        "calibration point seeds",
        _with("calibration", "points", [{"regime": "scratch", "data": "small", "seeds": [3, 3]}]),
        ["points[0]: seeds: [3, 3]", "distinct seeds"],
    ),
    (
        "calibration value",
        _with("calibration", "points", [{"regime": "scratch", "data": "small", "lr": "x"}]),
        ["calibration: points[0]: lr: 'x'"],
    ),
]
# Every entry point that reads a params file, with the arguments it needs to get that far.
READERS = {
    "data": ["data"],
    "locomotion": ["locomotion"],
    "train": ["train", "scratch"],
    "evaluate": ["evaluate"],
    "calibrate": ["calibrate"],
}


@pytest.mark.parametrize("case, text, says", PARAMS_CASES, ids=[c[0] for c in PARAMS_CASES])
def test_bad_params_files_give_one_message_at_every_entry_point(tmp_path, capsys, case, text, says):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    messages = {
        verb: refused(
            capsys, [*argv, "--scale", str(bad), "--runs", str(tmp_path / "runs")], str(bad), *says, watch=(tmp_path,)
        )
        for verb, argv in READERS.items()
    }
    assert len(set(messages.values())) == 1, messages


def test_what_scale_means(tmp_path, capsys, monkeypatch):
    refused(capsys, ["train", "scratch", "--scale", "smok"], "params/smok.yaml", "no such params file", "smoke")
    refused(capsys, ["train", "scratch", "--scale", "../smoke"], "--scale '../smoke'", "a params file *.yaml")
    refused(capsys, ["data", "--scale", str(tmp_path / "none.yaml")], str(tmp_path / "none.yaml"), "no such")
    # A scale's own file carries its name: `--scale x` never writes to runs/<another scale>.
    (tmp_path / "mini.yaml").write_text(yaml.safe_dump({**SMOKE, "scale": "smoke"}))
    monkeypatch.setattr("hmg.config.params.PARAMS", tmp_path)
    refused(capsys, ["data", "--scale", "mini"], "mini.yaml: scale: 'smoke', expected 'mini'")


# -- notebook parameters --------------------------------------------------------------------------------
NOTEBOOK_CASES = [
    ("undeclared", ["-p", "scael", "default"], ["parameter 'scael'", "expected one of scale, runs, seeds, progress"]),
    ("wrong type", ["-p", "progress", "maybe"], ["parameter 'progress'", "'maybe' is a str, expected a bool"]),
    ("bad seeds", ["-y", "seeds: zero"], ["seeds: 'zero'", "a list of training seeds"]),
    ("bad params file", ["-p", "scale", "{bad}"], ["{bad}: unknown section 'trian'"]),
]


@pytest.mark.parametrize("case, params, says", NOTEBOOK_CASES, ids=[c[0] for c in NOTEBOOK_CASES])
def test_notebooks_refuse_bad_parameters(tiny_runs, tmp_path, case, params, says):
    paths, _ = tiny_runs
    bad = tmp_path / "bad.yaml"
    bad.write_text(_with("trian", None, {}))
    runs = tmp_path / "runs"
    out = tmp_path / "03_models.ipynb"
    before = snapshot(paths.root)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "papermill",
            "-k",
            "python3",
            str(ROOT / "notebooks" / "03_models.ipynb"),
            str(out),
            "-p",
            "runs",
            str(runs),
            "-p",
            "progress",
            "False",
            *[p.format(bad=bad) for p in params],
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    assert proc.returncode != 0
    for culprit in says:
        assert culprit.format(bad=bad) in proc.stderr, proc.stderr[-2000:]
    assert not runs.exists() and snapshot(paths.root) == before  # no run, record or figure was made
    assert "PapermillExecutionError" in proc.stderr or "Exception encountered" in out.read_text()


# -- checkpoints ----------------------------------------------------------------------------------------
def test_bad_checkpoints_for_evaluation_and_fine_tuning(world, tmp_path, capsys):
    paths, tmp = world
    real = tmp / "model" / "best.pt"
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    (tmp_path / "truncated.pt").write_bytes(real.read_bytes()[:2000])
    torch.save({"weights": 1}, tmp_path / "keys.pt")
    ckpt = torch.load(real, weights_only=False)
    ckpt["model_config"]["n_layer"] += 1
    torch.save(ckpt, tmp_path / "mismatch.pt")
    (tmp_path / "run").mkdir()
    runs = ["--runs", str(paths.root.parent)]
    evaluate = ["evaluate", *runs, "--episodes-per-clip", "1", "--quiet", "--model"]
    finetune = ["train", "finetune", *runs, *FAST, "--steps", "2", "--out", str(tmp_path / "ft"), "--init"]
    cases = [
        ("garbage.pt", "not a readable checkpoint"),
        ("truncated.pt", "not a readable checkpoint"),
        ("keys.pt", "checkpoint lacks ['train_config', 'model_config', 'head', 'model']"),
        ("mismatch.pt", "weights do not fit its model_config"),
        ("run", "no such checkpoint"),
    ]
    for name, says in cases:
        for argv in (evaluate, finetune):
            refused(
                capsys,
                [*argv, str(tmp_path / name)],
                str(tmp_path / name),
                says,
                watch=(tmp_path, paths.root / "evaluation"),
            )
    # An action head cannot be fine-tuned from (it is no pretraining run).
    refused(capsys, [*finetune, str(tmp / "model")], str(real), "expected a pretraining checkpoint", watch=(tmp_path,))


# -- command-line values --------------------------------------------------------------------------------
CLI_CASES = [
    ([], ["the following arguments are required: VERB"]),
    (["trian"], ["invalid choice: 'trian'"]),
    (["train", "scratch", "--stpes", "3"], ["unrecognized arguments: --stpes 3"]),
    (["train", "scratch", "--steps", "x"], ["argument --steps: invalid int value: 'x'"]),
    (["train", "scratch", "--steps", "0"], ["with the command line's --steps", "steps: 0, expected > 0"]),
    (["train", "scratch", "--fraction", "1.5"], ["fraction: 1.5, expected 0 < fraction <= 1"]),
    (["train", "scratch", "--context", "5"], ["context: 5", "divisor of the 32-step windows"]),
    (["train", "scratch", "--compile", "maybe"], ["argument --compile: expected true or false, got 'maybe'"]),
    (["train", "scratch", "--freeze", "trunk"], ["freeze: 'trunk' applies to finetune only"]),
    (["train", "finetune"], ["init: missing"]),
    (["train", "warmstart"], ["argument regime: invalid choice: 'warmstart'"]),
    (["evaluate", "--start", "middle"], ["with the command line's --start", "start: 'middle'"]),
    (["evaluate", "--max-steps", "10"], ["prompt_steps, max_steps: 32, 10"]),
    (["evaluate", "--split", "test"], ["argument --split: invalid choice: 'test'"]),
    (["evaluate", "--protocol", "val"], ["--protocol 'val'", "none of the study's protocols"]),
    (["evaluate", "--protocol", "push10"], ["--protocol 'push10'"]),
    (["evaluate", "--noise", "-1"], ["noise: -1.0, expected >= 0"]),
    (["locomotion", "--families", "jump"], ["--families: unknown ['jump']"]),
    (["locomotion", "--rollouts", "0"], ["--rollouts: expected at least 1, got 0"]),
    (["locomotion", "--expert", "nope"], ["--expert 'nope'"]),
    (["model", "--preset", "huge"], ["unknown GPT preset 'huge'"]),
    (["model", "--head", "tail"], ["unknown head 'tail'"]),
    (["inspect"], ["the following arguments are required: data_dir"]),
    (["data", "--mocapact-dir", "/nonexistent"], ["/nonexistent/small: directory does not exist"]),
    (["bench", "--seconds", "0"], ["--seconds 0.0"]),
    (["bench", "--data", "/nonexistent"], ["/nonexistent: directory does not exist"]),
]


@pytest.mark.parametrize("argv, says", CLI_CASES, ids=[" ".join(c[0]) or "no verb" for c in CLI_CASES])
def test_bad_command_line_values(tmp_path, capsys, argv, says):
    refused(
        capsys,
        [*argv, *(["--runs", str(tmp_path)] if argv[:1] in (["train"], ["evaluate"], ["data"]) else [])],
        *says,
        watch=(tmp_path,),
    )


def test_a_bad_command_line_is_one_line_and_no_traceback_in_a_real_process(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "hmg", "train", "scratch", "--lr", "-1"], capture_output=True, text=True, cwd=ROOT
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        f"error: {PARAMS / 'smoke.yaml'}: train.scratch with the command line's --lr: lr: -1.0, expected > 0"
    ]


def test_the_preset_names_are_the_model_presets():
    assert set(GPT_PRESETS) == set(PRESETS)


def test_make_leaves_no_half_executed_notebook(tmp_path):
    """A notebook that stops on bad input leaves neither its target nor its temporary file."""
    notebooks = tmp_path / "smoke" / "notebooks"
    proc = subprocess.run(
        [
            "make",
            "-C",
            str(ROOT),
            f"RUNS={tmp_path / 'smoke'}",
            "SCALE=smoke",
            "SEEDS=x",
            "-o",
            str(notebooks / "02_pretrain.ipynb"),
            str(notebooks / "03_models.ipynb"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode != 0 and "seeds: ['x'], expected a list of training seeds" in proc.stdout + proc.stderr
    assert not any(notebooks.iterdir())
