"""Differential inverse kinematics for the Panda grip site (damped least squares, MJX Jacobians).

An action ``a`` in [-1, 1]^7 is read as a 6-DoF end-effector delta pose plus a gripper command:

    a[0:3] * pos_scale   translation of the grip-site target in the world frame [m]
    a[3:6] * rot_scale   rotation vector (world frame) applied to the target orientation [rad]
    a[6]                 finger opening, -1 closed ... +1 fully open (0.04 m per finger)

The target pose is kept between steps (so tracking lag does not shrink commanded motion) and held
within ``max_lead`` of the measured pose (no wind-up against contacts). One damped least-squares
step maps the pose error to arm joint targets:  dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e,  q_target = q + dq,
clipped to the joint limits. The 6×6 solve is an unrolled Cholesky in plain jnp: no LAPACK or
cuSolver batch call (MJX's own batched Cholesky is what deadlocks jaxlib 0.10.2 on a 2-thread CPU).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx
from mujoco.mjx._src import support

from unisafe_jax.envs.blocks import franka


@dataclasses.dataclass(frozen=True)
class IKConfig:
    pos_scale: float = 0.05       # m per control step at |a| = 1 (1 m/s at 20 Hz)
    rot_scale: float = 0.15       # rad per control step at |a| = 1
    damping: float = 0.05         # λ of the damped least squares
    max_lead: float = 0.08        # m: target may run at most this far ahead of the grip site
    max_lead_rot: float = 0.3     # rad
    workspace_lo: tuple = (0.2, -0.4, 0.015)
    workspace_hi: tuple = (0.8, 0.4, 0.5)


def quat_mul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz,
                      aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_conj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_from_rotvec(v):
    angle = jnp.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(x/2)/x with a safe small-angle branch
    k = jnp.where(angle > 1e-8, jnp.sin(half) / jnp.maximum(angle, 1e-8), 0.5)
    return jnp.concatenate([jnp.cos(half), v * k], axis=-1)


def rotvec_from_quat(q):
    q = jnp.where(q[..., :1] < 0, -q, q)  # shortest rotation
    s = jnp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    k = jnp.where(s > 1e-8, angle / jnp.maximum(s, 1e-8), 2.0)
    return q[..., 1:] * k


def mat_to_quat(r):
    """(3, 3) rotation matrix -> (w, x, y, z) quaternion, w >= 0 (branch-free Shepperd)."""
    t = jnp.trace(r)
    cands = jnp.stack([
        jnp.array([1 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jnp.array([r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jnp.array([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]]),
        jnp.array([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 - r[0, 0] - r[1, 1] + r[2, 2]]),
    ])
    diag = jnp.array([t, r[0, 0], r[1, 1], r[2, 2]])
    q = cands[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def spd_solve(a, b):
    """Solve ``a x = b`` for a small symmetric positive definite ``a`` (n, n), unrolled Cholesky."""
    n = a.shape[0]
    l = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j] - sum(l[i][k] * l[j][k] for k in range(j))
            l[i][j] = jnp.sqrt(jnp.maximum(s, 1e-12)) if i == j else s / l[j][j]
    y = []
    for i in range(n):
        y.append((b[i] - sum(l[i][k] * y[k] for k in range(i))) / l[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(l[k][i] * x[k] for k in range(i + 1, n))) / l[i][i]
    return jnp.stack(x)


def grip_pose(d: mjx.Data, site: int):
    """Grip-site position (3,) and quaternion (4,) (w, x, y, z)."""
    return d.site_xpos[site], mat_to_quat(d.site_xmat[site])


def grip_jacobian(m: mjx.Model, d: mjx.Data, site: int, body: int, arm_dof) -> jax.Array:
    """(6, 7) Jacobian [linear; angular] of the grip site w.r.t. the arm joints."""
    jp, jr = support.jac(m, d, d.site_xpos[site], body)
    idx = jnp.asarray(arm_dof)
    return jnp.concatenate([jp[idx].T, jr[idx].T], axis=0)


def advance_target(cfg: IKConfig, target_pos, target_quat, pos, quat, delta):
    """Move the stored target by ``delta`` (6,) (already in metres / radians), keep it in the
    workspace and within ``max_lead`` of the measured pose (pos, quat)."""
    new_pos = target_pos + delta[:3]
    lead = new_pos - pos
    n = jnp.linalg.norm(lead)
    new_pos = pos + lead * jnp.minimum(1.0, cfg.max_lead / jnp.maximum(n, 1e-9))
    new_pos = jnp.clip(new_pos, jnp.array(cfg.workspace_lo), jnp.array(cfg.workspace_hi))
    new_quat = quat_mul(quat_from_rotvec(delta[3:6]), target_quat)
    rel = rotvec_from_quat(quat_mul(new_quat, quat_conj(quat)))
    ang = jnp.linalg.norm(rel)
    rel = rel * jnp.minimum(1.0, cfg.max_lead_rot / jnp.maximum(ang, 1e-9))
    new_quat = quat_mul(quat_from_rotvec(rel), quat)
    return new_pos, new_quat / jnp.linalg.norm(new_quat)


def dls_step(cfg: IKConfig, jac, q, pos, quat, target_pos, target_quat):
    """Arm joint targets (7,) after one damped least-squares step toward the target pose."""
    err = jnp.concatenate([target_pos - pos, rotvec_from_quat(quat_mul(target_quat, quat_conj(quat)))])
    a = jac @ jac.T + (cfg.damping ** 2) * jnp.eye(6)
    dq = jac.T @ spd_solve(a, err)
    return jnp.clip(q + dq, jnp.asarray(franka.JOINT_LOWER), jnp.asarray(franka.JOINT_UPPER))


def gripper_target(a_grip):
    """Finger position target [m] from the gripper command in [-1, 1]."""
    return franka.FINGER_MAX * 0.5 * (jnp.clip(a_grip, -1.0, 1.0) + 1.0)
