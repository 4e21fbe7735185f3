"""The printing task as a functional env (mujoco_playground style): `reset(key, params)` and
`step(state, action)` over a `State` pytree, for fp_jax.learn.train.make_train.

One episode prints the desired curve in `n_steps` moves. Action a_t = [x, z, v] (m, m, m/s):
the nozzle moves straight to (x, z) at speed v while extruding at ve (Sec. IV-A). Actions are
clipped to the workspace, to a maximum step length and to [v_min, v_max]; `info["clipped"]`
says which components were clipped. A move may be followed by a dwell (`dwell_s`: the nozzle
stays, holding the tip, not extruding). After the last move the extruder stops, the nozzle holds
the tip for `release_s` seconds (0: it lets go at once), lets go, and the strand cools for
`settle_s` seconds in all before the last image is taken, so the final reward sees the set shape
(this is where a fast print's sag shows).

Observation and reward come from `fp_jax.task.rollout` (shared with the hardware loop): the
augmented state s_bar = (s_t, s_r,t) / image size (Sec. III), with s_t the soft state vector of
the rendered strand (1-based column per row, 0 = empty; `fp_jax.perception.raster`) and s_r,t
the state reference of the desired curve for z in [z_1, z_t]; the reward is Eq. 12 of the
state's centring curve against the reference image H_t (`fp_jax.task.reward`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fp_jax import sim
from fp_jax.perception.camera import Camera, default_camera
from fp_jax.task import curves, reference, rollout
from fp_jax.task.workspace import Workspace


TEAR_FRACTION = 0.25
"""A gap between neighbouring segment ends above this fraction of a segment length is a torn
strand. The segments are tied by (soft) connect constraints: feedforward prints keep the gaps
below ~20 um (1 % of a 2 mm segment); a pull that tears the strand opens them by millimetres."""


@struct.dataclass
class EnvParams:
    """Everything numeric an episode needs (pytree): plant, camera, references, feedforward."""

    pla: sim.PLA
    sim: sim.Filament
    camera: Camera
    points: jax.Array  # (n+1, 2) m, sampled curve P
    feedforward: jax.Array  # (n, 3) a_r,t (Eq. 10)
    ref_state: jax.Array  # (n+1, H) s_r,t for z up to z_1 .. z_{n+1}
    ref_image: jax.Array  # (n+1, H, W) H_t
    final_weight: jax.Array  # () weight of the last, settled step's reward (see PrintEnv)
    release_s: jax.Array  # () s the nozzle holds the tip after the last move (PrintEnv.release_s)


@struct.dataclass
class State:
    params: EnvParams
    strand: sim.FilamentState
    t: jax.Array  # int32, moves done
    obs: jax.Array  # (2H,)
    reward: jax.Array
    done: jax.Array
    info: dict


@dataclasses.dataclass(frozen=True)
class PrintEnv:
    """Static description of a printing task (hashable; numbers live in EnvParams).

    correction_m: largest correction of the target point (m) the policy can add per axis.
    final_weight: the training reward of the last step (taken after the strand has cooled for
      settle_s) is final_weight x Eq. 12. Sag shows almost only there: while printing, the
      nozzle holds the hot tip and the strand keeps its shape; once released, the still-soft
      last part droops. Weighting the set shape by ~n_steps makes it count as much as the nine
      in-print images together (the paper's goal is the cooled strand on the curve).
      `info["corr"]` always holds the unweighted Eq. 12 value (the paper's Figs. 7/8 metric).
    speed_correction: largest speed correction as a fraction of ve.
    v_min_frac / v_max_frac: speed limits as fractions of ve (also sets substeps: every move,
    however long, is split into substeps no longer than the simulator's dt_max).
    release_s: how long (s) the nozzle holds the tip after the last move before it lets go, 0 to
      settle_s (the default for `make_params`; EnvParams.release_s is traced, so plants may vary it).
    dwell_s: () or n_steps seconds: after move t the nozzle stays dwell_s[t] s, holding the tip,
      not extruding (0: no dwell).
    """

    curve: curves.Curve
    n_steps: int = 10
    ve: float = 0.01
    segment_length: float = 2.0e-3
    correction_m: float = 0.003
    speed_correction: float = 0.25
    v_min_frac: float = 0.75
    v_max_frac: float = 1.5
    settle_s: float = 6.0
    final_weight: float = 10.0
    workspace: Workspace = Workspace()
    # s, the moves' substep bound: halving it from 5 ms moves the settled feedforward prints by
    # < 1 % of their extent, and the neighbour gaps stay those of 1.25 ms; at 7.5 ms the
    # semicircle's gaps double (benchmarks/README.md, "The moves at a longer substep")
    dt_max: float = 5e-3
    slack: float = 1.4  # pre-allocated strand length / curve length
    # largest change (m per axis) of the correction from one move to the next that a move follows
    # in full; None: 2 correction_m (a full flip). The longest move, and so the substeps of every
    # move, is sized for it; a smaller value shortens them, and a larger change is clipped to it.
    max_correction_step_m: float | None = None
    release_s: float = 0.0
    dwell_s: tuple[float, ...] = ()
    # how a move's substeps run (static): "while" (each move its own count, with its dwell and
    # the settle in one loop, `sim.run_parts`; forward only), "scan" (the same counts, reverse-differentiable), "fixed" (every move the budget
    # `sim_config.substeps`)
    substep_loop: str = "while"
    # s, the settle's substep bound: the released strand only droops and cools, and its settled
    # shape moves by 0.05 % of the strand's extent from 1.25 ms to 5 ms (benchmarks/README.md, "Physics cost")
    settle_dt_max: float = 5e-3

    def __post_init__(self):
        self._check_release()
        if self.substep_loop not in ("while", "scan", "fixed"):
            raise ValueError(f"PrintEnv.substep_loop must be 'while', 'scan' or 'fixed', got {self.substep_loop!r}")
        if self.max_correction_step_m is not None and not (
                isinstance(self.max_correction_step_m, (int, float)) and math.isfinite(self.max_correction_step_m)
                and self.max_correction_step_m > 0):
            raise ValueError(f"PrintEnv.max_correction_step_m must be None or a finite number > 0, got "
                             f"{self.max_correction_step_m!r}")
        for name in ("ve", "segment_length", "correction_m", "speed_correction", "v_min_frac", "v_max_frac",
                     "dt_max", "slack", "settle_s", "final_weight", "settle_dt_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) \
                    or v < 0 or (v == 0 and name not in ("settle_s", "final_weight", "speed_correction")):
                raise ValueError(f"PrintEnv.{name} must be a finite number > 0 (>= 0 for settle_s, final_weight, "
                                 f"speed_correction), got {v!r}")
        if self.slack < 1:
            raise ValueError(f"PrintEnv.slack must be >= 1 (strand length / curve length), got {self.slack}")
        if not (isinstance(self.n_steps, int) and self.n_steps >= 2):
            raise ValueError(f"n_steps must be >= 2, got {self.n_steps}")
        if not (0 < self.v_min_frac <= 1 <= self.v_max_frac):
            raise ValueError("need 0 < v_min_frac <= 1 <= v_max_frac")
        if not self.workspace.v_min_m_s <= self.v_min_frac * self.ve:
            raise ValueError(
                f"ve * v_min_frac = {self.v_min_frac * self.ve} m/s is below the workspace's v_min {self.workspace.v_min_m_s}"
            )
        if self.v_max_frac * self.ve > self.workspace.v_max_m_s:
            raise ValueError(
                f"ve * v_max_frac = {self.v_max_frac * self.ve} m/s exceeds the workspace's v_max {self.workspace.v_max_m_s}"
            )

    def _check_release(self):
        r = self.release_s
        if isinstance(r, bool) or not isinstance(r, (int, float, np.floating, np.integer)) or not math.isfinite(r) \
                or not 0 <= r <= self.settle_s:
            raise ValueError(f"PrintEnv.release_s must be a number in [0, settle_s = {self.settle_s}] s, got {r!r}")
        d = self.dwell_s
        if not isinstance(d, tuple) or (d and len(d) != self.n_steps) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0 for x in d):
            raise ValueError(f"PrintEnv.dwell_s must be () or a tuple of n_steps = {self.n_steps} finite seconds >= 0, "
                             f"got {d!r}")

    @property
    def dwell_substeps(self) -> int:
        """Substeps of every dwell (the longest one in substeps of at most dt_max; 0: no dwells)."""
        return int(math.ceil(max(self.dwell_s, default=0.0) / self.dt_max))

    # --- static sizes -------------------------------------------------------------------
    @property
    def step_length_max(self) -> float:
        with jax.ensure_compile_time_eval():
            p = np.asarray(curves.sample(self.curve, self.n_steps))
        step = 2 * self.correction_m if self.max_correction_step_m is None else self.max_correction_step_m
        return float(np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) + math.sqrt(2) * step)

    @property
    def sim_config(self) -> sim.SimConfig:
        n_seg = int(math.ceil(self.slack * curves.arc_length(self.curve) / self.segment_length)) + 2
        duration = self.step_length_max / (self.v_min_frac * self.ve)
        return sim.SimConfig(
            n_segments=n_seg,
            segment_length=self.segment_length,
            substeps=int(math.ceil(duration / self.dt_max)),
            dt_max=self.dt_max,
        )

    @property
    def obs_dim(self) -> int:
        return 2 * 200

    @property
    def act_dim(self) -> int:
        return 3

    @property
    def episode_length(self) -> int:
        return self.n_steps

    @property
    def action_scale(self) -> jax.Array:
        return jnp.array([self.correction_m, self.correction_m, self.speed_correction * self.ve], jnp.float32)

    # --- parameters ----------------------------------------------------------------------
    def make_params(self, pla: sim.PLA | None = None, camera: Camera | None = None,
                    release_s: float | None = None) -> EnvParams:
        """Host-side: build the simulator and precompute references (once per task); `release_s`
        (s, in [0, settle_s]) defaults to the env's."""
        release_s = self.release_s if release_s is None else release_s
        if not 0 <= float(release_s) <= self.settle_s:
            raise ValueError(f"release_s must be in [0, settle_s = {self.settle_s}] s, got {release_s}")
        pla = sim.PLA(extrusion_speed=self.ve) if pla is None else pla
        if abs(float(pla.extrusion_speed) - self.ve) > 1e-12:
            raise ValueError(f"pla.extrusion_speed {pla.extrusion_speed} != env ve {self.ve}")
        camera = default_camera() if camera is None else camera
        P = curves.sample(self.curve, self.n_steps)
        poly = curves.dense_polyline(self.curve)
        s_ref, h_ref = jax.jit(reference.episode_references, static_argnums=())(poly, P[:, 1], camera)
        return EnvParams(
            pla=pla,
            sim=sim.build(self.sim_config, pla),
            camera=camera,
            points=P,
            feedforward=curves.feedforward_actions(P, self.ve),
            ref_state=s_ref,
            ref_image=h_ref,
            final_weight=jnp.float32(self.final_weight),
            release_s=jnp.float32(release_s),
        )

    # --- dynamics ------------------------------------------------------------------------
    def reset(self, key: jax.Array, params: EnvParams) -> State:
        del key  # the plant is deterministic; exploration noise lives in the learner
        strand = sim.init(params.sim, params.pla, params.points[0])
        obs, r0, nodes, s = rollout.strand_observe(params, strand, 0)
        return State(
            params=params,
            strand=strand,
            t=jnp.int32(0),
            obs=obs,
            reward=jnp.float32(0.0),
            done=jnp.bool_(False),
            info=self._info(strand, nodes, s, jnp.zeros(3, bool), corr=r0, diverged=jnp.bool_(False)),
        )

    def feedforward(self, state: State) -> jax.Array:
        return rollout.feedforward_action(self, state.params, state.t)

    def clip_action(self, state: State, action):
        """`fp_jax.task.rollout.clip_action` from the state's nozzle position and move."""
        return rollout.clip_action(self, state.params, state.strand.nozzle, state.t, action)

    def step(self, state: State, action) -> State:
        params = state.params
        a, clipped = self.clip_action(state, action)
        last = state.t == self.n_steps - 1
        if self.substep_loop == "while":
            strand = self._physics_while(params, state.strand, a, state.t, last)
        else:
            strand = self._move(params, state.strand, a)
            for sched, count, _ in self.move_parts(params, state.strand.nozzle, a, state.t)[1:]:  # the dwell
                strand = jax.lax.cond(count > 0, lambda s: sim.run_schedule(params.sim, params.pla, s, sched)[0],
                                      lambda s: s, strand)
            strand = self._settle(params, strand, last)
        return self.finish_step(state, strand, clipped, a)

    def _physics_while(self, params: EnvParams, strand, a, t, last):
        """The move at its own substep count, its dwell (if any) and, after the last move, the
        settle, as one `sim.run_parts` loop: one compiled substep for all three, and a batch of
        envs pays for each part only where some env runs it (a `lax.cond` under `vmap` runs both
        branches at every move)."""
        parts = self.move_parts(params, strand.nozzle, a, t)
        parts.append(self.settle_part(params, parts[0][0].points[-1], last))
        return sim.run_parts(params.sim, params.pla, strand, parts)

    def move_parts(self, params: EnvParams, nozzle, a, t) -> list:
        """The substep parts of move t from `nozzle` (m) to the clipped command `a`, as
        `sim.run_parts` takes them: [(schedule, substeps that run, dt_max s or None)]. The move
        runs at its own substep count (at the full budget when substep_loop is "fixed"; rows past
        the count sit at the target, so schedule.points[-1] is where the move leaves the nozzle),
        then its dwell where dwell_s[t] > 0. Shared by `step` and the replay of a whole print
        (`fp_jax.report.video`)."""
        if self.substep_loop == "fixed":
            move, k = sim.move_schedule(params.sim, nozzle, a), params.sim.cfg.substeps
        else:
            move, k = sim.own_move_schedule(params.sim, nozzle, a)
        parts = [(move, k, None)]
        if self.dwell_substeps:
            wait = jnp.asarray(self.dwell_s, jnp.float32)[t]
            parts.append((sim.dwell_schedule(params.sim, move.points[-1], wait, self.dwell_substeps),
                          jnp.where(wait > 0, self.dwell_substeps, 0), None))
        return parts

    def settle_part(self, params: EnvParams, end, run=True) -> tuple:
        """The settle after the last move with the nozzle at `end` (m): (schedule, substeps that
        run: `settle_substeps` where `run`, else 0, settle_dt_max s)."""
        return (sim.settle_schedule(params.sim, end, self.settle_s, self.settle_substeps, release_s=params.release_s),
                jnp.where(run, self.settle_substeps, 0), self.settle_dt_max)

    def _move(self, params: EnvParams, strand, a):
        """One move ("scan" and "fixed"): at its own substep count (`sim.move`), or at the budget."""
        if self.substep_loop == "fixed":
            return sim.step(params.sim, params.pla, strand, a)
        return sim.move(params.sim, params.pla, strand, a, self.substep_loop)

    @property
    def settle_substeps(self) -> int:
        """Substeps of the settle: ceil(settle_s / settle_dt_max), at least 1."""
        return max(1, math.ceil(self.settle_s / self.settle_dt_max - 1e-9))

    def _settle(self, params: EnvParams, strand, last):
        """The settle after the last move ("scan" and "fixed"), in `settle_substeps`, under a
        `lax.cond` (reverse-differentiable; under `vmap` it runs at every move)."""
        sched = self.settle_part(params, strand.nozzle)[0]
        return jax.lax.cond(last, lambda s: sim.run_schedule(params.sim, params.pla, s, sched,
                                                             dt_max=self.settle_dt_max)[0], lambda s: s, strand)

    def finish_step(self, state: State, strand, clipped, action, unstable=False) -> State:
        """The part of `step` after the physics: observe the new strand (settled if this was
        the last move), reward it, flag divergence. Public so that another physics backend (the
        C MuJoCo strand of fp_jax.task.gym) scores its strand exactly as this env does.

        A strand state that is not finite (the simulation diverged), a torn strand (a gap between
        neighbouring segments above `TEAR_FRACTION` of a segment length), or one a backend
        reports `unstable`, must not leak into the learner: the print counts as failed (reward
        0, observation 0) and info["diverged"] says so."""
        params = state.params
        t = state.t + 1
        last = t == self.n_steps
        obs, r, nodes, s = rollout.strand_observe(params, strand, t)
        torn = ~(strand.max_gap <= TEAR_FRACTION * self.segment_length)  # NaN gap: torn too
        ok = jnp.all(jnp.isfinite(nodes)) & jnp.all(jnp.isfinite(obs)) & jnp.isfinite(r) & ~jnp.asarray(unstable) \
            & ~torn
        obs = jnp.where(ok, obs, 0.0)
        r = jnp.where(ok, r, 0.0)
        info = self._info(strand, nodes, s, clipped, action, corr=r, diverged=~ok)
        return state.replace(strand=strand, t=t, obs=obs, reward=rollout.step_reward(params, r, last), done=last,
                             info=info)

    @staticmethod
    def _info(strand, nodes, s, clipped, action=None, corr=None, diverged=None):
        return {
            "corr": jnp.float32(0.0) if corr is None else corr,
            "diverged": jnp.bool_(False) if diverged is None else diverged,
            "clipped": clipped,
            "action": jnp.zeros(3) if action is None else action,
            "nodes": nodes,
            "radius": strand.radius,
            "mask": strand.active,
            "state": s,
            "overflow": strand.overflow,
            "dt_exceeded": strand.dt_exceeded,
            "max_gap": strand.max_gap,
        }

