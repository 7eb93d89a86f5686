"""Headless MuJoCo rendering of RGB, metric depth and instance ids (services/sim/README.md).

EGL by default, OSMesa as the fallback; the backend must be chosen before mujoco is imported, so
this module imports it lazily. One colour pass gives RGB and depth together (exact with no MSAA),
a second segmentation pass gives ids. Depth is z along the optical axis, in metres.
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any

import numpy as np

from agentvln.services.sim.mjcf import ZFAR, ZNEAR, CameraSpec, CompiledScene

log = logging.getLogger(__name__)
_BACKENDS = ("egl", "osmesa")


def _import_mujoco(backend: str) -> Any:
    if backend not in _BACKENDS:
        raise ValueError(f"render backend must be one of {_BACKENDS}, got {backend!r}")
    current = os.environ.get("MUJOCO_GL")
    if current is None:
        os.environ["MUJOCO_GL"] = backend
        if backend == "osmesa":
            os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    elif current != backend:
        log.warning("MUJOCO_GL is already %r; using it instead of %r", current, backend)
    import mujoco

    return mujoco


class Renderer:
    """Renders one compiled scene from camera poses; not thread-safe (one GL context)."""

    def __init__(self, compiled: CompiledScene, camera: CameraSpec, backend: str = "egl") -> None:
        self.mj = mj = _import_mujoco(backend)
        self.camera = camera
        self.model = mj.MjModel.from_xml_string(compiled.xml)
        self.data = mj.MjData(self.model)
        self.geom_instance = compiled.geom_instance
        self._gl = mj.GLContext(camera.width, camera.height)
        self._gl.make_current()
        self._ctx = mj.MjrContext(self.model, mj.mjtFontScale.mjFONTSCALE_150)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mj.MjvScene(self.model, maxgeom=len(compiled.geom_instance) + 16)
        self._opt = mj.MjvOption()
        self._cam = mj.MjvCamera()
        self._cam.type = mj.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_CAMERA, "rgb")
        self._rect = mj.MjrRect(0, 0, camera.width, camera.height)
        self._rgb = np.empty((camera.height, camera.width, 3), np.uint8)
        self._zbuf = np.empty((camera.height, camera.width), np.float32)
        self._seg = np.empty((camera.height, camera.width, 3), np.uint8)
        self._closed = False

    def set_pose(self, x: float, y: float, yaw: float) -> None:
        mj = self.mj
        self.data.mocap_pos[0] = (x, y, self.camera.height_m)
        self.data.mocap_quat[0] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        mj.mj_kinematics(self.model, self.data)
        mj.mj_comPos(self.model, self.data)  # cameras move only with these (pitfall 2)
        mj.mj_camlight(self.model, self.data)
        mj.mjv_updateScene(self.model, self.data, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene)

    def render(self, x: float, y: float, yaw: float, *,
               instances: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """RGB (H x W x 3 uint8), depth (H x W float32 metres) and instance ids (H x W int32) or None."""
        if self._closed:
            raise RuntimeError("renderer is closed")
        mj = self.mj
        self._gl.make_current()
        self.set_pose(x, y, yaw)
        mj.mjr_render(self._rect, self._scene, self._ctx)
        mj.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._ctx)
        z = self._zbuf.astype(np.float64)
        depth = (ZNEAR * ZFAR / (ZFAR - z * (ZFAR - ZNEAR)))[::-1].astype(np.float32)
        depth[depth >= ZFAR * 0.999] = 0.0  # nothing there: no reading
        rgb = self._rgb[::-1].copy()
        ids = self._instances() if instances else None
        return rgb, depth, ids

    def _instances(self) -> np.ndarray:
        mj = self.mj
        flags = self._scene.flags
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mj.mjr_render(self._rect, self._scene, self._ctx)
            mj.mjr_readPixels(self._seg, None, self._rect, self._ctx)
        finally:
            flags[mj.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 0
        seg = self._seg[::-1]
        segid = seg[..., 0].astype(np.int32) | (seg[..., 1].astype(np.int32) << 8) | (seg[..., 2].astype(np.int32) << 16)
        segid = np.clip(segid, 0, len(self.geom_instance) - 1)
        return self.geom_instance[segid]

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._ctx.free()
            self._gl.free()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
