"""The agent's three cameras: their compiled names in observation order (:data:`CAMERAS`:
the fixed top-down view of the whole maze, the ant's egocentric camera and the camera fixed to
the ant's frame at (-1, 0, 2) looking at it), the image size, and :class:`CameraRig`, which
draws them once per agent step with raw MuJoCo (with ``msaa=True`` its pixels equal
dm_control's ``physics.render``, tested in ``tests/test_ant_maze.py``). The cameras themselves
are added to the MJCF by :class:`~vep_torchrl.envs.ant_maze.scene.AntMazeTask`.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

__all__ = ["CAMERAS", "IMAGE_SIZE", "CameraRig"]

IMAGE_SIZE = 64
# compiled camera names, in observation order: top-down, egocentric, follow
CAMERAS = ("lowres_top_camera", "walker/egocentric", "walker/follow_camera")


def _gl_context(size: int):
    # mujoco fixes its GL backend when first imported, and torchrl imports it (importing
    # torchrl.envs probes mujoco.mjx) before this package can set MUJOCO_GL: without a display
    # that backend is GLFW, which fails. Take EGL directly unless another backend was asked for.
    if os.environ.get("MUJOCO_GL", "egl").lower().strip() == "egl":
        from mujoco.egl import GLContext
    else:
        from mujoco.gl_context import GLContext
    return GLContext(size, size)


class CameraRig:
    """Draws a model's fixed cameras into one uint8 ``[3 * n_cameras, size, size]`` array (RGB
    per camera, CHW) with its own GL context; what ``mujoco.Renderer`` does per camera, with
    dm_control's scene options (rangefinder rays hidden).

    :meth:`render` draws the cameras at ``data``'s state; :meth:`close` frees the GL context.
    :class:`~vep_torchrl.envs.ant_maze.AntMaze` holds one for :data:`CAMERAS` at :data:`IMAGE_SIZE`.

    Args:
        model: the compiled model whose fixed cameras are drawn.
        cameras: the camera ids, in the order their RGB planes are stacked.
        size: the images' side, pixels (square images).

    Examples:
        >>> from vep_torchrl.envs.ant_maze import CAMERAS, AntMaze, CameraRig
        >>> ant = AntMaze("empty7x7", render=False)
        >>> rig = CameraRig(ant.model, [ant.model.camera(name).id for name in CAMERAS], 16)
        >>> ant.reset()
        >>> frames = rig.render(ant.data)
        >>> frames.shape, frames.dtype
        ((9, 16, 16), dtype('uint8'))
        >>> [bool(view.std() > 0) for view in frames.reshape(3, 3, 16, 16)]  # each camera sees a scene
        [True, True, True]
        >>> rig.close()
    """

    def __init__(self, model: mujoco.MjModel, cameras: list[int], size: int):
        self.model, self.cameras, self.size = model, list(cameras), int(size)
        self._gl = _gl_context(self.size)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=10_000)
        self._option = mujoco.MjvOption()
        self._option.flags[mujoco.mjtVisFlag.mjVIS_RANGEFINDER] = False
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.size, self.size)
        self._frames = np.empty((len(self.cameras), self.size, self.size, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._gl.make_current()
        for i, cam in enumerate(self.cameras):
            self._camera.fixedcamid = cam
            mujoco.mjv_updateScene(self.model, data, self._option, self._perturb, self._camera,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(self._frames[i], None, self._rect, self._context)
        # GL rows run bottom-up
        return np.ascontiguousarray(self._frames[:, ::-1].transpose(0, 3, 1, 2)).reshape(-1, self.size, self.size)

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._context = None

