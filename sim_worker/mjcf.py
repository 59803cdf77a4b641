"""MJCF for a generated scene: floor, walls, furniture, people and the robot.

Collision filtering keeps physics cheap and events exact: static geometry has
``contype=1``, people ``contype=4``, and only the robot has a ``conaffinity`` (``1|4``), so
every contact MuJoCo reports involves the robot (a collision event), and people (mocap bodies
moved kinematically) never touch walls or each other. The robot moves on two slide joints
and a yaw hinge driven by velocity actuators.

Offers:
    scene_xml: SceneSpec + Embodiment -> MJCF string. NUM_PEOPLE people are always declared
        (parked below the floor when unused) so a tracking episode needs no model rebuild.
"""

from __future__ import annotations

from sim_worker.embodiment import Embodiment
from sim_worker.scenes import WALL_HEIGHT, SceneSpec

__all__ = ["NUM_PEOPLE", "scene_xml"]

NUM_PEOPLE = 3
TIMESTEP = 0.02  # s
FLOOR_RGBA = {
    "apartment": "0.62 0.52 0.42 1",
    "house": "0.55 0.45 0.35 1",
    "commercial": "0.7 0.7 0.72 1",
    "institution": "0.6 0.65 0.6 1",
    "outdoor": "0.35 0.5 0.3 1",
}
WALL_RGBA = {
    "apartment": "0.93 0.9 0.82 1",
    "house": "0.88 0.84 0.78 1",
    "commercial": "0.85 0.87 0.9 1",
    "institution": "0.82 0.86 0.8 1",
    "outdoor": "0.45 0.35 0.25 1",
}


def _f(*values: float) -> str:
    return " ".join(f"{v:.4f}" for v in values)


def scene_xml(spec: SceneSpec, embodiment: Embodiment, width: int = 96, height: int = 96) -> str:
    """The MJCF of a scene with the given robot and an offscreen buffer of ``width x height``."""
    wall_h = 0.9 if spec.scene_type == "outdoor" else WALL_HEIGHT
    geoms = []
    for i, (x0, y0, x1, y1) in enumerate(spec.walls):
        geoms.append(
            f'<geom name="wall{i}" type="box" pos="{_f((x0 + x1) / 2, (y0 + y1) / 2, wall_h / 2)}" '
            f'size="{_f((x1 - x0) / 2, (y1 - y0) / 2, wall_h / 2)}" '
            f'rgba="{WALL_RGBA[spec.scene_type]}" contype="1" conaffinity="0"/>'
        )
    for obj in spec.objects:
        (x, y), (sx, sy, sz) = obj.pos, obj.size
        rgba = _f(*obj.rgba)
        if obj.shape == "cylinder":
            geoms.append(
                f'<geom name="obj_{obj.uid}" type="cylinder" pos="{_f(x, y, sz / 2)}" '
                f'size="{_f(sx / 2, sz / 2)}" rgba="{rgba}" contype="1" conaffinity="0"/>'
            )
        else:
            geoms.append(
                f'<geom name="obj_{obj.uid}" type="box" pos="{_f(x, y, sz / 2)}" '
                f'size="{_f(sx / 2, sy / 2, sz / 2)}" rgba="{rgba}" contype="1" conaffinity="0"/>'
            )
    people = []
    for i in range(NUM_PEOPLE):
        people.append(
            f'<body name="person{i}" mocap="true" pos="{_f(-5 - 2 * i, -5, -5)}">'
            f'<geom name="person{i}_torso" type="capsule" fromto="0 0 0.55 0 0 1.3" size="0.2" '
            f'rgba="0.8 0.2 0.2 1" contype="4" conaffinity="0"/>'
            f'<geom name="person{i}_legs" type="capsule" fromto="0 0 0.15 0 0 0.6" size="0.14" '
            f'rgba="0.15 0.15 0.25 1" contype="4" conaffinity="0"/>'
            f'<geom name="person{i}_head" type="sphere" pos="0 0 1.55" size="0.14" '
            f'rgba="0.9 0.75 0.6 1" contype="4" conaffinity="0"/></body>'
        )
    e = embodiment
    size = max(spec.width, spec.depth) + 2
    return f"""<mujoco model="{spec.scene_id}">
  <option timestep="{TIMESTEP}" integrator="implicitfast" gravity="0 0 0"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="{width}" offheight="{height}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <map znear="0.02" zfar="60"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.82 0.92" rgb2="0.45 0.55 0.7"
             width="64" height="64"/>
  </asset>
  <worldbody>
    <light pos="{_f(spec.width / 2, spec.depth / 2, 6)}" dir="0 0 -1" castshadow="false"
           diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" pos="{_f(spec.width / 2, spec.depth / 2, 0)}"
          size="{_f(size, size, 0.1)}" rgba="{FLOOR_RGBA[spec.scene_type]}"
          contype="0" conaffinity="0"/>
    {chr(10).join("    " + g for g in geoms).strip()}
    {"".join(people)}
    <body name="robot" pos="0 0 0">
      <joint name="robot_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="robot_y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="robot_yaw" type="hinge" axis="0 0 1" damping="0"/>
      <geom name="robot_body" type="cylinder" pos="0 0 0.2" size="{_f(e.radius, 0.18)}" mass="15"
            rgba="{_f(*e.color)}" contype="0" conaffinity="5" friction="0.2 0.005 0.0001"/>
      <camera name="ego" pos="{_f(0.05, 0, e.cam_height)}" xyaxes="0 -1 0 0 0 1"
              fovy="{e.cam_fovy:.2f}"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="act_x" joint="robot_x" kv="600"/>
    <velocity name="act_y" joint="robot_y" kv="600"/>
    <velocity name="act_yaw" joint="robot_yaw" kv="60"/>
  </actuator>
</mujoco>
"""
