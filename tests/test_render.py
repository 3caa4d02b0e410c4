"""Headless rendering: the prompted humanoid is red, the predicting one bronze, the ghost grey."""

import numpy as np
import pytest

from hmg.evaluate.render import Renderer, filmstrip, reference_qpos, save_video
from hmg.sim.humanoid import Humanoid


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(Humanoid(), width=160, height=120)
    yield r
    r.close()


def colour_share(img, rgb):
    close = np.abs(img.astype(int) - np.array(rgb) * 255).max(axis=-1) < 60
    return close.mean()


def test_colours_and_ghost(renderer, tiny_runs, tmp_path):
    paths, _ = tiny_runs
    z = np.load(paths.clips / "SYN_wave_000.expert.npz")
    qpos = z["qpos"][:6]
    frames = renderer.episode(qpos, qpos, prompt_steps=3)
    assert frames.shape == (6, 120, 160, 3) and frames.dtype == np.uint8
    red, bronze = (0.8, 0.15, 0.12), (0.72, 0.45, 0.2)
    assert colour_share(frames[0], red) > 0.01 > colour_share(frames[0], bronze)
    assert colour_share(frames[5], bronze) > 0.01 > colour_share(frames[5], red)
    no_ghost = renderer.frame(qpos[0], None, prompted=True)
    assert not np.array_equal(no_ghost, frames[0])  # the ghost is drawn
    video = save_video(frames, tmp_path / "episode.mp4")
    assert video.stat().st_size > 1000
    fig = filmstrip(frames[::2], [0.0, 0.06, 0.12])
    assert len(fig.axes) == 3
    record = {"clip": "SYN_wave_000", "start": 2, "qpos": qpos}
    np.testing.assert_array_equal(reference_qpos(paths.clips, record)[0], z["qpos"][2])
    assert reference_qpos(paths.clips, {**record, "clip": "SYN_none_000"}) is None
