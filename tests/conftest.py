import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

# A tiny real dataset: 2 families x (1 train + 1 validation) behaviours of 2-2.5 s.
TINY = dict(
    families=("stand", "wave"),
    train_per_family=1,
    val_per_family=1,
    duration=(2.0, 2.5),
    small_rollouts=1,
    large_rollouts=2,
    quality_rollouts=1,
    workers=2,
)


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """RunPaths of a scale whose Small and Large sets were collected by the real entry point."""
    from hmg.config import DataConfig
    from hmg.paths import RunPaths
    from hmg.sim import collect

    paths = RunPaths("smoke", tmp_path_factory.mktemp("runs") / "smoke")
    rows = collect.collect(DataConfig(**TINY), paths, progress=False)
    return paths, rows
