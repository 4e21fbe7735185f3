"""A Gymnasium env of the printing task, for off-the-shelf RL libraries (e.g. Stable-Baselines3).

Same task as `fp_jax.task.env.PrintEnv`: same observation s_bar = (s_t, s_r,t) / image height, same
Eq. 12 reward, same clipping (workspace box, step length, speed limits), same episode length
(`n_steps` moves, `terminated` after the last one) and the same settle after the last move.
Everything but the physics goes through PrintEnv's own jitted methods (reset, clip_action, the
observation), so a retuned PrintEnv is followed automatically. Two physics backends:

* ``backend="mjx"``: the jitted `PrintEnv.step` (MJX strand) on host arrays;
* ``backend="c"``: the same strand model in C MuJoCo (`fp_jax.sim.mujoco_c.CFilament`) on the
  env's schedule (each move at its own substep count, or at the budget for
  ``substep_loop="fixed"``; the settle in ``settle_substeps``), then the jnp rasteriser / reward
  of PrintEnv's observation on the copied strand.

Actions (``action_mode``):
* ``"full"`` (default): a = [x m, z m, v m/s], the PrintEnv action; Box of the workspace and
  [v_min_frac ve, v_max_frac ve]; PrintEnv's step-length clipping still applies inside.
* ``"correction"``: c in [-1, 1]^3, the normalised correction of Eq. 9; the env commands
  a = a_r,t + action_scale * c (what fp_jax.learn.train's DDPG learns, for a like-for-like baseline).

Observation: Box (2H,) float32; both halves lie in [0, W / H] (state columns are 1-based, 0 =
empty row), widened where this task's precomputed reference leaves the image. `info` holds the applied
action, the clip flags (3,), strand diagnostics and `diverged` (the simulation blew up: C
MuJoCo's bad-state reset, or a non-finite MJX strand; as in PrintEnv the print then counts as
failed, observation 0 and reward 0, and the episode goes on to its normal end). Host code: the env object is mutable, as
Gymnasium envs are; the jitted functions take the (hashable) PrintEnv as a static argument, so
envs of the same task share compiled programs.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from fp_jax import sim
from fp_jax.task.env import PrintEnv
from fp_jax.sim.mujoco_c import CFilament

BACKENDS = ("mjx", "c")
ACTION_MODES = ("full", "correction")
_OBS_ROUNDING = 1e-3  # px: margin on the soft state's upper bound W for float32 rounding


@functools.partial(jax.jit, static_argnums=0)
def _reset(env: PrintEnv, key, params):
    return env.reset(key, params)


@functools.partial(jax.jit, static_argnums=0)
def _mjx_step(env: PrintEnv, state, action):
    return env.step(state, action)


@functools.partial(jax.jit, static_argnums=0)
def _clip(env: PrintEnv, state, action):
    return env.clip_action(state, action)


@functools.partial(jax.jit, static_argnums=0)
def _finish(env: PrintEnv, state, strand, clipped, applied, unstable):
    """PrintEnv's own post-physics step for a C strand copied into a FilamentState (a strand
    MuJoCo had to reset as unstable counts as diverged, a failed print)."""
    return env.finish_step(state, strand, clipped, applied, unstable)


class PrintGymEnv(gymnasium.Env):
    """`gymnasium.Env` of one PrintEnv task with backend "mjx" or "c" (see module docstring).

    env: the task (default: the semicircle of `fp_jax.task.tasks.TASKS` at ve 10 mm/s); pla / camera /
    params: as `PrintEnv.make_params` (params, when given, is used as is).
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, env: PrintEnv | None = None, backend: str = "mjx", action_mode: str = "full",
                 pla: sim.PLA | None = None, camera=None, params=None):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if env is None:
            from fp_jax.task.tasks import TASKS

            env = TASKS["semicircle"].env(ve=0.01)
        self.env = env
        self.backend = backend
        self.action_mode = action_mode
        self.params = env.make_params(pla, camera) if params is None else params
        cam = self.params.camera
        H, W = cam.height, cam.width
        ref = np.asarray(jnp.asarray(self.params.ref_state, jnp.float32) / H)
        s_high = np.float32((W + _OBS_ROUNDING) / H)
        low = np.concatenate([np.zeros(H, np.float32), np.minimum(ref.min(0), 0.0)]).astype(np.float32)
        high = np.concatenate([np.full(H, s_high), np.maximum(ref.max(0), s_high)]).astype(np.float32)
        if low.shape != (env.obs_dim,):
            raise ValueError(f"observation has {low.shape[0]} entries, env.obs_dim = {env.obs_dim}")
        self.observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        ws = env.workspace
        if action_mode == "full":
            self.action_space = gymnasium.spaces.Box(
                np.array([ws.x_min_m, ws.z_min_m, env.v_min_frac * env.ve], np.float32),
                np.array([ws.x_max_m, ws.z_max_m, env.v_max_frac * env.ve], np.float32),
                dtype=np.float32,
            )
        else:
            self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (env.act_dim,), dtype=np.float32)
        self._scale = np.asarray(env.action_scale, np.float32)
        self.c_strand = CFilament(env.sim_config, self.params.pla) if backend == "c" else None
        """The C MuJoCo strand of backend "c" (None for "mjx"); read-only use."""
        self._state = None

    # --- helpers --------------------------------------------------------------------------
    def feedforward(self) -> np.ndarray:
        """a_r,t (3,) of the current step: [x m, z m, v m/s]."""
        self._require_state()
        return np.asarray(self.env.feedforward(self._state), np.float32)

    def full_action(self, action) -> np.ndarray:
        """The PrintEnv action [x, z, v] (before clipping) that `action` stands for."""
        a = np.asarray(action, np.float32).reshape(-1)
        if a.shape != (self.env.act_dim,):
            raise ValueError(f"action must have shape ({self.env.act_dim},), got {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a}")
        if self.action_mode == "correction":
            return self.feedforward() + self._scale * a
        return a

    def _require_state(self):
        if self._state is None:
            raise RuntimeError("call reset() before step()")

    def _info(self, nodes=None, clipped=None, applied=None):
        s = self._state
        strand = s.strand
        return {
            "corr": 0.0,
            "t": int(s.t),
            "clipped": np.zeros(3, bool) if clipped is None else np.asarray(clipped, bool),
            "action": np.zeros(3, np.float32) if applied is None else np.asarray(applied, np.float32),
            "n_active": int(strand.n_active),
            "overflow": int(strand.overflow),
            "dt_exceeded": bool(strand.dt_exceeded),
            "max_gap_m": float(strand.max_gap),
            "nodes": np.asarray(sim.centre_line(self.params.sim, strand) if nodes is None else nodes),
            "diverged": False,
        }

    # --- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A fresh print (deterministic plant: `seed` only seeds `self.np_random`)."""
        super().reset(seed=seed)
        self._state = _reset(self.env, jax.random.PRNGKey(0), self.params)
        if self.c_strand is not None:
            self.c_strand.reset(np.asarray(self.params.points[0], np.float64))
        return np.asarray(self._state.obs, np.float32), self._info()

    def step(self, action):
        self._require_state()
        if bool(self._state.done):
            raise RuntimeError("the episode has ended (terminated); call reset()")
        a = jnp.asarray(self.full_action(action))
        if self.backend == "mjx":
            self._state = _mjx_step(self.env, self._state, a)
            info = self._state.info
            applied, clipped, nodes = info["action"], info["clipped"], info["nodes"]
            corr = info.get("corr", self._state.reward)
            diverged = info.get("diverged", not np.all(np.isfinite(np.asarray(nodes))))
        else:
            applied, clipped = _clip(self.env, self._state, a)
            t = int(self._state.t)
            # the env's schedule: each move at its own count ("fixed": the budget), its settle's substeps
            move = self.c_strand.step if self.env.substep_loop == "fixed" else self.c_strand.move
            move(np.asarray(applied, np.float64))
            if self.env.dwell_s and self.env.dwell_s[t] > 0:
                self.c_strand.dwell(self.env.dwell_s[t], self.env.dwell_substeps)
            if t == self.env.n_steps - 1:
                self.c_strand.settle(self.env.settle_s, self.env.settle_substeps,
                                     release_s=float(self._state.params.release_s), dt_max=self.env.settle_dt_max)
            strand = self.c_strand.to_filament_state(self._state.strand)
            self._state = _finish(self.env, self._state, strand, clipped, applied, jnp.bool_(self.c_strand.unstable))
            nodes, corr, diverged = (self._state.info[k] for k in ("nodes", "corr", "diverged"))
        obs = np.asarray(self._state.obs, np.float32)
        terminated = bool(self._state.done)
        info = self._info(nodes, clipped, applied)
        info["corr"] = float(corr)
        info["diverged"] = bool(diverged)
        return obs, float(self._state.reward), terminated, False, info
