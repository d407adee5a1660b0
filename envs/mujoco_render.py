"""A small offscreen renderer shared by the MuJoCo envs (Cube, Reacher).

One ``mujoco.Renderer`` per env instance, created once and reused for every frame. On the
software (OSMesa / EGL-on-CPU) renderer of the collection machines, MuJoCo's default visual
quality settings (shadow maps of 4096 px, 4x multisample offscreen buffers) make a 64 px frame
5-10x slower than needed, so both are switched off on the model *before* the GL context is
made: ``model.vis.quality.shadowsize = 0`` and ``model.vis.quality.offsamples = 0``.

Geoms that belong to a reference task but not to ours (OGBench's translucent goal cube, the
dm_control reacher target sphere) are hidden by moving them to a geom group that the scene
option does not draw; ``geom_group`` is a visual-only attribute (collisions are filtered by
``contype``/``conaffinity``), so the physics is unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np

HIDDEN_GROUP = 5
"""Geom group used for hidden geoms (MuJoCo's default ``MjvOption`` draws groups 0-2 only)."""


class MujocoRenderer:
    """Render RGB frames of a ``(model, data)`` pair from one named camera.

    Args:
        model: the ``mujoco.MjModel`` (its visual quality settings are changed in place).
        resolution: square frame size in pixels.
        camera: camera name or id of the fixed camera to render from.
        hidden_geoms: geom ids never drawn in frames.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        resolution: int,
        camera: str | int,
        hidden_geoms: Iterable[int] = (),
        supersample: int = 1,
    ):
        self.resolution = int(resolution)
        self.supersample = max(1, int(supersample))
        side = self.resolution * self.supersample
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        # The offscreen framebuffer must be at least as large as the frame.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), side)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), side)
        self._option = mujoco.MjvOption()
        for gid in hidden_geoms:
            model.geom_group[int(gid)] = HIDDEN_GROUP
        self._option.geomgroup[HIDDEN_GROUP] = 0
        self._camera = camera if isinstance(camera, str) else int(camera)
        self._renderer: mujoco.Renderer | None = mujoco.Renderer(model, side, side)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """The frame of ``data`` as uint8 ``(H, W, 3)`` (a fresh array)."""
        if self._renderer is None:
            raise RuntimeError("render() called after close()")
        self._renderer.update_scene(data, camera=self._camera, scene_option=self._option)
        img = self._renderer.render()
        k = self.supersample
        if k == 1:
            return np.array(img, dtype=np.uint8, copy=True)
        r = self.resolution
        mean = img.reshape(r, k, r, k, 3).mean(axis=(1, 3), dtype=np.float32)
        return np.round(mean).astype(np.uint8)

    def close(self) -> None:
        """Free the GL context; safe to call more than once."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
