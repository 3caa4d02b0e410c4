"""The notebooks: one literal `parameters` cell, kernel python3, no stored outputs, and every one of them
executed at smoke scale through papermill, in order, as `make figures SCALE=smoke` runs them."""

import ast
import json
import re
from pathlib import Path

import pandas as pd
import papermill
import pytest
import yaml

from hmg.study.claims import COLUMNS, VERDICT_WORDS

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
DECLARED = {"scale", "runs", "seeds", "progress", "extras"}


def parameters_cell(path):
    cells = json.loads(path.read_text())["cells"]
    tagged = [c for c in cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1, f"{path.name}: expected one cell tagged 'parameters'"
    return "".join(tagged[0]["source"])


def test_notebook_hygiene():
    assert [p.stem for p in NOTEBOOKS] == [
        "01_data",
        "02_pretrain",
        "03_models",
        "04_dataset_size",
        "05_durability",
        "06_history",
        "07_metrics",
        "08_qualitative",
    ]
    for path in NOTEBOOKS:
        nb = json.loads(path.read_text())
        assert nb["metadata"]["kernelspec"]["name"] == "python3", path.name
        assert not any(c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code"), path.name
        names = set()
        for node in ast.parse(parameters_cell(path)).body:  # literals only: papermill does not re-derive
            assert isinstance(node, ast.Assign), f"{path.name}: only assignments in the parameters cell"
            ast.literal_eval(node.value)
            names |= {t.id for t in node.targets}
        assert names == DECLARED, path.name


def test_parameter_files_only_name_declared_notebook_parameters():
    for params in (ROOT / "params").glob("*.yaml"):
        section = (yaml.safe_load(params.read_text()) or {}).get("notebooks", {}) or {}
        unknown = set(section) - DECLARED
        assert not unknown, f"{params.name}: notebooks section names undeclared parameters {sorted(unknown)}"


def test_every_notebook_runs_at_smoke_scale(tmp_path):
    runs = tmp_path / "runs"
    for path in NOTEBOOKS:
        out = tmp_path / "executed" / path.name
        out.parent.mkdir(exist_ok=True)
        papermill.execute_notebook(
            str(path),
            str(out),
            kernel_name="python3",
            progress_bar=False,
            parameters={"scale": "smoke", "runs": str(runs), "progress": False},
            execution_timeout=600,
        )
    figures = runs / "smoke" / "figures"
    shown = {}  # the figures each executed notebook shows, by link (not embedded)
    for out in sorted((tmp_path / "executed").glob("*.ipynb")):
        shown[out.stem] = {Path(link).name for link in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", out.read_text())}
        assert all((figures / name).is_file() for name in shown[out.stem]), (out.stem, shown[out.stem])
    assert {"humanoid.png", "pretraining_curve.png", "learning_curves.png", "dataset_size.png"} <= set().union(
        *shown.values()
    ) and "qualitative_wave.png" in shown["08_qualitative"]
    for name in (
        "expert_quality.md",
        "humanoid.png",
        "models.md",
        "learning_curves.png",
        "dataset_size.png",
        "episode_lengths_val.png",
        "durability_train.md",
        "prediction_scores_val.tex",
        "qualitative_wave.png",
        "videos/wave-HMG.mp4",
        "stress_push.png",
        "stress_long.md",
        "continuation_val.md",
        "REPORT.md",
    ):
        assert (figures / name).exists(), name
    report = (figures / "REPORT.md").read_text()
    for section in ("## The paper's protocol", "## The stress protocol", "## Continuation", "## The paper's claims"):
        assert section in report, section
    # Episode lengths per family, and the mix of the data (smoke: in-place families only).
    assert "**Per family (validation)**" in report and "| squat " in report and "| all " in report
    assert "The mix: stepping families none; in-place families stand 1 + 1, wave 1 + 1, squat 1 + 1" in report
    assert "stepping share of transitions" in (figures / "datasets.md").read_text()
    # The study in the paper's regime: the report opens with the premise, under the budget rule.
    assert report.index("## The premise") < report.index("## Scale") < report.index("## The paper's protocol")
    assert "at most N = 60 optimiser steps; every run on Small or a share of it at most 80" in report
    assert "## Closed-loop learning curves" in report and (figures / "closed_loop_curves.csv").exists()
    models = pd.read_csv(figures / "models.csv")
    on_large = models[models.data.str.startswith("large")]
    assert set(on_large["step cap"]) == {60} and set(models[models.regime == "finetune"]["step cap"]) == {80}
    assert (models.steps <= models["step cap"]).all() and set(models.stopped) <= {"patience", "cap"}
    capped = models[models.stopped == "cap"]
    assert (capped.steps == capped["step cap"]).all()  # a run that stops by patience may do so at its cap
    assert (models["steps to best"] <= models.steps).all() and (models["epochs to best"] > 0).all()
    assert list(models[models.model == "HMG"].pretraining) == ["s0", "s1"]
    curves = pd.read_csv(figures / "closed_loop_curves.csv")
    assert list(curves.columns) == [
        "model", "seed", "step", "samples", "epochs", "val_mse", "mean_length_s", "low", "high"
    ]  # fmt: skip
    assert set(curves.model) == {"HMG", "MoCapAct-Small", "MoCapAct-Large"} and curves.val_mse.notna().all()
    assert (curves.groupby(["model", "seed"]).size() >= 4).all()
    sizes = pd.read_csv(figures / "models_scaling.csv")
    assert set(sizes.model) == {
        "pretrain", "Scratch-0.5", "Scratch-1", "MoCapAct-Small", "MoCapAct-Large", "HMG-quarter", "HMG-half", "HMG",
        "IDM-Large",
    }  # fmt: skip
    history = pd.read_csv(figures / "models_history.csv")  # the history study's runs, their pretraining included
    assert {"MoCapAct-Large", "Memoryless-Large", "pretrain (no_activation)"} <= set(history.model)
    assert set(history.stopped) <= {"patience", "cap"} and history["best val MSE"].notna().all()
    scaling = pd.read_csv(figures / "scaling.csv")
    assert list(scaling.columns[:1]) == ["regime"] and {
        "rollouts_per_snippet",
        "transitions",
        "seeds",
        "episodes",
        "protocol",
        "split",
        "mean_length_s",
        "low",
        "high",
    } <= set(scaling.columns)
    assert set(scaling.protocol) == {"paper", "push", "noise"}
    assert set(scaling.regime) == {"scratch", "finetune", "pseudo-labels"}
    rival = scaling[scaling.regime == "pseudo-labels"]
    assert set(rival.model) == {"IDM-Large"}  # placed at its action data, Small's
    assert set(rival.transitions) == set(scaling[scaling.model == "MoCapAct-Small"].transitions)
    paper = scaling[(scaling.protocol == "paper") & (scaling.regime == "scratch")].sort_values("rollouts_per_snippet")
    assert list(paper.rollouts_per_snippet) == [0.5, 1, 2, 4] and paper.transitions.is_monotonic_increasing
    assert (scaling.low <= scaling.mean_length_s).all() and (scaling.mean_length_s <= scaling.high).all()
    worth = pd.read_csv(figures / "data_worth.csv")
    assert {"fraction", "transitions", "multiplier", "low", "high", "reads"} <= set(worth.columns)
    assert list(worth.model) == ["HMG-quarter", "HMG-half", "HMG", "IDM-Large"]
    assert list(worth.fraction) == [0.25, 0.5, 1, 1]  # the rival's action data is all of Small
    assert set(worth.relation) <= {"=", "<", ">"} and (worth.multiplier > 0).all()
    inside = worth.relation == "="
    assert worth[~inside].low.isna().all() and (worth[inside].low <= worth[inside].high).all()  # a bound: no interval
    claims = pd.read_csv(figures / "claims.csv")
    assert tuple(claims.columns) == COLUMNS  # the test's unit, the runs per side, the margin, the detectable size
    assert claims.test.notna().all()  # every row names its test's unit; every comparison's is the training run
    assert claims[claims.claim != "div_vs_real"].test.str.startswith("runs").all()
    assert {"premise", "data_efficiency", "as_long_as_large", "context_matters"} <= set(claims.claim)
    assert set(claims.protocol) <= {
        "paper", "push", "noise", "continuation", "scores", "curves (fine-tuning)", "curves (with pretraining)",
        "context gap",
    }  # fmt: skip
    assert {"quicker", "more_data_helps_scratch", "small_fails_beyond_5s"} <= set(claims.claim)
    assert set(claims.verdict) <= set(VERDICT_WORDS)
    long_as = claims[claims.claim == "as_long_as_large"]
    assert (long_as.margin > 0).all() and long_as.test.str.contains("non-inferiority").all()
    assert set(long_as.verdict) <= {"supported", "not shown", "contradicted", "untestable"}
    few = claims[claims.reason.fillna("").str.startswith("too few runs")]
    assert len(few) and (few.verdict == "untestable").all()  # smoke's 1-2 runs per model cannot reach p < 0.05
    premise = claims[claims.claim == "premise"].set_index(["protocol", "split"]).verdict
    shares = claims[claims.claim == "recovered_share"]
    assert set(shares.split) == {f"val ({n})" for n in ("HMG", "HMG-half", "HMG-quarter", "IDM-Large")}
    assert shares.reason.str.contains(f"the premise is {premise[('paper', 'val')]} here").all()  # gated on paper, val
    assert (figures / "recovered_share.png").exists() and "## How much of the data's gain" in report
    for row in claims[claims.claim == "data_efficiency"].itertuples():
        if premise[(row.protocol, row.split)] != "supported":
            assert row.verdict == "untestable", row
    assert (figures / "scaling.png").exists() and (figures / "feedback_gains.md").exists()
    # Does the history help? The context curve (trained and cut points), the copycat measures and their claims.
    context = pd.read_csv(figures / "context.csv")
    assert set(zip(context.context, context.kind)) == {
        (1, "trained"), (8, "trained"), (32, "trained"), (8, "cut"), (1, "trained, no_activation"),
        (32, "trained, no_activation"), (32, "history dropout"),
    }  # fmt: skip
    assert {"val MSE (last position)", "val MSE (all positions)", "continuation (rad)", "squat (s)"} <= set(context)
    assert (context.low <= context.mean_length_s).all() and (context.mean_length_s <= context.high).all()
    assert (figures / "context.png").exists()
    copycat = pd.read_csv(figures / "copycat.csv").set_index("model")
    assert 0 < copycat.loc["MoCapAct-Large", "share on past"] < 1
    assert copycat.loc["MoCapAct-Large-no_activation", "share on past activation"] == 0  # it has no such channel
    assert "## Does the history help, and why?" in report
    assert {"context_helps", "copycat", "partial_observability"} <= set(claims.claim)
    assert set(claims[claims.claim == "partial_observability"].split) == {
        "val (context 32)", "val (context 1)", "val (HMG)"
    }  # fmt: skip
    # The rival: the IDM's errors beside the GPTs', IDM-Large on every protocol, its two claims.
    idm = pd.read_csv(figures / "idm.csv")
    assert list(idm.model) == ["IDM", "IDM", "IDM", "MoCapAct-Small", "HMG", "MoCapAct-Large", "IDM-Large"]
    assert (idm["action MSE"] > 0).all() and (idm["min"] <= idm["max"]).all()
    assert "## The rival: pseudo-labels" in report and "| IDM-Large " in report
    rival_claims = claims[claims.claim.isin(["pseudo_labels_vs_pretraining", "pseudo_labels_vs_large"])]
    assert set(zip(rival_claims.claim, rival_claims.protocol)) == {
        (c, p) for c in ("pseudo_labels_vs_pretraining", "pseudo_labels_vs_large")
        for p in ("paper", "push", "noise", "continuation")
    }  # fmt: skip
    for row in rival_claims.itertuples():
        if row.protocol != "continuation" and premise[(row.protocol, row.split)] != "supported":
            assert row.verdict == "untestable", row
    # The paper's analyses alone (the default scale's make): the same runs and records, no extras.
    for path in NOTEBOOKS:
        if path.stem in ("01_data", "02_pretrain", "08_qualitative"):
            continue
        run = lambda: papermill.execute_notebook(  # noqa: E731
            str(path),
            str(tmp_path / "executed" / f"paper-{path.name}"),
            kernel_name="python3",
            progress_bar=False,
            parameters={"scale": "smoke", "runs": str(runs), "progress": False, "extras": False},
            execution_timeout=600,
        )
        if path.stem == "06_history":
            with pytest.raises(papermill.PapermillExecutionError, match="make extras"):
                run()
        else:
            run()
    report = (figures / "REPORT.md").read_text()
    assert "## Beyond the paper (`make extras`)" in report and "## Does the history help" not in report
    assert "- `make extras-rival`: IDM-Large" in report and "- `make extras-history_dropout`" in report
    assert "## The rival" not in report and "Memoryless-Large" not in pd.read_csv(figures / "models.csv").model.values
    assert set(pd.read_csv(figures / "models_scaling.csv").model) == {
        "pretrain", "MoCapAct-Small", "MoCapAct-Large", "HMG-quarter", "HMG-half", "HMG"
    }  # fmt: skip
    claims = pd.read_csv(figures / "claims.csv")
    assert {"premise", "data_efficiency", "as_long_as_large"} <= set(claims.claim)
    assert not {"context_matters", "copycat", "pseudo_labels_vs_pretraining"} & set(claims.claim)
    with pytest.raises(papermill.PapermillExecutionError):  # a bad scale stops the notebook
        papermill.execute_notebook(
            str(NOTEBOOKS[0]),
            str(tmp_path / "bad.ipynb"),
            kernel_name="python3",
            progress_bar=False,
            parameters={"scale": "nonsense", "runs": str(runs)},
        )


def _make_rule(target: str) -> set[str]:
    """The prerequisites of a rule in Make's database."""
    import subprocess

    db = subprocess.run(["make", "-p", "-n", "-C", str(ROOT), "help"], capture_output=True, text=True).stdout
    rule = next(line for line in db.splitlines() if line.startswith(f"{target}:"))
    return set(rule.split("|")[0].split(":", 1)[1].split())


def test_make_reruns_a_notebook_for_the_modules_it_runs_on_only():
    """The notebook rule's prerequisites: the study's modules, not the command line, the benchmarks or the sweep."""
    needs = _make_rule("runs/default/notebooks/%.ipynb")
    assert {
        "notebooks/%.ipynb",
        "params/default.yaml",
        "hmg/study/study.py",
        "hmg/study/evaluation.py",
        "hmg/evaluate/rollout.py",
        "hmg/sim/collect.py",
        "hmg/config/params.py",
    } <= needs
    assert not {n for n in needs if n.startswith(("hmg/bench/", "hmg/cli/"))} | (
        needs & {"hmg/study/calibrate.py", "hmg/__main__.py", "hmg/study/publish.py"}
    )  # the command line, the benchmarks, the sweep and the publishing step never run in a notebook


def test_make_rebuilds_the_data_for_exactly_the_code_it_fingerprints():
    """The data target's sources are the files whose text the collection's fingerprint hashes."""
    from hmg.sim.collect import generating_files

    needs = _make_rule("runs/default/data/.done")
    sources = {n for n in needs if n.startswith("hmg/")}
    assert sources == {str(p.relative_to(ROOT)) for p in generating_files()}
    assert "hmg/sim/collect.py" in sources and "hmg/mocapact/h5.py" in sources
