"""The block-plucking scene: table, Franka Panda, the three-block tower and two cameras.

Blocks (full sizes x, y, z in metres, DESIGN §3): base c1 0.10×0.10×0.03, middle c2
0.11×0.025×0.02 (long along world x, the block to pluck), top c3 0.04×0.06×0.02, stacked
c1 < c2 < c3 at ``tower_xy`` in front of the robot. c2 sticks out 5 mm past c1 on both x ends;
the gripper takes its robot-side end (fingers closing along y) and pulls it towards the robot.

Everything is generated here as MJCF text (no files are read, nothing is downloaded). Cameras:
``front`` (fixed, looking at the tower across the table) and ``wrist`` (on the hand).
"""

from __future__ import annotations

import dataclasses
from typing import Tuple

import mujoco
import numpy as np

from unisafe_jax.envs.blocks import franka

BLOCKS = ("c1", "c2", "c3")
CAMERAS = ("front", "wrist")
Vec3 = Tuple[float, float, float]
# Grip-site orientation with the hand pointing down; columns are tool x, y (finger axis), z.
DOWN_ROT = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static scene parameters (nominal, i.e. the Normal setting).

    sizes: full box sizes (x, y, z) of c1, c2, c3 [m]; masses [kg]; friction: tangential
    friction coefficient of each block (MuJoCo uses the max of the two geoms in contact).
    timestep: physics step [s]; iterations / ls_iterations: MJX Newton solver budget.

    Measured (MuJoCo C, this scene, dt = 0.01 s): with 4 Newton iterations the thin, light c2
    squeezed between the finger pads blew up (block speeds > 60 m/s within one substep) in
    most pulls; with 20 the same pulls behaved physically (slow pulls drag c3 along by friction,
    fast pulls leave it on c1). c2/c3 are smooth (friction 0.1, the c2–c3 contact uses the max
    of the two) so that a pull faster than about sqrt(2 μ g · 0.055) ≈ 0.33 m/s plucks cleanly.
    """

    sizes: Tuple[Vec3, Vec3, Vec3] = ((0.10, 0.10, 0.03), (0.11, 0.025, 0.02), (0.04, 0.06, 0.02))
    masses: Vec3 = (0.30, 0.06, 0.05)
    friction: Vec3 = (0.5, 0.1, 0.1)
    tower_xy: Tuple[float, float] = (0.55, 0.0)
    timestep: float = 0.01
    iterations: int = 15
    ls_iterations: int = 8
    cone: str = "pyramidal"

    def __post_init__(self):
        s = np.asarray(self.sizes, dtype=float)
        if s.shape != (3, 3) or (s <= 0).any():
            raise ValueError(f"sizes must be three positive (x, y, z) triples, got {self.sizes}")
        if len(self.masses) != 3 or min(self.masses) <= 0:
            raise ValueError(f"masses must be three positive numbers, got {self.masses}")
        if len(self.friction) != 3 or min(self.friction) <= 0:
            raise ValueError(f"friction must be three positive numbers, got {self.friction}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"cone must be 'pyramidal' or 'elliptic', got {self.cone!r}")
        if not 0 < self.timestep <= 0.02:
            raise ValueError(f"timestep must lie in (0, 0.02] s, got {self.timestep}")


def tower_positions(sizes, tower_xy) -> np.ndarray:
    """(3, 3) resting centre positions of c1, c2, c3 for full ``sizes`` (3, 3)."""
    sizes = np.asarray(sizes)
    h = sizes[:, 2]
    z = np.array([h[0] / 2, h[0] + h[1] / 2, h[0] + h[1] + h[2] / 2])
    return np.stack([np.full(3, tower_xy[0]), np.full(3, tower_xy[1]), z], axis=1)


def _look_at(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    d = np.asarray(target, float) - np.asarray(pos, float)
    d /= np.linalg.norm(d)
    x = np.cross(d, up)
    x /= np.linalg.norm(x)
    y = np.cross(-d, x)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def scene_xml(cfg: SceneConfig = SceneConfig()) -> str:
    """MJCF text of the whole scene."""
    pos = tower_positions(cfg.sizes, cfg.tower_xy)
    rgba = ("0.45 0.55 0.75 1", "0.95 0.55 0.15 1", "0.3 0.75 0.35 1")
    blocks = []
    for i, name in enumerate(BLOCKS):
        hx, hy, hz = (0.5 * v for v in cfg.sizes[i])
        blocks.append(
            f'<body name="{name}" pos="{pos[i, 0]} {pos[i, 1]} {pos[i, 2]}">'
            f'<freejoint name="{name}_free"/>'
            f'<geom name="{name}_geom" type="box" size="{hx} {hy} {hz}" mass="{cfg.masses[i]}" '
            f'friction="{cfg.friction[i]} 0.005 0.0001" contype="3" conaffinity="3" condim="3" '
            f'rgba="{rgba[i]}"/></body>')
    tx, ty = cfg.tower_xy
    front_pos = (tx + 0.30, ty + 0.24, 0.22)
    front = (f'<camera name="front" pos="{front_pos[0]} {front_pos[1]} {front_pos[2]}" '
             f'xyaxes="{_look_at(front_pos, (tx - 0.06, ty, 0.05))}" fovy="55"/>')
    return f"""<mujoco model="unisafe_block_pluck">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" integrator="implicitfast" solver="Newton" cone="{cfg.cone}"
          iterations="{cfg.iterations}" ls_iterations="{cfg.ls_iterations}">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <light pos="0.5 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="1.5 1.5 0.05" contype="1" conaffinity="0"
          friction="0.8 0.005 0.0001" rgba="0.62 0.52 0.42 1"/>
    {front}
    {franka.panda_body_xml()}
    {"".join(blocks)}
  </worldbody>
  <actuator>
    {franka.panda_actuator_xml()}
  </actuator>
