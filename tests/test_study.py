"""The study's own entry points: the calibration sweep and the study parameters, as tiny real runs."""

import pytest

from hmg.__main__ import main
from hmg.config import Params, StudyConfig
from hmg.paths import RunPaths
from hmg.study import Study


def test_calibration_sweep_trains_measures_and_tabulates(tiny_runs, capsys):
    paths, _ = tiny_runs
    assert main(["calibrate", "--scale", "smoke", "--runs", str(paths.root.parent), "--quiet"]) == 0
    table = (paths.root / "figures" / "calibration.csv").read_text().splitlines()
    assert table[0].startswith("regime,data,share of the set,lr,dropout,steps,best val MSE")
    assert [row.split(",")[0] for row in table[1:]] == ["scratch", "finetune"]
    assert (paths.root / "figures" / "calibration.png").exists()
    assert (paths.root / "calibration" / "datasmall-regimescratch-steps20" / "record.json").exists()


def test_seeds_per_model():
    s = Study(Params("smoke", study=StudyConfig(seeds=(0, 1, 2), ablation_seeds=(5,))), RunPaths.for_scale("smoke"))
    assert s.seeds_of("HMG") == (0, 1, 2) and s.seeds_of("MoCapAct-Small", [7]) == (7,)
    assert s.seeds_of("HMG-half") == s.seeds_of("Memoryless-Large") == (5,)
    for bad in (3, [], [0, -1], ["0"], [True]):
        with pytest.raises(ValueError, match="expected a list of training seeds"):
            s.seeds_of("HMG", bad)
    with pytest.raises(ValueError, match="model 'HMGG': expected one of HMG, MoCapAct-Large"):
        s.seeds_of("HMGG")
