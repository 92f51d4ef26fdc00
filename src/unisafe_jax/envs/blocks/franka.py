"""MJCF of an MJX-ready Franka Emika Panda built from its public kinematic parameters.

The link frames follow the manufacturer's modified-DH table (a, d, alpha):

    joint  a [m]    d [m]   alpha
    1      0        0.333   0
    2      0        0       -pi/2
    3      0        0.316   +pi/2
    4      0.0825   0       +pi/2
    5     -0.0825   0.384   -pi/2
    6      0        0       +pi/2
    7      0.088    0       +pi/2
    flange 0        0.107   0

written as MuJoCo body frames (``quat="1 -1 0 0"`` is a -90 degree turn about x), with the
datasheet joint limits and link masses. The parallel gripper has two slide joints (0..4 cm per
finger) driven by position actuators. Collision geometry is primitive only and deliberately
minimal: the palm and the two finger pads (boxes) collide with the blocks; the arm links are
capsules for looks (camera images) with collisions off, so MJX evaluates few contact pairs.
Gravity compensation on the arm bodies (``gravcomp``) lets moderate position gains track the
joint targets of the differential IK without sag.

Contact bits used by the scene: table ``contype=1 conaffinity=0``; blocks ``3/3``; gripper
``4/2``; so gripper-block, block-block and block-table pairs collide, nothing else.
"""

from __future__ import annotations

import numpy as np

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
# Datasheet limits (rad) for joints 1..7.
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
FINGER_MAX = 0.04  # m per finger
# A ready pose with the hand pointing down, fingers opening along world y.
HOME_QPOS = np.array([0.0, 0.2, 0.0, -2.2, 0.0, 2.4, -0.7853981634])
GRIP_SITE = "grip"
HAND_BODY = "hand"

# Position-actuator gains per joint (N m / rad) and joint damping (N m s / rad).
_KP = (1500, 1500, 1200, 1200, 600, 400, 300)
_KV = (120, 120, 90, 90, 40, 30, 20)
_MASS = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)
# Visual capsules per link: (fromto in the link frame, radius).
_LINK_CAPSULES = (
    ("0 0 -0.19 0 0 -0.03", 0.06),       # link1
    ("0 0 -0.06 0 0 0.06", 0.06),        # link2 (joint 2 housing)
    ("0 0 -0.15 0 0 -0.02", 0.055),      # link3
    ("0 0 -0.05 0 0 0.05", 0.055),       # link4 (elbow)
    ("0 0 -0.24 0 0 -0.02", 0.05),       # link5
    ("0 0 -0.04 0 0 0.03", 0.05),        # link6
    ("0 0 -0.02 0 0 0.08", 0.045),       # link7
)
_ARM_RGBA = "0.92 0.92 0.95 1"
_DARK_RGBA = "0.25 0.25 0.28 1"


def _joint(i: int) -> str:
    lo, hi = JOINT_LOWER[i], JOINT_UPPER[i]
    return (f'<joint name="{ARM_JOINTS[i]}" type="hinge" axis="0 0 1" range="{lo} {hi}" '
            f'damping="{_KV[i] * 0.25:.3f}" armature="0.1"/>')


def _link_geom(i: int) -> str:
    fromto, r = _LINK_CAPSULES[i]
    rgba = _ARM_RGBA if i % 2 == 0 else _DARK_RGBA
    return (f'<geom type="capsule" fromto="{fromto}" size="{r}" contype="0" conaffinity="0" '
            f'rgba="{rgba}" mass="{_MASS[i]}"/>')


def panda_body_xml(base_pos: str = "0 0 0") -> str:
    """The ``<body>`` tree of the arm and gripper (insert into ``<worldbody>``)."""
    # body frames: (pos, quat) of link i relative to link i-1 (modified DH above).
    frames = [
        ("0 0 0.333", "1 0 0 0"),
        ("0 0 0", "1 -1 0 0"),
        ("0 -0.316 0", "1 1 0 0"),
        ("0.0825 0 0", "1 1 0 0"),
        ("-0.0825 0.384 0", "1 -1 0 0"),
        ("0 0 0", "1 1 0 0"),
        ("0.088 0 0", "1 1 0 0"),
    ]
    parts = [f'<body name="link0" pos="{base_pos}">',
             '<geom type="cylinder" size="0.07 0.05" pos="0 0 0.05" contype="0" conaffinity="0" '
             f'rgba="{_DARK_RGBA}" mass="0.63"/>']
    for i, (pos, quat) in enumerate(frames):
        parts.append(f'<body name="link{i + 1}" pos="{pos}" quat="{quat}" gravcomp="1">')
        parts.append(_joint(i))
        parts.append(_link_geom(i))
    # Hand: flange + 0.107 m, turned -45 degrees about z (fingers along the flange's x-y diagonal).
    parts.append('<body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">')
    parts.append('<geom name="palm" type="box" size="0.02 0.09 0.025" pos="0 0 0.03" mass="0.73" '
                 f'contype="4" conaffinity="2" rgba="{_ARM_RGBA}"/>')
    # TCP between the finger pads.
    parts.append(f'<site name="{GRIP_SITE}" pos="0 0 0.1" size="0.005" rgba="1 0 0 0"/>')
    parts.append('<camera name="wrist" pos="0.05 0 0.04" xyaxes="0 1 0 0.95 0 0.3" fovy="70"/>')
    for side, quat in (("left", "1 0 0 0"), ("right", "0 0 0 1")):
        j = FINGER_JOINTS[0] if side == "left" else FINGER_JOINTS[1]
        parts.append(f'<body name="{side}_finger" pos="0 0 0.0584" quat="{quat}" gravcomp="1">')
        parts.append(f'<joint name="{j}" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" '
                     'damping="5" armature="0.05"/>')
        parts.append('<geom type="box" size="0.01 0.004 0.02" pos="0 0.012 0.02" contype="0" '
                     f'conaffinity="0" rgba="{_DARK_RGBA}" mass="0.015"/>')
        parts.append(f'<geom name="{side}_pad" type="box" size="0.009 0.004 0.012" pos="0 0.004 0.0416" '
                     'contype="4" conaffinity="2" friction="1.5 0.005 0.0001" condim="3" '
                     f'rgba="{_DARK_RGBA}" mass="0.0"/>')
        parts.append("</body>")
    parts.append("</body>")  # hand
    parts.extend(["</body>"] * 7)  # link7..link1
    parts.append("</body>")  # link0
    return "\n".join(parts)


def panda_actuator_xml() -> str:
    """Position actuators: 7 arm joints (rad) and one per finger (m)."""
    lines = []
    for i, j in enumerate(ARM_JOINTS):
        lines.append(f'<position name="act_{j}" joint="{j}" kp="{_KP[i]}" kv="{_KV[i]}" '
                     f'ctrlrange="{JOINT_LOWER[i]} {JOINT_UPPER[i]}" forcerange="-87 87"/>')
    for j in FINGER_JOINTS:
        lines.append(f'<position name="act_{j}" joint="{j}" kp="300" kv="25" ctrlrange="0 {FINGER_MAX}" '
                     'forcerange="-25 25"/>')
    return "\n".join(lines)