</mujoco>
"""


def build_model(cfg: SceneConfig = SceneConfig()) -> mujoco.MjModel:
    """Compile the scene into an ``mujoco.MjModel``."""
    return mujoco.MjModel.from_xml_string(scene_xml(cfg))


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Integer addresses into the compiled model (all static Python ints / tuples)."""

    arm_qpos: Tuple[int, ...]
    arm_dof: Tuple[int, ...]
    finger_qpos: Tuple[int, ...]
    block_qpos: Tuple[int, ...]   # start of each block's 7 free-joint qpos
    block_dof: Tuple[int, ...]    # start of each block's 6 dofs
    block_body: Tuple[int, ...]
    block_geom: Tuple[int, ...]
    grip_site: int
    hand_body: int
    arm_actuators: Tuple[int, ...]
    finger_actuators: Tuple[int, ...]


def scene_index(m: mujoco.MjModel) -> SceneIndex:
    jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
    aid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
    bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    arm = [jid(j) for j in franka.ARM_JOINTS]
    fin = [jid(j) for j in franka.FINGER_JOINTS]
    free = [jid(f"{b}_free") for b in BLOCKS]
    return SceneIndex(
        arm_qpos=tuple(int(m.jnt_qposadr[j]) for j in arm),
        arm_dof=tuple(int(m.jnt_dofadr[j]) for j in arm),
        finger_qpos=tuple(int(m.jnt_qposadr[j]) for j in fin),
        block_qpos=tuple(int(m.jnt_qposadr[j]) for j in free),
        block_dof=tuple(int(m.jnt_dofadr[j]) for j in free),
        block_body=tuple(bid(b) for b in BLOCKS),
        block_geom=tuple(gid(f"{b}_geom") for b in BLOCKS),
        grip_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, franka.GRIP_SITE),
        hand_body=bid(franka.HAND_BODY),
        arm_actuators=tuple(aid(f"act_{j}") for j in franka.ARM_JOINTS),
        finger_actuators=tuple(aid(f"act_{j}") for j in franka.FINGER_JOINTS),
    )


def solve_home(m: mujoco.MjModel, target_pos, iters: int = 200) -> np.ndarray:
    """Arm joint angles (7,) placing the grip site at ``target_pos`` with the hand pointing down
    (tool z along world -z, fingers closing along world y: ``DOWN_ROT``), by damped least squares on the CPU."""
    idx = scene_index(m)
    d = mujoco.MjData(m)
    q = franka.HOME_QPOS.copy()
    r_des = DOWN_ROT
    for _ in range(iters):
        d.qpos[list(idx.arm_qpos)] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        p = d.site_xpos[idx.grip_site]
        r = d.site_xmat[idx.grip_site].reshape(3, 3)
        err_p = np.asarray(target_pos) - p
        err_r = 0.5 * sum(np.cross(r[:, k], r_des[:, k]) for k in range(3))
        jp = np.zeros((3, m.nv))
        jr = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, idx.grip_site)
        j = np.concatenate([jp, jr])[:, list(idx.arm_dof)]
        e = np.concatenate([err_p, err_r])
        dq = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), e)
        q = np.clip(q + dq, franka.JOINT_LOWER + 0.05, franka.JOINT_UPPER - 0.05)
    return q
