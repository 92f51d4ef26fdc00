"""Small MJCF scenes for testing and benchmarking the ray-cast renderer (not the task scene).

``primitives_xml()``: a floor plane, one geom of every drawable type in distinct colours, an
invisible (alpha 0) and a hidden-group geom, a fixed ``front`` camera and a ``wrist`` camera on a
body moved by two slide joints and a hinge (qpos = [x, y, yaw]).

``arm_like_xml()``: about 30 drawable geoms laid out like the Franka block-plucking scene (table,
three-block tower, a chain of capsule links, fingers) with ``front`` and ``wrist`` cameras; 7
hinge joints so random qpos move the arm. Used by benchmarks/bench_render.py.
Collisions are off in both (contype 0): only the kinematics (poses) matter here.
"""

from __future__ import annotations


def primitives_xml() -> str:
    return """
<mujoco model="render_primitives">
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="floor" type="plane" size="1.5 1.5 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="box" type="box" pos="0.3 -0.05 0.1" size="0.1 0.15 0.1" euler="0 0 30" rgba="0.9 0.1 0.1 1"/>
    <geom name="ball" type="sphere" pos="-0.2 0.3 0.15" size="0.15" rgba="0.1 0.8 0.1 1"/>
    <geom name="caps" type="capsule" fromto="-0.3 -0.3 0.1 0.0 -0.45 0.3" size="0.05" rgba="0.1 0.2 0.9 1"/>
    <geom name="cyl" type="cylinder" pos="0.35 0.4 0.1" size="0.08 0.1" euler="30 0 0" rgba="0.9 0.9 0.1 1"/>
    <geom name="ell" type="ellipsoid" pos="-0.45 0.0 0.12" size="0.1 0.05 0.08" euler="0 20 40" rgba="0.1 0.8 0.8 1"/>
    <geom name="ghost" type="box" pos="0 0 0.3" size="0.1 0.1 0.1" rgba="1 1 1 0"/>
    <geom name="hidden" type="sphere" pos="0 0 0.3" size="0.12" group="3" rgba="1 0 1 1"/>
    <camera name="front" pos="1.6 0.0 1.1" xyaxes="0 1 0 -0.55 0 0.85" fovy="50"/>
    <body name="hand" pos="0 0 0.75">
      <joint name="hx" type="slide" axis="1 0 0"/>
      <joint name="hy" type="slide" axis="0 1 0"/>
      <joint name="hyaw" type="hinge" axis="0 0 1"/>
      <geom name="hand" type="box" size="0.04 0.06 0.03" rgba="0.8 0.3 0.8 1"/>
      <camera name="wrist" pos="0 0 -0.05" xyaxes="1 0 0 0 1 0" fovy="70"/>
    </body>
  </worldbody>
</mujoco>
"""


def arm_like_xml(n_links: int = 7) -> str:
    colors = ["0.95 0.95 0.95 1", "0.2 0.2 0.2 1"]
    links, closing = [], []
    for i in range(n_links):
        axis = "0 0 1" if i % 2 == 0 else "0 1 0"
        links.append(
            f'<body name="link{i}" pos="0 0 {0.0 if i == 0 else 0.12}">'
            f'<joint name="j{i}" type="hinge" axis="{axis}" range="-1 1"/>'
            f'<geom type="capsule" fromto="0 0 0 0 0 0.12" size="0.05" rgba="{colors[i % 2]}"/>'
            f'<geom type="sphere" pos="0 0 0.12" size="0.055" rgba="{colors[(i + 1) % 2]}"/>')
        closing.append("</body>")
    hand = ('<body name="hand" pos="0 0 0.14">'
            '<geom type="box" size="0.02 0.09 0.025" rgba="0.9 0.9 0.9 1"/>'
            '<geom type="box" pos="0 0.04 0.06" size="0.01 0.01 0.035" rgba="0.3 0.3 0.3 1"/>'
            '<geom type="box" pos="0 -0.04 0.06" size="0.01 0.01 0.035" rgba="0.3 0.3 0.3 1"/>'
            '<geom type="cylinder" pos="0 0 -0.02" size="0.04 0.01" rgba="0.2 0.2 0.2 1"/>'
            '<camera name="wrist" pos="0.05 0 0.02" xyaxes="0 -1 0 1 0 0" fovy="75"/>'
            '</body>')
    return f"""
<mujoco model="render_arm_like">
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.6 0.6 0.6 1"/>
    <geom name="table" type="box" pos="0.5 0 0.2" size="0.4 0.6 0.2" rgba="0.55 0.4 0.25 1"/>
    <geom name="leg" type="cylinder" pos="0.5 0 0.1" size="0.05 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="c1" type="box" pos="0.55 0 0.43" size="0.03 0.05 0.03" rgba="0.8 0.1 0.1 1"/>
    <geom name="c2" type="box" pos="0.55 0 0.49" size="0.05 0.05 0.03" rgba="0.1 0.7 0.1 1"/>
    <geom name="c3" type="box" pos="0.55 0 0.55" size="0.03 0.05 0.03" rgba="0.1 0.2 0.8 1"/>
    <geom name="base" type="cylinder" pos="0 0 0.42" size="0.08 0.02" rgba="0.9 0.9 0.9 1"/>
    <camera name="front" pos="1.5 0 0.9" xyaxes="0 1 0 -0.4 0 0.9" fovy="45"/>
    <body name="arm" pos="0 0 0.44">
      {''.join(links)}{hand}{''.join(closing)}
    </body>
  </worldbody>
</mujoco>
"""
