"""The scene description as a MuJoCo model (MJCF), plus the table from geom to instance id.

Settings as measured for speed and exact depth (docs/performance.md, Simulator): no MSAA (``offsamples=0``), explicit clipping
planes in metres (``statistic extent=1``), the vertical FOV computed from the horizontal one, the
camera in a mocap body so moving it is a pose write, not a physics step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

from agentvln.services.sim.scene import Scene

ZNEAR, ZFAR = 0.02, 40.0


@dataclass(frozen=True)
class CameraSpec:
    width: int = 640
    height: int = 480
    hfov_deg: float = 110.0
    height_m: float = 1.25
    tilt_deg: float = 0.0  # positive looks down

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2 * math.atan(math.tan(math.radians(self.hfov_deg) / 2) * self.height / self.width))


@dataclass(frozen=True)
class CompiledScene:
    xml: str
    geom_instance: np.ndarray  # segid (geom index + 1) -> instance id; 0 = background


def _f(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def to_mjcf(scene: Scene, camera: CameraSpec) -> CompiledScene:
    tilt = math.radians(camera.tilt_deg)
    # camera frame in the mocap body (x forward, y left, z up): image right = -y, image up rotated by the tilt
    up = (math.sin(tilt), 0.0, math.cos(tilt))
    assets, geoms, instance = [], [], [0]
    for room in scene.rooms:
        c1, c2 = scene.floor_colours.get(room.index, ((0.6, 0.6, 0.6), (0.5, 0.5, 0.5)))
        assets.append(f'<texture name="floor{room.index}" type="2d" builtin="checker" width="64" height="64" '
                      f'rgb1="{_f(*c1)}" rgb2="{_f(*c2)}"/>')
        assets.append(f'<material name="floor{room.index}" texture="floor{room.index}" texrepeat="2 2" '
                      f'texuniform="true"/>')
    for obj in scene.objects:
        for k, part in enumerate(obj.parts):
            attrs = (f'name={quoteattr(f"i{obj.instance}_{k}")} type="{part.kind}" pos="{_f(*part.center)}" '
                     f'size="{_f(*part.size)}" contype="0" conaffinity="0"')
            if obj.category == "floor":
                attrs += f' material="floor{obj.room}"'
            else:
                attrs += f' rgba="{_f(*part.rgb, 1.0)}"'
            geoms.append(f"<geom {attrs}/>")
            instance.append(obj.instance)
    cx, cy = scene.width / 2, scene.depth / 2
    xml = f"""<mujoco model={quoteattr(scene.scene_id)}>
  <compiler angle="radian"/>
  <statistic extent="1" center="{_f(cx, cy, 1.0)}"/>
  <visual>
    <global offwidth="{camera.width}" offheight="{camera.height}" fovy="{_f(camera.fovy_deg)}"/>
    <quality offsamples="0" shadowsize="0"/>
    <map znear="{ZNEAR}" zfar="{ZFAR}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <asset>
    {chr(10).join('    ' + a for a in assets).strip()}
  </asset>
  <worldbody>
    <light directional="true" pos="{_f(cx, cy, 3)}" dir="0.3 0.2 -1" diffuse="0.35 0.35 0.35" specular="0 0 0"
           castshadow="false"/>
    <light directional="true" pos="{_f(cx, cy, 3)}" dir="-0.3 -0.2 -1" diffuse="0.2 0.2 0.2" specular="0 0 0" castshadow="false"/>
    {chr(10).join('    ' + g for g in geoms).strip()}
    <body name="agent" mocap="true" pos="0 0 {_f(camera.height_m)}">
      <camera name="rgb" fovy="{_f(camera.fovy_deg)}" xyaxes="0 -1 0 {_f(*up)}"/>
    </body>
  </worldbody>
</mujoco>
"""
    return CompiledScene(xml=xml, geom_instance=np.array(instance, dtype=np.int32))
