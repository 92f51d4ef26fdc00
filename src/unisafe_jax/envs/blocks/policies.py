"""Scripted plucking controller with per-episode aggressiveness (pure JAX, vmap-able).

The controller reads the proprio vector (grip-site pos, quat, finger) and the privileged block
poses; it knows only the *nominal* block sizes (so Hard's size changes perturb its grasp).
Phases (control steps at 20 Hz):

    approach [0, t_descend)      above the robot-side end of c2, gripper open
    descend  [t_descend, t_close) down to the grasp point
    close    [t_close, t_pull)    gripper closes
    pull     [t_pull, ...)        the waypoint moves at ``pull_speed`` along ``pull_dir`` for
                                  ``pull_dist`` (away from the robot-side end of the tower)
    lift / hold                   raises c2 by ``lift`` and holds it clear of the tower

Aggressiveness, sampled per episode (:class:`ScriptedRanges`): pull speed (slow pulls drag c3
along by friction until it slides off c1; fast pulls leave it behind), pull direction noise
(yaw and pitch), grasp offset along and across c2 and in height. Friction physics alone decides
whether an episode succeeds; the ranges are tuned so that about half the Normal episodes fail.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from unisafe_jax.envs.blocks import ik

DOWN_QUAT = jnp.array([0.0, 0.0, 1.0, 0.0])  # scene.DOWN_ROT as (w, x, y, z)


@dataclasses.dataclass(frozen=True)
class ScriptedRanges:
    pull_speed: tuple = (0.05, 0.7)      # m/s, uniform
    yaw_noise: float = 0.12              # rad, std of the pull direction in the table plane
    pitch: tuple = (0.0, 0.2)            # rad, upward tilt of the pull direction, uniform
    grasp_dx: tuple = (-0.004, 0.008)    # m along c2 (towards its centre), uniform
    grasp_dy: float = 0.004              # m across c2, uniform ±
    grasp_dz: tuple = (0.0, 0.006)       # m above the pad-centre height, uniform
    pull_dist: float = 0.17
    lift: float = 0.05
    gain: float = 0.3
    t_descend: int = 25
    t_close: int = 45
    t_pull: int = 55
    c2_length: float = 0.11              # nominal, known to the controller
    pad_half: float = 0.009
    clearance: float = 0.05              # m above the grasp point during approach


def sample_params(key, r: ScriptedRanges = ScriptedRanges()):
    """Per-episode controller parameters (a dict of scalars)."""
    k = jax.random.split(key, 6)
    u = lambda kk, lo_hi: jax.random.uniform(kk, (), minval=lo_hi[0], maxval=lo_hi[1])
    return dict(pull_speed=u(k[0], r.pull_speed), yaw=r.yaw_noise * jax.random.normal(k[1], ()),
                pitch=u(k[2], r.pitch), dx=u(k[3], r.grasp_dx),
                dy=u(k[4], (-r.grasp_dy, r.grasp_dy)), dz=u(k[5], r.grasp_dz))


def init_carry(params, privileged, r: ScriptedRanges = ScriptedRanges()):
    """Grasp point (3,) from c2's initial pose (privileged (21,): c1, c2, c3 pos+quat)."""
    c2 = privileged[7:10]
    grasp = c2 + jnp.array([-0.5 * r.c2_length + r.pad_half + 0.003 + params["dx"], params["dy"],
                            0.004 + params["dz"]])
    return dict(grasp=grasp)


def act(params, carry, proprio, t, dt: float, r: ScriptedRanges = ScriptedRanges(),
        pos_scale: float = ik.IKConfig().pos_scale, rot_scale: float = ik.IKConfig().rot_scale):
    """Action (7,) in [-1, 1] at control step ``t`` (int scalar)."""
    grasp = carry["grasp"]
    ee, quat = proprio[:3], proprio[3:7]
    yaw, pitch = params["yaw"], params["pitch"]
    direction = jnp.array([-jnp.cos(pitch) * jnp.cos(yaw), jnp.cos(pitch) * jnp.sin(yaw), jnp.sin(pitch)])
    t_pull = jnp.maximum(t - r.t_pull, 0) * dt
    pulled = jnp.minimum(params["pull_speed"] * t_pull, r.pull_dist)
    pull_end_t = r.pull_dist / params["pull_speed"]
    lift = jnp.clip((t_pull - pull_end_t) / 0.5, 0.0, 1.0) * r.lift
    wp_pull = grasp + direction * pulled + jnp.array([0.0, 0.0, lift])
    above = grasp + jnp.array([0.0, 0.0, r.clearance])
    wp = jnp.where(t < r.t_descend, above, jnp.where(t < r.t_pull, grasp, wp_pull))
    # In the pull phase feed the waypoint forward at its speed, plus feedback on the error.
    ff = jnp.where((t >= r.t_pull) & (pulled < r.pull_dist), params["pull_speed"] * dt, 0.0) * direction
    a_pos = (ff + r.gain * (wp - ee)) / pos_scale
    rot_err = ik.rotvec_from_quat(ik.quat_mul(DOWN_QUAT, ik.quat_conj(quat)))
    a_rot = 0.5 * rot_err / rot_scale
    grip = jnp.where(t < r.t_close, 1.0, -1.0)
    return jnp.clip(jnp.concatenate([a_pos, a_rot, grip[None]]), -1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class ScriptedPolicy:
    """The scripted controller as a rollout policy: ``init(key, state) -> carry``,
    ``act(carry, state) -> (carry, action)`` (per environment; vmap for batches). Needs the
    env in ``obs_mode="dict"`` (reads ``proprio`` and ``privileged``)."""

    ranges: ScriptedRanges = ScriptedRanges()
    dt: float = 0.05

    def init(self, key, state):
        params = sample_params(key, self.ranges)
        return dict(params=params, **init_carry(params, state.obs["privileged"], self.ranges))

    def act(self, carry, state):
        a = act(carry["params"], carry, state.obs["proprio"], state.info["t"], self.dt, self.ranges)
        return carry, a
