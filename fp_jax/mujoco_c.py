"""The strand model of `fp_jax.filament` stepped with C MuJoCo (`mujoco.mj_step`): the single-env
physics reference.

Same MJCF (`filament.mj_model`), same parameters (`PLA`, `SimConfig`) and the same per-substep
custom physics as `filament._substep`, ported to numpy on `mjData` / `mjModel`:
extrusion (mass leaves the nozzle at ve; a segment of length l is emitted per l of nozzle travel,
cross-section = extruded volume / l), exact Newton cooling (tau = rho c r / (2 h)), the Maxwell
rest-angle flow with setting on stiffening, bend stiffness K = E(T) I / l and damper K tau_num on
the tendons, the numerical hinge armature dt^2 K, the bed pin / neighbour / nozzle-hold `connect`
constraints, and weight m g through `xfrc_applied`. Then one `mj_step`.

Differences to MJX are numerical only: float64 here vs float32 in MJX, and MuJoCo's C Newton
solver / line search vs MJX's (1 iteration, 4 line-search iterations in both). The test
`tests/test_mujoco_c.py` measures the gap on a short print.

`CFilament` is host code and mutable (C MuJoCo's mjData is), like `render.SyntheticCamera`; it is
not a JAX pytree. `to_filament_state` copies it into a `filament.FilamentState` so the jnp
rasteriser and reward (and `PrintEnv`'s observation) can be applied to a C-simulated strand.
Units: SI (metres, seconds, kilograms), temperatures in deg C.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import mujoco
import numpy as np

from fp_jax import filament
from fp_jax.filament import PLA, SimConfig


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def modulus(pla: PLA, temp_c: np.ndarray) -> np.ndarray:
    """E(T) in Pa (numpy port of PLA.modulus)."""
    s = _sigmoid((float(pla.glass_transition) - temp_c) / float(pla.glass_width))
    return float(pla.modulus_rubber) + (float(pla.modulus_glass) - float(pla.modulus_rubber)) * s


def viscosity(pla: PLA, temp_c: np.ndarray) -> np.ndarray:
    """eta(T) in Pa s (numpy port of PLA.viscosity, WLF)."""
    tg, c1, c2 = float(pla.glass_transition), float(pla.wlf_c1), float(pla.wlf_c2)
    dt = np.maximum(temp_c - tg, 0.0)
    dt_ex = float(pla.t_extrude) - tg
    log10 = -c1 * dt / (c2 + dt) + c1 * dt_ex / (c2 + dt_ex)
    return float(pla.viscosity_extrude) * 10.0**log10


def cooling_time(pla: PLA, radius: np.ndarray) -> np.ndarray:
    """Newton cooling time constant rho c r / (2 h) in seconds."""
    return float(pla.density) * float(pla.heat_capacity) * radius / (2.0 * float(pla.h_conv))


def _safe_norm(v):
    return math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + 1e-30)


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _check_pla(pla: PLA):
    for name in ("density", "extrusion_speed", "nozzle_radius", "h_conv", "heat_capacity"):
        v = np.asarray(getattr(pla, name))
        if v.shape != ():
            raise ValueError(f"CFilament needs scalar PLA parameters, got PLA.{name} of shape {v.shape}")
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"PLA.{name} must be finite and > 0, got {float(v)}")


class CFilament:
    """One strand simulated with C MuJoCo. Mutable host object: `reset`, `step`, `settle`.

    Attributes mirror `filament.FilamentState` (numpy, float64): `qpos` (N, 3) per segment
    (x m, z m, angle rad), `active`, `temperature` (deg C), `radius` (m), `mass` (kg),
    `birth_time` (s), `rest_angle` (rad), `stiffness` (N m / rad), `nozzle`, `start`,
    `hold_point` (2,) m, `n_active`, `path_since_emit` (m), `mass_pending`, `extruded_mass` (kg),
    `time` (s), `holding`, `overflow`, `max_gap` (m), `dt_exceeded`. `substeps_done` counts
    mj_step calls since construction (for benchmarks).
    """

    def __init__(self, cfg: SimConfig = SimConfig(), pla: PLA = PLA(), start_xz=(0.0, 0.0)):
        _check_pla(pla)
        self.cfg = cfg
        self.pla = pla
        self.model = filament.mj_model(cfg, pla)
        self.data = mujoco.MjData(self.model)
        self._eq_data0 = self.model.eq_data.copy()
        self._armature0 = self.model.dof_armature.copy()
        self.substeps_done = 0
        self.reset(start_xz)

    # --- state ----------------------------------------------------------------------------
    def reset(self, start_xz) -> None:
        """A fresh print: nozzle at `start_xz` (m) on the bed, nothing extruded yet."""
        start = np.asarray(start_xz, np.float64).reshape(-1)
        if start.shape != (2,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_xz must be 2 finite numbers (x, z) in metres, got {start_xz!r}")
        n, pla = self.cfg.n_segments, self.pla
        mujoco.mj_resetData(self.model, self.data)
        q = np.zeros((n, 3))
        q[:, 0] = np.arange(n) * 0.01
        q[:, 1] = filament.PARK_Z
        self.data.qpos[:] = q.reshape(-1)
        self.data.eq_active[:] = 0
        self.active = np.zeros(n, bool)
        self.temperature = np.full(n, float(pla.t_extrude))
        self.radius = np.full(n, float(pla.nozzle_radius))
        self.mass = np.zeros(n)
        self.birth_time = np.zeros(n)
        self.rest_angle = np.zeros(n)
        self.stiffness = np.zeros(n)
        self.nozzle = start.copy()
        self.start = start.copy()
        self.n_active = 0
        self.path_since_emit = 0.0
        self.mass_pending = 0.0
        self.extruded_mass = 0.0
        self.time = 0.0
        self.holding = True
        self.hold_point = start.copy()
        self.overflow = 0
        self.max_gap = 0.0
        self.dt_exceeded = False

    @property
    def qpos(self) -> np.ndarray:
        """(N, 3) segment poses: centre x, z (m) and angle (rad, from +x towards +z)."""
        return self.data.qpos.reshape(-1, 3)

    def segment_ends(self):
        """(N, 2) start points and (N, 2) end points of every segment (world, m)."""
        q = self.qpos
        d = np.stack([np.cos(q[:, 2]), np.sin(q[:, 2])], -1) * (self.cfg.segment_length / 2)
        return q[:, :2] - d, q[:, :2] + d

    def centre_line(self) -> np.ndarray:
        """(N+1, 2) nodes in metres as `filament.centre_line` (inactive nodes repeat the last)."""
        _, e = self.segment_ends()
        nodes = np.concatenate([self.start[None], e], 0)
        idx = np.minimum(np.arange(self.cfg.n_segments + 1), self.n_active)
        return nodes[idx]

    def to_filament_state(self, like: filament.FilamentState) -> filament.FilamentState:
        """This strand as a `FilamentState` (float32), built on `like` (e.g. `filament.init`'s
        output for the same SimConfig), for the jnp rasteriser/reward and `filament.centre_line`."""
        n = self.cfg.n_segments
        if like.active.shape != (n,):
            raise ValueError(f"`like` has {like.active.shape[0]} segments, this strand has {n}")
        f32 = jnp.float32
        return like.replace(
            data=like.data.replace(qpos=jnp.asarray(self.data.qpos, f32), qvel=jnp.asarray(self.data.qvel, f32)),
            active=jnp.asarray(self.active),
            temperature=jnp.asarray(self.temperature, f32),
            radius=jnp.asarray(self.radius, f32),
            mass=jnp.asarray(self.mass, f32),
            birth_time=jnp.asarray(self.birth_time, f32),
            rest_angle=jnp.asarray(self.rest_angle, f32),
            stiffness=jnp.asarray(self.stiffness, f32),
            nozzle=jnp.asarray(self.nozzle, f32),
            start=jnp.asarray(self.start, f32),
            n_active=jnp.int32(self.n_active),
            path_since_emit=f32(self.path_since_emit),
            mass_pending=f32(self.mass_pending),
            extruded_mass=f32(self.extruded_mass),
            time=f32(self.time),
            holding=jnp.bool_(self.holding),
            hold_point=jnp.asarray(self.hold_point, f32),
            overflow=jnp.int32(self.overflow),
            max_gap=f32(self.max_gap),
            dt_exceeded=jnp.bool_(self.dt_exceeded),
        )

    # --- physics --------------------------------------------------------------------------
    def substep(self, p_new, dt: float, extruding: bool, hold: bool) -> None:
        """One physics substep of dt seconds (see filament._substep): nozzle to p_new (m),
        emit, cool, material law, constraints, weight, `mj_step`."""
        cfg, pla, m, d = self.cfg, self.pla, self.model, self.data
        n, l = cfg.n_segments, cfg.segment_length
        rho = float(pla.density)
        p_new = np.asarray(p_new, np.float64)

        # --- extrusion
        travel = _safe_norm(p_new - self.nozzle)
        dm = rho * math.pi * float(pla.nozzle_radius) ** 2 * float(pla.extrusion_speed) * dt if extruding else 0.0
        path = self.path_since_emit + (travel if extruding else 0.0)
        pending = self.mass_pending + dm
        due = extruding and path >= l
        emit = due and self.n_active < n
        k = min(self.n_active, n - 1)
        q = self.qpos  # a view: writes go to mjData
        if self.n_active > 0:
            j = self.n_active - 1
            p0 = q[j, :2] + np.array([math.cos(q[j, 2]), math.sin(q[j, 2])]) * (l / 2)
        else:
            p0 = self.start.copy()
        chord = p_new - p0
        dist = _safe_norm(chord)
        u = chord / max(dist, 1e-9) if dist > 1e-9 else np.array([0.0, 1.0])
        ang = math.atan2(u[1], u[0])
        prev = q[self.n_active - 1, 2] if self.n_active > 0 else ang
        ang = prev + _wrap(ang - prev)
        new = np.zeros(n, bool)
        if emit:
            new[k] = True
            centre = p0 + u * (l / 2)
            q[k] = (centre[0], centre[1], ang)
            d.qvel[3 * k : 3 * k + 3] = 0.0
            self.mass[k] = pending
            self.radius[k] = math.sqrt(max(pending, 1e-15) / (rho * math.pi * l))
            self.temperature[k] = float(pla.t_extrude)
            self.birth_time[k] = self.time
            self.active[k] = True
            self.n_active += 1
        if due:
            path -= l
            if not emit:
                self.overflow += 1
        if emit:
            pending = 0.0
        hold_pt = p0 + u * l

        # --- cooling (exact Newton step)
        tau = cooling_time(pla, self.radius)
        cool = self.active & ~new
        t_air = float(pla.t_air)
        self.temperature = np.where(cool, t_air + (self.temperature - t_air) * np.exp(-dt / tau), self.temperature)

        # --- material law per bend tendon (Maxwell element with setting on stiffening)
        a = q[:, 2]
        theta = np.concatenate([a[:1], a[1:] - a[:-1]])
        jact = self.active
        r4 = self.radius**4
        r4_j = np.concatenate([r4[:1], 0.5 * (r4[1:] + r4[:-1])])
        inertia = math.pi * r4_j / 4.0
        t_j = np.concatenate([self.temperature[:1], 0.5 * (self.temperature[1:] + self.temperature[:-1])])
        clamp = np.where(np.arange(n) == 0, 2.0, 1.0)
        k_new = clamp * modulus(pla, t_j) * inertia / l
        b_visc = clamp * 3.0 * viscosity(pla, t_j) * inertia / l
        fresh = new | ~self.active
        rest = np.where(new, theta, self.rest_angle)
        k_old = np.where(fresh, k_new, self.stiffness)
        e = (theta - rest) * np.minimum(1.0, k_old / k_new) * np.exp(-dt * k_new / b_visc)
        rest = np.where(jact, theta - e, 0.0)
        k_new = np.where(jact, k_new, 0.0)

        # --- constraints, model parameters of this substep, weight
        hold_on = hold and self.n_active > 0
        idx = np.arange(n)
        eq_active = np.concatenate([[self.n_active > 0], idx[1:] < self.n_active, hold_on & (idx == self.n_active - 1)])
        hold_world = hold_pt if emit else self.hold_point
        m.eq_data[:] = self._eq_data0
        m.eq_data[0, 3:6] = (self.start[0], 0.0, self.start[1])
        m.eq_data[n:, 3:6] = (hold_world[0], 0.0, hold_world[1])
        k_dof = k_new + np.concatenate([k_new[1:], [0.0]])
        m.dof_armature[:] = self._armature0
        m.dof_armature[2::3] = cfg.armature_factor * dt**2 * k_dof
        m.tendon_stiffness[:] = k_new
        m.tendon_damping[:] = k_new * cfg.tau_num
        m.tendon_lengthspring[:, 0] = rest
        m.tendon_lengthspring[:, 1] = rest
        m.opt.timestep = dt
        d.eq_active[:] = eq_active
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[1:, 2] = -np.where(self.active, self.mass * float(pla.gravity), 0.0)
        mujoco.mj_step(m, d)
        self.substeps_done += 1

        self.rest_angle, self.stiffness, self.hold_point = rest, k_new, np.array(hold_world, np.float64)
        s2, e2 = self.segment_ends()
        if self.n_active > 1:
            gaps = np.sqrt(np.sum((s2[1:] - e2[:-1]) ** 2, -1) + 1e-30)
            self.max_gap = max(self.max_gap, float(np.max(gaps[: self.n_active - 1])))
        self.nozzle = p_new.copy()
        self.path_since_emit = path
        self.mass_pending = pending
        self.extruded_mass += dm
        self.time += dt
        self.holding = hold_on

    def step(self, command) -> None:
        """One control step, as `filament.step`: straight to command[:2] (m) at command[2] (m/s)
        (floored at 1e-6), extruding, split into `cfg.substeps` equal substeps."""
        c = np.asarray(command, np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"command must be 3 finite numbers (x m, z m, v m/s), got {command!r}")
        target, v = c[:2], max(c[2], 1e-6)
        p0 = self.nozzle.copy()
        ks = self.cfg.substeps
        dt = _safe_norm(target - p0) / v / ks
        self.dt_exceeded |= dt > self.cfg.dt_max * 1.0001
        for i in range(1, ks + 1):
            self.substep(p0 + (i / ks) * (target - p0), dt, True, True)

    def settle(self, duration: float, substeps: int | None = None) -> None:
        """Extrusion stops, the nozzle lets go, the strand cools for `duration` s
        (substeps default to ceil(duration / dt_max)), as `filament.settle`."""
        if not (np.isfinite(duration) and duration > 0):
            raise ValueError(f"settle duration must be finite and > 0 s, got {duration!r}")
        ks = substeps or max(1, int(np.ceil(float(duration) / self.cfg.dt_max)))
        dt = float(duration) / ks
        for _ in range(ks):
            self.substep(self.nozzle, dt, False, False)
        self.dt_exceeded |= dt > self.cfg.dt_max * 1.0001

    def print_path(self, commands, settle_s: float = 0.0) -> None:
        """Run commands (n, 3) one `step` each, then `settle` for settle_s seconds if > 0."""
        cmds = np.asarray(commands, np.float64)
        if cmds.ndim != 2 or cmds.shape[1] != 3:
            raise ValueError(f"commands must have shape (n, 3), got {cmds.shape}")
        for c in cmds:
            self.step(c)
        if settle_s > 0:
            self.settle(settle_s)
