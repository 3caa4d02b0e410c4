"""Frames and videos of motion completion: the policy humanoid beside its reference as a grey ghost.

As in the paper's qualitative figures, the humanoid is red while the expert prompts it and bronze
while the policy predicts; the ghost (the reference pose, offset sideways by one metre as MoCapAct's
`--ghost_offset 1`) is translucent grey. Rendering is headless: set MUJOCO_GL=egl (Mesa) or osmesa.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from hmg.evaluate.rollout import mocap_reference
from hmg.io import atomic_path
from hmg.mocapact.layout import CONTROL_TIMESTEP, REF_LOOKAHEAD
from hmg.paths import expert_reference
from hmg.sim.humanoid import Humanoid

PROMPT_RGBA = np.array([0.8, 0.15, 0.12, 1.0], dtype=np.float32)  # red
POLICY_RGBA = np.array([0.72, 0.45, 0.2, 1.0], dtype=np.float32)  # bronze
GHOST_RGBA = np.array([0.6, 0.6, 0.6, 0.35], dtype=np.float32)  # translucent grey
GHOST_OFFSET = np.array([0.0, 1.0, 0.0])


class Renderer:
    """Renders (qpos, reference qpos) pairs of the humanoid's model with a camera that follows it."""

    def __init__(self, humanoid: Humanoid, width: int = 480, height: int = 360):
        self.h, self.m = humanoid, humanoid.model
        self.renderer = mujoco.Renderer(self.m, height=height, width=width)
        self.data, self.ghost = mujoco.MjData(self.m), mujoco.MjData(self.m)
        self.option = mujoco.MjvOption()
        self.perturb = mujoco.MjvPerturb()
        self.camera = mujoco.MjvCamera()
        self.camera.distance, self.camera.elevation, self.camera.azimuth = 4.0, -12.0, 150.0
        self.walker_geoms = np.flatnonzero(self.m.geom_bodyid > 0)

    def frame(self, qpos: np.ndarray, reference: np.ndarray | None, prompted: bool) -> np.ndarray:
        """One RGB frame (H, W, 3) uint8."""
        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.m, self.data)
        self.camera.lookat[:] = self.data.xpos[self.h.root_body] + 0.5 * GHOST_OFFSET
        self.camera.lookat[2] = 1.0
        self.renderer.update_scene(self.data, self.camera)
        scene = self.renderer.scene
        colour = PROMPT_RGBA if prompted else POLICY_RGBA
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid in self.walker_geoms:
                g.rgba[:] = colour
        if reference is not None:
            self.ghost.qpos[:] = reference
            self.ghost.qpos[:3] += GHOST_OFFSET
            mujoco.mj_forward(self.m, self.ghost)
            first = scene.ngeom
            mujoco.mjv_addGeoms(self.m, self.ghost, self.option, self.perturb, mujoco.mjtCatBit.mjCAT_DYNAMIC, scene)
            for i in range(first, scene.ngeom):
                scene.geoms[i].rgba[:] = GHOST_RGBA
        return self.renderer.render().copy()

    def episode(self, qpos: np.ndarray, reference: np.ndarray | None, prompt_steps: int, every: int = 1) -> np.ndarray:
        """Frames of an episode's steps (every `every`-th), (N, H, W, 3)."""
        steps = range(0, len(qpos), every)
        return np.stack(
            [self.frame(qpos[t], None if reference is None else reference[t], t < prompt_steps) for t in steps]
        )

    def close(self) -> None:
        self.renderer.close()


def save_video(frames: np.ndarray, path: str | os.PathLike, every: int = 1) -> Path:
    """An mp4 at the simulation's speed (through mediapy and the ffmpeg binary of imageio-ffmpeg)."""
    import imageio_ffmpeg  # noqa: PLC0415
    import mediapy  # noqa: PLC0415

    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    path = Path(path)
    with atomic_path(path, keep_suffix=True) as tmp:
        mediapy.write_video(tmp, frames, fps=1.0 / (CONTROL_TIMESTEP * every))
    return path


def filmstrip(frames: np.ndarray, times_s: list[float]):
    """A row of frames with their times, as the paper's qualitative figures."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, len(frames), figsize=(2.2 * len(frames), 2.0))
    for ax, img, t in zip(np.atleast_1d(axes), frames, times_s):
        ax.imshow(img)
        ax.set_title(f"{t:.1f} s", fontsize=8)
        ax.axis("off")
    fig.subplots_adjust(wspace=0.02)
    return fig


def reference_qpos(
    clips_dir: str | os.PathLike,
    record: dict,
    humanoid: Humanoid | None = None,
    mocap_file: str | os.PathLike | None = None,
) -> np.ndarray | None:
    """The reference pose at every step of a motion-completion record: our expert's, else (given the
    humanoid) the clip's in `mocap_file`, as MoCapAct data has it; None without a reference."""
    path = expert_reference(clips_dir, record["clip"])
    if path.exists():
        ref = np.load(path)["qpos"]
    elif humanoid is not None and mocap_file is not None:
        ref = humanoid.model_qpos(mocap_reference(humanoid, mocap_file, record["clip"]).qpos)
    else:
        return None
    frames = np.minimum(record["start"] + np.arange(len(record["qpos"])), len(ref) - 1 - REF_LOOKAHEAD)
    return ref[frames]
