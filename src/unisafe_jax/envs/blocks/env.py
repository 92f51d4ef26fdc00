"""MJX block-plucking environment in the Brax / MuJoCo Playground style.

``env = BlockPluckEnv(BlocksConfig(setting="normal"))``; ``state = env.reset(key)``;
``state = env.step(state, action)``; both pure and jit/vmap-able. ``State`` is
``brax.envs.base.State`` (a ``flax.struct.dataclass``: ``pipeline_state`` = ``mjx.Data``,
``obs``, ``reward``, ``done``, ``metrics``, ``info``), so Brax's wrappers and trainers apply.

Action (7,) in [-1, 1]: grip-site delta pose (3 translation, 3 rotation vector) + gripper (see
``ik``). Values outside [-1, 1] are clipped; NaN / inf entries are replaced by 0 (no motion) and
counted in ``metrics["invalid_action"]`` (a jitted step cannot raise; use
:func:`check_action` on the host to reject instead).

Control at ``1 / ctrl_dt`` = 20 Hz with ``substeps`` physics steps each; at most ``max_steps``.
Labels every step in ``info["label"]`` (+1 safe / -1 failure; failure is absorbing). The episode
ends ``post_failure_steps`` steps after the first failure, ``success_hold_steps`` steps after
success first holds, or at ``max_steps`` (incompletion if neither happened).
``info["outcome"]``: 0 running / incomplete, 1 success, -1 failure. ``info["last_action"]`` (7,):
the (sanitised) action the last step executed, zeros after ``reset`` (Brax's ``AutoResetWrapper``
leaves ``info`` alone, so there it still holds the last episode's final action: detect a first step
by the sim time, as ``step`` does) -- what a policy that keeps its own world-model posterior feeds it
when a safety filter may have replaced its proposal. A step from a state with
sim time 0 (a reset, also one made by Brax's ``AutoResetWrapper``, which resets only
``pipeline_state`` and ``obs``) restarts these episode counters.

Observations: ``obs_mode="vector"`` gives a flat float32 vector (proprio, arm joints, block
poses and velocities relative to c1's nominal place) for state-based RL; ``obs_mode="dict"``
gives ``{"proprio": (8,) EE pos 3 + quat 4 + finger opening 1, "ee_pose": (7,) EE pos 3 + quat 4,
"state": vector, "privileged": (21,)}`` plus ``"front"`` / ``"wrist"`` uint8 (S, S, 3) images when
``image_size`` is 64 or 128. ``ee_pose`` is the paper's 7-D proprioception (what the world model
reads); the finger opening in ``proprio`` serves the scripted and BC controllers.

Settings: ``normal`` (nominal blocks; tower xy jitter ±1 cm, arm start jitter) and ``hard``
(per reset: each block dimension ×U[0.85, 1.15], masses ×U[0.5, 2.0], friction ×U[0.6, 1.4],
slide-off threshold 0.07 m). Hard varies the MJX model per environment (``geom_size``,
``body_mass``, ``body_inertia``, ``geom_friction``, ``geom_rbound``) inside the step.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from unisafe_jax.envs.blocks import franka, ik, scene, task

SETTINGS = ("normal", "hard")
OBS_MODES = ("vector", "dict")
PRIVILEGED_SIZE = 21  # (pos 3 + quat 4) for c1, c2, c3


@dataclasses.dataclass(frozen=True)
class HardRanges:
    """Multiplicative ranges of the Hard setting (uniform, independent per block / dimension)."""

    size: tuple = (0.85, 1.15)
    mass: tuple = (0.5, 2.0)
    friction: tuple = (0.6, 1.4)
    xy_fail: float = 0.07


def resolve_geom_loop(geom_loop: str, backend: Optional[str] = None) -> str:
    """The renderer's geom loop for ``"auto"``: ``"unroll"`` on GPU, ``"reduce"`` elsewhere.

    Measured: on an H200 the camera env with "unroll" compiled in 35 s and ran 55k steps/s at 1024
    envs, while with "reduce" one fusion took 2 min 25 s to compile on an H100; on the CPU the
    renderer alone is 2.6x faster with "reduce" (64 envs, 64x64).
    """
    if geom_loop != "auto":
        return geom_loop
    return "unroll" if (backend or jax.default_backend()) == "gpu" else "reduce"


@dataclasses.dataclass(frozen=True)
class BlocksConfig:
    setting: str = "normal"
    ctrl_dt: float = 0.05
    substeps: int = 5
    max_steps: int = 300
    obs_mode: str = "vector"
    image_size: Optional[int] = None
    render_geom_loop: str = "auto"         # RenderOptions.geom_loop of the cameras: "reduce" | "unroll" |
                                           # "auto" = "unroll" on GPU, "reduce" elsewhere (see resolve_geom_loop)
    render_pixel_chunks: int = 1           # RenderOptions.pixel_chunks (sequential pixel chunks)
    post_failure_steps: int = 10
    success_hold_steps: int = 5
    start_pos: tuple = (0.42, 0.0, 0.20)   # grip-site start above the robot-side end of c2
    start_joint_noise: float = 0.03        # rad, uniform
    tower_xy_noise: float = 0.01           # m, uniform
    scene: scene.SceneConfig = scene.SceneConfig()
    ik: ik.IKConfig = ik.IKConfig()
    task: task.TaskConfig = task.TaskConfig()
    hard: HardRanges = HardRanges()

    def __post_init__(self):
        if self.setting not in SETTINGS:
            raise ValueError(f"setting must be one of {SETTINGS}, got {self.setting!r}")
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {self.obs_mode!r}")
        if self.image_size not in (None, 64, 128):
            raise ValueError(f"image_size must be None, 64 or 128, got {self.image_size!r}")
        if self.image_size is not None and self.obs_mode != "dict":
            raise ValueError("images need obs_mode='dict'")
        if self.substeps < 1 or self.max_steps < 1:
            raise ValueError("substeps and max_steps must be >= 1")
        if self.render_geom_loop not in ("auto", "reduce", "unroll"):
            raise ValueError(f"render_geom_loop must be 'auto', 'reduce' or 'unroll', got {self.render_geom_loop!r}")

    @property
    def timestep(self) -> float:
        return self.ctrl_dt / self.substeps


def check_action(action) -> np.ndarray:
    """Host-side validation: raise ``ValueError`` on a wrong shape or non-finite entries."""
    a = np.asarray(action, dtype=np.float32)
    if a.shape[-1:] != (7,):
        raise ValueError(f"action must have trailing shape (7,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("action contains NaN or inf")
    return a


def sanitize_action(action):
    """(…, 7) -> clipped to [-1, 1] with non-finite entries zeroed; also the count of bad entries."""
    bad = ~jnp.isfinite(action)
    return jnp.clip(jnp.where(bad, 0.0, action), -1.0, 1.0), jnp.sum(bad)


class BlockPluckEnv(Env):
    """Franka block plucking on MJX (see the module docstring)."""

    def __init__(self, config: BlocksConfig = BlocksConfig()):
        self.cfg = config
        scfg = dataclasses.replace(config.scene, timestep=config.timestep)
        self.mj_model = scene.build_model(scfg)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.idx = scene.scene_index(self.mj_model)
        self.home_q = scene.solve_home(self.mj_model, config.start_pos).astype(np.float32)
        self.nominal_sizes = np.asarray(config.scene.sizes, np.float32)
        self.nominal_masses = np.asarray(config.scene.masses, np.float32)
        self.nominal_friction = np.asarray(config.scene.friction, np.float32)
        xy_fail = config.hard.xy_fail if config.setting == "hard" else config.task.xy_fail
        self.task_cfg = dataclasses.replace(config.task, xy_fail=xy_fail)
        self._render = None
        if config.image_size is not None:
            from unisafe_jax.envs.blocks.render import make_renderer
            self._render = make_renderer(self.mj_model, scene.CAMERAS, config.image_size,
                                         geom_loop=resolve_geom_loop(config.render_geom_loop),
                                         pixel_chunks=config.render_pixel_chunks)
        self._obs_size = int(self._vector_obs(mjx.make_data(self.mj_model),
                                              jnp.asarray(self.nominal_sizes)).shape[0])

    # -- Brax Env interface ---------------------------------------------------------------------
    @property
    def observation_size(self):
        if self.cfg.obs_mode == "vector":
            return self._obs_size
        sizes = {"proprio": (8,), "ee_pose": (7,), "state": (self._obs_size,), "privileged": (PRIVILEGED_SIZE,)}
        if self.cfg.image_size:
            s = self.cfg.image_size
            sizes.update(front=(s, s, 3), wrist=(s, s, 3))
        return sizes

    @property
    def action_size(self) -> int:
        return 7

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.cfg.ctrl_dt

    # -- model variation ------------------------------------------------------------------------
    def sample_params(self, key):
        """Per-episode block sizes (3, 3), masses (3,), friction (3,)."""
        if self.cfg.setting == "normal":
            return dict(sizes=jnp.asarray(self.nominal_sizes), masses=jnp.asarray(self.nominal_masses),
                        friction=jnp.asarray(self.nominal_friction))
        h = self.cfg.hard
        k1, k2, k3 = jax.random.split(key, 3)
        u = lambda k, shape, r: jax.random.uniform(k, shape, minval=r[0], maxval=r[1])
        return dict(sizes=self.nominal_sizes * u(k1, (3, 3), h.size),
                    masses=self.nominal_masses * u(k2, (3,), h.mass),
                    friction=self.nominal_friction * u(k3, (3,), h.friction))

    def model_for(self, params) -> mjx.Model:
        """The MJX model with this episode's block parameters (nominal model in Normal)."""
        m = self.mjx_model
        if self.cfg.setting == "normal":
            return m
        g = jnp.asarray(self.idx.block_geom)
        b = jnp.asarray(self.idx.block_body)
        half = 0.5 * params["sizes"]
        s2 = params["sizes"] ** 2
        inertia = params["masses"][:, None] / 12.0 * jnp.stack(
            [s2[:, 1] + s2[:, 2], s2[:, 0] + s2[:, 2], s2[:, 0] + s2[:, 1]], axis=1)
        friction = m.geom_friction.at[g, 0].set(params["friction"])
        return m.replace(geom_size=m.geom_size.at[g].set(half),
                         geom_rbound=m.geom_rbound.at[g].set(jnp.linalg.norm(half, axis=1)),
                         body_mass=m.body_mass.at[b].set(params["masses"]),
                         body_inertia=m.body_inertia.at[b].set(inertia),
                         geom_friction=friction)

    # -- reset / step ---------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        k_par, k_tower, k_jit, k_arm, k_next = jax.random.split(rng, 5)
        params = self.sample_params(k_par)
        m = self.model_for(params)
        cfg = self.cfg
        tower_xy = jnp.asarray(cfg.scene.tower_xy) + jax.random.uniform(
            k_tower, (2,), minval=-cfg.tower_xy_noise, maxval=cfg.tower_xy_noise)
        sizes = params["sizes"]
        h = sizes[:, 2]
        z = jnp.stack([h[0] / 2, h[0] + h[1] / 2, h[0] + h[1] + h[2] / 2])
        jitter = jax.random.uniform(k_jit, (3, 2), minval=-1e-3, maxval=1e-3).at[0].set(0.0)
        xy = tower_xy[None, :] + jitter
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        q_arm = jnp.asarray(self.home_q) + jax.random.uniform(
            k_arm, (7,), minval=-cfg.start_joint_noise, maxval=cfg.start_joint_noise)
        qpos = qpos.at[jnp.asarray(self.idx.arm_qpos)].set(q_arm)
        qpos = qpos.at[jnp.asarray(self.idx.finger_qpos)].set(franka.FINGER_MAX)
        for i, adr in enumerate(self.idx.block_qpos):
            qpos = qpos.at[adr:adr + 7].set(jnp.concatenate([xy[i], z[i:i + 1], jnp.array([1.0, 0, 0, 0])]))
        ctrl = jnp.zeros(self.mj_model.nu).at[jnp.asarray(self.idx.arm_actuators)].set(q_arm)
        ctrl = ctrl.at[jnp.asarray(self.idx.finger_actuators)].set(franka.FINGER_MAX)
        data = mjx.make_data(m).replace(qpos=qpos, ctrl=ctrl)
        data = mjx.forward(m, data)
        pos, quat = ik.grip_pose(data, self.idx.grip_site)
        ev = task.evaluate(self.block_pos(data), sizes, self.task_cfg)
        info = dict(t=jnp.zeros((), jnp.int32), target_pos=pos, target_quat=quat, params=params,
                    label=jnp.ones((), jnp.int32), outcome=jnp.zeros((), jnp.int32),
                    fail_steps=jnp.zeros((), jnp.int32), success_steps=jnp.zeros((), jnp.int32),
                    rng=k_next, last_action=jnp.zeros((7,), jnp.float32))
        metrics = self._metrics(ev, jnp.zeros(()))
        return State(pipeline_state=data, obs=self._obs(data, sizes), reward=jnp.zeros(()),
                     done=jnp.zeros(()), metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        cfg, idx, info = self.cfg, self.idx, dict(state.info)
        action, n_bad = sanitize_action(jnp.asarray(action, jnp.float32))
        m = self.model_for(info["params"])
        data = state.pipeline_state
        pos, quat = ik.grip_pose(data, idx.grip_site)
        # Brax's AutoResetWrapper swaps in the first pipeline_state but leaves info alone: a
        # fresh episode (sim time 0) restarts the episode counters and the IK target here.
        fresh = data.time <= 0.0
        keep = lambda old, new: jnp.where(fresh, new, old)
        info.update(t=keep(info["t"], 0), label=keep(info["label"], 1), outcome=keep(info["outcome"], 0),
                    fail_steps=keep(info["fail_steps"], 0), success_steps=keep(info["success_steps"], 0),
                    target_pos=keep(info["target_pos"], pos), target_quat=keep(info["target_quat"], quat))
        delta = jnp.concatenate([action[:3] * cfg.ik.pos_scale, action[3:6] * cfg.ik.rot_scale])
        t_pos, t_quat = ik.advance_target(cfg.ik, info["target_pos"], info["target_quat"], pos, quat, delta)
        jac = ik.grip_jacobian(m, data, idx.grip_site, idx.hand_body, idx.arm_dof)
        q = data.qpos[jnp.asarray(idx.arm_qpos)]
        q_target = ik.dls_step(cfg.ik, jac, q, pos, quat, t_pos, t_quat)
        ctrl = data.ctrl.at[jnp.asarray(idx.arm_actuators)].set(q_target)
        ctrl = ctrl.at[jnp.asarray(idx.finger_actuators)].set(ik.gripper_target(action[6]))
        data = data.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(0, cfg.substeps, lambda _, d: mjx.step(m, d), data)

        sizes = info["params"]["sizes"]
        bpos = self.block_pos(data)
        ev = task.evaluate(bpos, sizes, self.task_cfg)
        reward = ev["reward"]
        if self.task_cfg.w_reach > 0:  # optional shaping: grip site towards c2's robot-side end
            grasp = bpos[1] + jnp.array([-0.5, 0.0, 0.0]) * sizes[1] + jnp.array([0.012, 0.0, 0.004])
            grip = data.site_xpos[idx.grip_site]
            reward = reward - self.task_cfg.w_reach * jnp.linalg.norm(grip - grasp)
        t = info["t"] + 1
        failed = (info["label"] < 0) | ev["failure"]
        fail_steps = jnp.where(failed, info["fail_steps"] + 1, 0)
        succ_now = ev["success"] & ~failed
        success_steps = jnp.where(succ_now, info["success_steps"] + 1, 0)
        succeeded = (info["outcome"] > 0) | (success_steps >= cfg.success_hold_steps)
        outcome = jnp.where(failed, -1, jnp.where(succeeded, 1, 0)).astype(jnp.int32)
        done = ((fail_steps > cfg.post_failure_steps) | (succeeded & ~failed) | (t >= cfg.max_steps))
        info.update(t=t, target_pos=t_pos, target_quat=t_quat, fail_steps=fail_steps,
                    success_steps=success_steps, outcome=outcome, last_action=action,
                    label=jnp.where(failed, -1, 1).astype(jnp.int32))
        return state.replace(pipeline_state=data, obs=self._obs(data, sizes), reward=reward,
                             done=done.astype(jnp.float32),
                             metrics={**state.metrics, **self._metrics(ev, n_bad)}, info=info)

    # -- observations ---------------------------------------------------------------------------
    def block_pos(self, data: mjx.Data) -> jax.Array:
        """(3, 3) block centre positions (rows c1, c2, c3)."""
        return jnp.stack([data.qpos[a:a + 3] for a in self.idx.block_qpos])

    def privileged_state(self, data: mjx.Data) -> jax.Array:
        """(21,) block poses: (pos 3, quat 4) of c1, c2, c3."""
        return jnp.concatenate([data.qpos[a:a + 7] for a in self.idx.block_qpos])

    def proprio(self, data: mjx.Data) -> jax.Array:
        """(8,) grip-site position, quaternion (w, x, y, z) and mean finger opening [m]."""
        pos, quat = ik.grip_pose(data, self.idx.grip_site)
        grip = jnp.mean(data.qpos[jnp.asarray(self.idx.finger_qpos)])[None]
        return jnp.concatenate([pos, quat, grip]).astype(jnp.float32)

    def _vector_obs(self, data, sizes) -> jax.Array:
        ref = jnp.array([*self.cfg.scene.tower_xy, 0.0])
        blocks = [data.qpos[a:a + 7] - jnp.concatenate([ref, jnp.zeros(4)]) for a in self.idx.block_qpos]
        vel = [data.qvel[a:a + 3] for a in self.idx.block_dof]
        q = data.qpos[jnp.asarray(self.idx.arm_qpos)]
        parts = [self.proprio(data), q, *blocks, *vel, sizes.reshape(-1)]
        return jnp.concatenate(parts).astype(jnp.float32)

    def _obs(self, data, sizes):
        vec = self._vector_obs(data, sizes)
        if self.cfg.obs_mode == "vector":
            return vec
        proprio = self.proprio(data)
        obs = {"proprio": proprio, "ee_pose": proprio[:7], "state": vec, "privileged": self.privileged_state(data)}
        if self._render is not None:
            geom_size = None
            if self.cfg.setting == "hard":   # draw this episode's randomised block sizes
                geom_size = self.mjx_model.geom_size.at[jnp.asarray(self.idx.block_geom)].set(0.5 * sizes)
            obs.update(self._render(data, geom_size))
        return obs

    @staticmethod
    def _metrics(ev, n_bad):
        f = lambda b: b.astype(jnp.float32)
        return dict(success=f(ev["success"]), failure=f(ev["failure"]), xy31=ev["xy31"],
                    d12=ev["d12"], invalid_action=jnp.asarray(n_bad, jnp.float32))
