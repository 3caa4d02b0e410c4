"""Did a rerun reproduce the study? The fingerprint of the data's stages, and `python -m hmg verify` on a shipped
smoke run's figures: an unchanged rerun passes, a changed verdict fails, intervals that no longer overlap and
the first differing stage of the data are named."""

import shutil
import subprocess
from pathlib import Path

import pandas as pd

from hmg.__main__ import main
from hmg.paths import ROOT
from hmg.study.fingerprint import STAGES, data_fingerprint
from hmg.study.verify import Reference, first_difference, intervals, verify

SMOKE = Path(__file__).parent / "fixtures" / "smoke_figures"


def run_verify(capsys, figures, reference):
    code = main(["verify", "--scale", "smoke", "--figures", str(figures), "--reference", str(reference)])
    return code, capsys.readouterr().out


def test_the_fingerprint_follows_the_computation(tiny_runs):
    paths, _ = tiny_runs
    table = data_fingerprint(paths)
    assert list(table["stage"][:2]) == ["standing equilibrium", "standing gain"]
    assert [STAGES.index(s) for s in table["stage"]] == sorted(STAGES.index(s) for s in table["stage"])
    assert table["sha256"].str.fullmatch(r"[0-9a-f]{16}|").all() and (table["l1"] >= 0).all()
    assert data_fingerprint(paths).equals(table)  # read again: the same
    moved = table.copy()
    later = moved.index[moved["stage"] == "first rollout"][0]
    gains = moved.index[(moved["stage"] == "gains") & (moved["sha256"] != "")]
    moved.loc[later, "sha256"] = "0" * 16
    assert first_difference(table, moved)["stage"] == "first rollout"
    if len(gains):  # an earlier stage that differs is the one named
        moved.loc[gains[0], ["sha256", "l1"]] = ["1" * 16, moved.loc[gains[0], "l1"] * (1 + 1e-15)]
        parted = first_difference(table, moved)
        assert parted["stage"] == "gains" and parted["rows"] == 2 and parted["relative_l1"] < 1e-14
    assert first_difference(table, table) is None


def test_an_unchanged_rerun_passes(tmp_path, capsys):
    rerun = shutil.copytree(SMOKE, tmp_path / "rerun")
    code, out = run_verify(capsys, rerun, SMOKE)
    claims = len(pd.read_csv(SMOKE / "claims.csv"))
    files = sum(1 for p in SMOKE.rglob("*") if p.is_file())
    assert code == 0, out
    assert f"verdicts: {claims} of {claims} the same" in out
    assert f"files: {files} of {files} byte-identical" in out
    assert "every stage of the fingerprint is the same" in out and "the same verdicts" in out
    runs = sum(pd.read_csv(f)["run"].nunique() for f in SMOKE.glob("models*_fingerprint.csv"))
    assert f"training: {runs} of {runs} runs the same at every logged step" in out


def test_the_first_training_step_that_parts_is_named(tmp_path, capsys):
    rerun = shutil.copytree(SMOKE, tmp_path / "rerun")
    losses = pd.read_csv(rerun / "models_fingerprint.csv")
    later = losses.index[losses["run"] == losses["run"].iloc[0]][1:]  # the run's second logged step onwards
    losses.loc[later, "train_loss"] *= 1 + 1e-6
    losses.to_csv(rerun / "models_fingerprint.csv", index=False)
    code, out = run_verify(capsys, rerun, SMOKE)
    assert code == 0 and f"parts: {losses['run'].iloc[0]} at step {losses.loc[later[0], 'step']} " in out


def test_a_changed_verdict_fails_and_moved_intervals_are_named(tmp_path, capsys):
    rerun = shutil.copytree(SMOKE, tmp_path / "rerun")
    lengths = pd.read_csv(rerun / "episode_lengths_val.csv")
    lengths.loc[1, "95% CI"] = "[90.00, 91.00]"  # no overlap with any reference interval
    lengths.to_csv(rerun / "episode_lengths_val.csv", index=False)
    code, out = run_verify(capsys, rerun, SMOKE)
    assert code == 0, out  # intervals apart are reported, verdicts decide
    assert f"apart: episode_lengths_val.csv {lengths.loc[1, 'model']}" in out and "-> [90, 91]" in out
    claims = pd.read_csv(rerun / "claims.csv")
    was = claims.loc[0, "verdict"]
    claims.loc[0, "verdict"] = "contradicted" if was != "contradicted" else "supported"
    claims.to_csv(rerun / "claims.csv", index=False)
    code, out = run_verify(capsys, rerun, SMOKE)
    assert code == 1 and "NOT reproduced" in out
    assert f"differs: {claims.loc[0, 'claim']} ({claims.loc[0, 'protocol']}, {claims.loc[0, 'split']}): {was} ->" in out
    (rerun / "claims.csv").unlink()
    code, out = run_verify(capsys, rerun, SMOKE)
    assert code == 1 and "-> (absent)" in out and "missing from the rerun: claims.csv" in out


def test_every_kind_of_interval_is_read():
    table = pd.DataFrame(
        {
            "model": ["A", "B"],
            "mean length (s)": [4.0, 5.0],
            "95% CI": ["[3.50, 4.50]", "[4.90, 5.10]"],
            "survival": [0.5, 0.6],
            "low": [0.4, 0.5],
            "high": [0.6, 0.7],
            "length low": [1.0, 2.0],
            "length high": [1.5, 2.5],
            "DIV": [9.0, 8.0],
            "DIV ± (95%)": [0.5, 0.25],
        }
    )
    spans = intervals(table)
    assert set(spans) == {"95% CI", "survival", "length", "DIV"}
    assert spans["95% CI"].iloc[1].tolist() == [4.9, 5.1] and spans["DIV"].iloc[1].tolist() == [7.75, 8.25]


def test_the_committed_figures_are_read_from_git(tmp_path, capsys):
    listed = subprocess.run(
        ["git", "-C", str(ROOT), "ls-tree", "-r", "--name-only", "HEAD", "--", "figures"],
        capture_output=True,
        text=True,
    )
    if listed.returncode != 0 or not listed.stdout:
        return  # not a git checkout (an unpacked archive): nothing committed to compare with
    rerun = tmp_path / "figures"
    for name in listed.stdout.splitlines():
        target = rerun / Path(name).relative_to("figures")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(subprocess.run(["git", "-C", str(ROOT), "show", f"HEAD:{name}"], capture_output=True).stdout)
    result = verify(rerun, Reference("git:HEAD", ROOT / "figures"))
    assert result.same_verdicts and not result.different and not result.missing
    assert main(["verify", "--scale", "default", "--figures", str(rerun)]) == 0
    assert "the same verdicts" in capsys.readouterr().out
