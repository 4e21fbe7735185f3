# Over ~400 lines on purpose: the C twin mirrors the whole MJX substep (elements, emission, grip,
# release, cooling) in one place, so that a change to one is visibly a change to the other.
"""The strand model of `fp_jax.sim` stepped with C MuJoCo (`mujoco.mj_step`): the single-env
physics reference.

Same MJCF (`sim.mj_model`), same parameters (`PLA`, `SimConfig`) and the same per-substep
custom physics as `fp_jax.sim.strand._substep` / `fp_jax.sim.emission`, ported to numpy on
`mjData` / `mjModel`: extrusion into the bead at the nozzle (its lumped cooling and mixing), the
gripped tip body growing at its end, emission (the bead cut off the gripped tip, or placed towards
the nozzle), the bead joining the newest segment on release, cooling with h(T, r) from
`fp_jax.sim.cooling` (the same formulas, numpy), the bending Maxwell law with setting on
stiffening, the axial Maxwell element driven by the connect forces, the grip's velocity lead, the
numerical hinge armature, segment lengths and radii in the capsules, anchors and centres of mass,
and weight m g through `xfrc_applied`. Then one `mj_step`.

Differences to MJX are numerical only: float64 here vs float32 in MJX, and MuJoCo's C Newton
solver / line search vs MJX's (1 iteration, 4 line-search iterations in both). The test
`tests/test_mujoco_c.py` measures the gap on a short print.

`CFilament` is host code and mutable (C MuJoCo's mjData is), like `render.SyntheticCamera`; it is
not a JAX pytree. `to_filament_state` copies it into a `sim.FilamentState` so the jnp
rasteriser and reward (and `PrintEnv`'s observation) can be applied to a C-simulated strand.
Units: SI (metres, seconds, kilograms, newtons), temperatures in deg C.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import mujoco
import numpy as np

from fp_jax import sim
from fp_jax.sim import PLA, SimConfig, cooling
from fp_jax.sim.material import check
from fp_jax.sim.schedule import OWN_COUNT_ROUND_DOWN

_BAD_STATE = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                      mujoco.mjtWarning.mjWARN_BADQACC))
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)


def _float_pla(pla: PLA) -> PLA:
    """The plant with host float leaves (ValueError for non-scalar parameters)."""
    out = {}
    for name in pla.__dataclass_fields__:
        v = getattr(pla, name)
        if v is None:
            continue
        a = np.asarray(v)
        if a.shape != ():
            raise ValueError(f"CFilament needs scalar PLA parameters, got PLA.{name} of shape {a.shape}")
        out[name] = float(a)
    return check(pla.replace(**out))


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _mix(m_a, x_a, m_b, x_b):
    total = m_a + m_b
    return (m_a * x_a + m_b * x_b) / total if total > 0 else x_b


class CFilament:
    """One strand simulated with C MuJoCo. Mutable host object: `reset`, `step`, `dwell`, `settle`.

    Attributes mirror `sim.FilamentState` (numpy, float64): `qpos` (N, 3) per body (start x m,
    z m, angle rad), `active`, `temperature` (deg C), `radius` (m), `mass` (kg), `length0` (m),
    `strain`, `tension` (N), `birth_time` (s), `rest_angle` (rad), `stiffness` (N m / rad),
    `nozzle`, `start`, `hold_point` (2,) m, `n_active`, `path_since_emit` (m), `mass_pending`,
    `pending_temperature`, `pending_time`, `extruded_mass` (kg), `time` (s), `holding`, `overflow`,
    `max_gap` (m), `dt_exceeded`. `substeps_done` counts mj_step calls since construction.

    `unstable` (this print) / `instabilities` (since construction, substeps) record MuJoCo's
    bad qpos / qvel / qacc warnings: C MuJoCo then resets mjData itself (qpos to qpos0), so the strand
    is no longer physical; the MJX model goes to NaN on the same command in the cases seen.
    """

    def __init__(self, cfg: SimConfig | None = None, pla: PLA | None = None, start_xz=(0.0, 0.0)):
        cfg = SimConfig() if cfg is None else cfg
        self.pla = _float_pla(PLA() if pla is None else pla)
        self.cfg = cfg
        self.model = sim.mj_model(cfg, self.pla)
        self.data = mujoco.MjData(self.model)
        self._q = self.data.qpos.reshape(-1, 3)  # views into mjData / mjModel
        self._arm_hinge = self.model.dof_armature[2::3]
        self._armature0 = self.model.dof_armature.copy()
        self._geom0 = (self.model.geom_size.copy(), self.model.geom_pos.copy(), self.model.geom_rbound.copy(),
                       self.model.geom_aabb.copy(), self.model.body_ipos.copy())
        self.substeps_done = 0
        self.instabilities = 0
        self.reset(start_xz)

    # --- state ----------------------------------------------------------------------------
    def reset(self, start_xz) -> None:
        """A fresh print: nozzle at `start_xz` (m) on the bed, nothing extruded yet."""
        start = np.asarray(start_xz, np.float64).reshape(-1)
        if start.shape != (2,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_xz must be 2 finite numbers (x, z) in metres, got {start_xz!r}")
        n, pla, m = self.cfg.n_segments, self.pla, self.model
        mujoco.mj_resetData(m, self.data)
        # joint and geometry fields are written for active bodies only: clear the last print's
        m.tendon_stiffness[:] = 0.0
        m.tendon_damping[:] = 0.0
        m.tendon_lengthspring[:] = 0.0
        m.dof_armature[:] = self._armature0
        self._arm_hinge[:] = 0.0
        for field, v0 in zip((m.geom_size, m.geom_pos, m.geom_rbound, m.geom_aabb, m.body_ipos), self._geom0):
            field[:] = v0
        m.geom_pos[0, 2] = -pla.nozzle_radius if self.cfg.bed_z is None else self.cfg.bed_z
        m.eq_data[0, 3:6] = (start[0], 0.0, start[1])
        self.data.xfrc_applied[:] = 0.0
        q = np.zeros((n, 3))
        q[:, 0] = np.arange(n) * 0.01
        q[:, 1] = sim.PARK_Z
        self.data.qpos[:] = q.reshape(-1)
        self.data.eq_active[:] = 0
        self.active = np.zeros(n, bool)
        self.temperature = np.full(n, pla.t_extrude)
        self.radius = np.full(n, pla.nozzle_radius)
        self.mass = np.zeros(n)
        self.length0 = np.full(n, self.cfg.segment_length)
        self.strain = np.zeros(n)
        self.tension = np.zeros(n)
        self.birth_time = np.zeros(n)
        self.rest_angle = np.zeros(n)
        self.stiffness = np.zeros(n)
        self.nozzle = start.copy()
        self.start = start.copy()
        self.n_active = 0
        self.path_since_emit = 0.0
        self.mass_pending = 0.0
        self.pending_temperature = pla.t_extrude
        self.pending_time = 0.0
        self.extruded_mass = 0.0
        self.time = 0.0
        self.holding = True
        self.hold_point = start.copy()
        self.overflow = 0
        self.max_gap = 0.0
        self.dt_exceeded = False
        self.unstable = False

    @property
    def qpos(self) -> np.ndarray:
        """(N, 3) body poses: segment start x, z (m) and angle (rad, from +x towards +z)."""
        return self._q

    def segment_lengths(self) -> np.ndarray:
        return self.length0 * np.exp(self.strain)

    def body_lengths(self) -> np.ndarray:
        """(N,) m: each body's length (the gripped newest one with the bead)."""
        b = self.segment_lengths()
        if self.holding and self.n_active > 0:
            b[self.n_active - 1] += self.path_since_emit
        return b

    def segment_ends(self):
        """(N, 2) start points and (N, 2) end points of every body (world, m)."""
        q = self.qpos
        start = q[:, :2].copy()
        return start, start + np.stack([np.cos(q[:, 2]), np.sin(q[:, 2])], -1) * self.body_lengths()[:, None]

    def centre_line(self) -> np.ndarray:
        """(N+1, 2) nodes in metres as `sim.centre_line` (inactive nodes repeat the last)."""
        _, e = self.segment_ends()
        nodes = np.concatenate([self.start[None], e], 0)
        idx = np.minimum(np.arange(self.cfg.n_segments + 1), self.n_active)
        return nodes[idx]

    def to_filament_state(self, like: sim.FilamentState) -> sim.FilamentState:
        """This strand as a `FilamentState` (float32), built on `like` (e.g. `sim.init`'s
        output for the same SimConfig), for the jnp rasteriser/reward and `sim.centre_line`."""
        n = self.cfg.n_segments
        if like.active.shape != (n,):
            raise ValueError(f"`like` has {like.active.shape[0]} segments, this strand has {n}")
        f32 = jnp.float32
        arrays = {k: jnp.asarray(getattr(self, k), f32) for k in (
            "temperature", "radius", "mass", "length0", "strain", "tension", "birth_time", "rest_angle", "stiffness",
            "nozzle", "start", "hold_point")}
        scalars = {k: f32(getattr(self, k)) for k in (
            "path_since_emit", "mass_pending", "pending_temperature", "pending_time", "extruded_mass", "time",
            "max_gap")}
        return like.replace(
            data=like.data.replace(qpos=jnp.asarray(self.data.qpos, f32), qvel=jnp.asarray(self.data.qvel, f32)),
            active=jnp.asarray(self.active), n_active=jnp.int32(self.n_active), holding=jnp.bool_(self.holding),
            overflow=jnp.int32(self.overflow), dt_exceeded=jnp.bool_(self.dt_exceeded), **arrays, **scalars)

    # --- physics --------------------------------------------------------------------------
    def _emit_and_release(self, p_new, dt, extruding, hold):
        """As `fp_jax.sim.emission.emit_and_release`; returns (index of the new segment or -1, holding)."""
        pla, cfg, q, qv = self.pla, self.cfg, self._q, self.data.qvel.reshape(-1, 3)
        n, l, rho = cfg.n_segments, cfg.segment_length, pla.density
        area = math.pi * pla.nozzle_radius**2
        gripped = self.holding and self.n_active > 0
        travel = math.hypot(p_new[0] - self.nozzle[0], p_new[1] - self.nozzle[1])
        dm = rho * area * pla.extrusion_speed * dt if extruding else 0.0
        l_eps = 1e-6 * l
        r_bead = math.sqrt((self.mass_pending + rho * area * l_eps) / (rho * math.pi * (self.path_since_emit + l_eps)))
        t_cool = self._newton(np.array([self.pending_temperature]), np.array([r_bead]), dt)[0]
        t_bead = _mix(self.mass_pending, t_cool, dm, pla.t_extrude)
        time_bead = _mix(self.mass_pending, self.pending_time, dm, self.time + 0.5 * dt)
        path = self.path_since_emit + (travel if extruding else 0.0)
        pending = self.mass_pending + dm
        due = extruding and path >= l
        emit = due and self.n_active < n
        new = -1
        if emit:
            k, tip = self.n_active, max(self.n_active - 1, 0)
            if gripped:  # cut the bead off the gripped tip's end
                own = self.length0[tip] * math.exp(self.strain[tip])
                a = q[tip, 2]
                lever = np.array([math.cos(a), math.sin(a)]) * own
                q[k] = (q[tip, 0] + lever[0], q[tip, 1] + lever[1], a)
                w = qv[tip, 2]
                qv[k] = (qv[tip, 0] - w * lever[1], qv[tip, 1] + w * lever[0], w)
                length = l
                frac = min(max((path - l) / max(travel, 1e-12), 0.0), 1.0)  # the overshoot's share of dm
                self.tension[k] = self.tension[tip]
            else:  # from the strand's end (or the bed point) towards the nozzle
                if self.n_active > 0:
                    p0 = self.segment_ends()[1][tip]
                else:
                    p0 = self.start.copy()
                chord = np.asarray(p_new, np.float64) - p0
                dist = math.sqrt(chord[0] ** 2 + chord[1] ** 2 + 1e-30)
                ang = math.atan2(chord[1], chord[0]) if dist > 1e-9 else math.pi / 2
                if self.n_active > 0:
                    ang = q[tip, 2] + _wrap(ang - q[tip, 2])
                q[k] = (p0[0], p0[1], ang)
                qv[k] = 0.0
                length = max(dist, 0.5 * l)
                frac = 0.0
                self.tension[k] = 0.0
            m_carry, time_carry = dm * frac, self.time + dt * (1.0 - 0.5 * frac)
            m_seg = pending - m_carry
            self.mass[k] = m_seg
            self.length0[k] = length
            self.strain[k] = 0.0
            self.radius[k] = math.sqrt(max(m_seg, 1e-15) / (rho * math.pi * length))
            # the old bead plus the first 1 - frac of this substep's melt (all of it when not gripped)
            first = dm - m_carry
            self.temperature[k] = _mix(self.mass_pending, t_cool, first, pla.t_extrude)
            self.birth_time[k] = _mix(self.mass_pending, self.pending_time, first, self.time + 0.5 * dt * (1.0 - frac))
            self.active[k] = True
            self.n_active += 1
            new = k
            path = path - l if gripped else 0.0
            pending, t_bead, time_bead = m_carry, pla.t_extrude, time_carry
        elif due:
            path -= l
            self.overflow += 1
        holding = hold and (self.holding or emit) and self.n_active > 0
        if gripped and not holding:  # release: the bead joins the newest segment
            j = self.n_active - 1
            length = self.length0[j] * math.exp(self.strain[j]) + path
            self.temperature[j] = _mix(self.mass[j], self.temperature[j], pending, t_bead)
            self.birth_time[j] = _mix(self.mass[j], self.birth_time[j], pending, time_bead)
            self.mass[j] += pending
            self.length0[j], self.strain[j] = length, 0.0
            self.radius[j] = math.sqrt(max(self.mass[j], 1e-15) / (rho * math.pi * length))
            path, pending, t_bead = 0.0, 0.0, pla.t_extrude
        self.path_since_emit, self.mass_pending = path, pending
        self.pending_temperature, self.pending_time = t_bead, time_bead
        self.extruded_mass += dm
        self.hold_point = np.array([float(p_new[0]), float(p_new[1])])
        return new, holding, travel

    def _newton(self, temp, radius, dt):
        tau = cooling.cooling_time(self.pla, radius, temp, np)
        return self.pla.t_air + (temp - self.pla.t_air) * np.exp(-dt / tau)

    def _tensions(self, na):
        """(na,) mean axial force of the active segments from the equality rows of efc_force."""
        n, d = self.cfg.n_segments, self.data
        f = np.zeros((2 * n, 3))
        sel = d.efc_type[: d.nefc] == _EQUALITY
        ids, force = d.efc_id[: d.nefc][sel], d.efc_force[: d.nefc][sel]
        f[ids[0::3]] = force.reshape(-1, 3)
        a = self._q[:na, 2]
        u = np.stack([np.cos(a), np.sin(a)], -1)
        fxz = f[:, 0::2]
        start = np.empty(na)
        start[0] = -fxz[0] @ u[0]
        start[1:] = np.sum(fxz[1:na] * u[1:], -1)
        end = np.zeros(na)
        end[:-1] = np.sum(fxz[1:na] * u[:-1], -1)
        end += np.sum(fxz[n:n + na] * u, -1)
        return 0.5 * (start + end)

    def substep(self, p_new, dt: float, extruding: bool, hold: bool) -> None:
        """One physics substep of dt seconds (see fp_jax.sim.strand._substep): nozzle to p_new (m),
        extrude, emit, cool, material law, constraints, weight, `mj_step`, axial flow. Active
        segments are always a prefix [0, n_active), so the per-segment work runs on that prefix;
        model fields of inactive bodies keep their reset values."""
        pla, cfg, m, d, q = self.pla, self.cfg, self.model, self.data, self._q
        n = cfg.n_segments
        px, pz = float(p_new[0]), float(p_new[1])
        new, holding, travel = self._emit_and_release((px, pz), dt, extruding, hold)
        na = self.n_active
        if na > 0:
            cool = np.arange(na) != new
            T = self.temperature[:na]
            T[cool] = self._newton(T[cool], self.radius[:na][cool], dt)
        self.holding = holding
        if na > 0:
            # --- bending law per tendon (Maxwell element with setting on stiffening)
            a = q[:na, 2]
            theta = np.empty(na)
            theta[0] = a[0]
            np.subtract(a[1:], a[:-1], out=theta[1:])
            r4 = self.radius[:na] ** 4
            t = self.temperature[:na]
            r4_j, t_j = r4.copy(), t.copy()
            r4_j[1:] = 0.5 * (r4[1:] + r4[:-1])
            t_j[1:] = 0.5 * (t[1:] + t[:-1])
            blen = self.body_lengths()[:na]
            spacing = np.empty(na)
            spacing[0] = 0.5 * blen[0]
            spacing[1:] = 0.5 * (blen[1:] + blen[:-1])
            e_mod = pla.modulus(t_j, np)
            eta = pla.viscosity(t_j, np)
            k_new = e_mod * (math.pi / 4.0) * r4_j / spacing
            rest, k_old = self.rest_angle[:na], self.stiffness[:na]
            if new >= 0:
                rest[new], k_old[new] = theta[new], k_new[new]  # no stress at birth
            e = (theta - rest) * np.minimum(1.0, k_old / k_new) * np.exp(-dt * e_mod / (3.0 * eta))
            rest[:] = theta - e
            k_old[:] = k_new
            m.tendon_stiffness[:na] = k_new
            m.tendon_damping[:na] = k_new * cfg.tau_num
            m.tendon_lengthspring[:na, 0] = rest
            m.tendon_lengthspring[:na, 1] = rest
            arm = cfg.armature_factor * dt * dt * k_new
            arm[:-1] += cfg.armature_factor * dt * dt * k_new[1:]
            self._arm_hinge[:na] = arm
            # --- geometry: capsules, centres of mass, anchors (frames at segment starts)
            half, r = 0.5 * blen, self.radius[:na]
            m.geom_size[1:na + 1, 0], m.geom_size[1:na + 1, 1] = r, half
            m.geom_pos[1:na + 1, 0] = half
            m.geom_rbound[1:na + 1] = half + r
            m.geom_aabb[1:na + 1, 3:5] = r[:, None]
            m.geom_aabb[1:na + 1, 5] = half + r
            m.body_ipos[1:na + 1, 0] = half
            m.eq_data[1:na, 0] = blen[:-1]
            d.eq_active[: 2 * n] = 0
            d.eq_active[:na] = 1  # bed pin and connects of the active segments
            wt = self.mass[:na] * pla.gravity
            if holding:
                tip = na - 1
                d.eq_active[n + tip] = 1
                # the grip's velocity lead (see fp_jax.sim.strand._substep); C MuJoCo applies refsafe
                lag = 2.0 * max(float(m.eq_solref[n + tip, 0]), 2.0 * dt) * float(m.eq_solref[n + tip, 1]) ** 2
                v = (px - self.nozzle[0], pz - self.nozzle[1])
                speed = travel / dt if dt > 0 else 0.0
                m.eq_data[n + tip, 0] = blen[tip] + (lag * speed if extruding else 0.0)
                m.eq_data[n + tip, 3] = px + (lag * v[0] / dt if dt > 0 else 0.0)
                m.eq_data[n + tip, 5] = pz + (lag * v[1] / dt if dt > 0 else 0.0)
                wt[tip] += self.mass_pending * pla.gravity
            d.xfrc_applied[1:na + 1, 2] = -wt
        m.opt.timestep = dt
        mujoco.mj_step(m, d)
        self.substeps_done += 1
        for w in _BAD_STATE:
            if d.warning[w].number:  # MuJoCo reset mjData: flag it, re-arm the warning
                d.warning[w].number = 0
                self.unstable = True
                self.instabilities += 1
        if na > 1:
            s, e = self.segment_ends()
            g = s[1:na] - e[: na - 1]
            self.max_gap = max(self.max_gap, math.sqrt(float(np.max(np.sum(g * g, -1))) + 1e-30))
        if na > 0:
            tension = self._tensions(na)
            if cfg.axial:
                length = self.length0[:na] * np.exp(self.strain[:na])
                area = self.mass[:na] / (pla.density * length)
                temp = self.temperature[:na]
                d_strain = (tension - self.tension[:na]) / (pla.modulus(temp, np) * area) + dt * tension / (
                    3.0 * pla.viscosity(temp, np) * area)
                self.strain[:na] += d_strain
                self.radius[:na] = np.sqrt(self.mass[:na] / (pla.density * math.pi * self.length0[:na]
                                                             * np.exp(self.strain[:na])))
            self.tension[:na] = tension
        self.nozzle = np.array([px, pz])
        self.time += dt

    def _command(self, command):
        """(target (2,) m, duration |target - nozzle| / speed s; the speed floored at 1e-6 m/s)."""
        cm = np.asarray(command, np.float64).reshape(-1)
        if cm.shape != (3,) or not np.all(np.isfinite(cm)):
            raise ValueError(f"command must be 3 finite numbers (x m, z m, v m/s), got {command!r}")
        target, v = cm[:2], max(cm[2], 1e-6)
        return target, math.hypot(*(target - self.nozzle)) / v

    def _line(self, target, duration: float, ks: int) -> None:
        """Straight from the nozzle to `target` in `ks` equal substeps over `duration` s, extruding."""
        p0 = self.nozzle.copy()
        dt = duration / ks
        self.dt_exceeded |= dt > self.cfg.dt_max * 1.0001
        dx, dz = float(target[0] - p0[0]), float(target[1] - p0[1])
        for i in range(1, ks + 1):
            f = i / ks
            self.substep((p0[0] + f * dx, p0[1] + f * dz), dt, True, True)

    def step(self, command) -> None:
        """One control step, as `sim.step`: straight to command[:2] (m) at command[2] (m/s)
        (floored at 1e-6), extruding, split into `cfg.substeps` equal substeps."""
        target, duration = self._command(command)
        self._line(target, duration, self.cfg.substeps)

    def move(self, command) -> None:
        """One control step at its own substep count, as `sim.move`: `step`'s line in
        ceil(duration / dt_max) equal substeps, at least 1 and at most the budget `cfg.substeps`
        (a longer move keeps the budget and sets `dt_exceeded`); a duration within 5e-5 of a
        multiple of dt_max rounds down (`OWN_COUNT_ROUND_DOWN`), as `sim.move_substeps` does."""
        target, duration = self._command(command)
        k = math.ceil(duration / self.cfg.dt_max * (1.0 - OWN_COUNT_ROUND_DOWN))
        self._line(target, duration, min(max(1, k), self.cfg.substeps))

    def _still(self, duration, substeps, what: str, dt_max: float | None = None):
        if not (np.isfinite(duration) and duration > 0):
            raise ValueError(f"{what} duration must be finite and > 0 s, got {duration!r}")
        ks = substeps or max(1, int(np.ceil(float(duration) / self.cfg.dt_max)))
        dt = float(duration) / ks
        self.dt_exceeded |= dt > (self.cfg.dt_max if dt_max is None else dt_max) * 1.0001
        return ks, dt

    def dwell(self, duration: float, substeps: int | None = None) -> None:
        """The nozzle stays still holding the tip, not extruding, for `duration` s (as `sim.dwell`)."""
        ks, dt = self._still(duration, substeps, "dwell")
        for _ in range(ks):
            self.substep(self.nozzle, dt, False, True)

    def settle(self, duration: float, substeps: int | None = None, release_s: float = 0.0,
               dt_max: float | None = None) -> None:
        """Extrusion stops, the nozzle holds the tip for `release_s` s, then lets go; the strand
        cools for `duration` s in all (substeps default to ceil(duration / dt_max)), as `sim.settle`.
        `dt_max` (s): the substep length above which `dt_exceeded` is set (default `cfg.dt_max`;
        the env's settle allows its own `settle_dt_max`)."""
        if not (np.isfinite(release_s) and release_s >= 0):
            raise ValueError(f"release_s must be finite and >= 0 s, got {release_s!r}")
        ks, dt = self._still(duration, substeps, "settle", dt_max)
        for i in range(ks):
            self.substep(self.nozzle, dt, False, (i + 1) * dt <= release_s + 1e-6 * dt)

    def print_path(self, commands, settle_s: float = 0.0, release_s: float = 0.0) -> None:
        """Run commands (n, 3) one `step` each, then `settle` for settle_s seconds if > 0 (the
        tip held for its first release_s seconds)."""
        cmds = np.asarray(commands, np.float64)
        if cmds.ndim != 2 or cmds.shape[1] != 3:
            raise ValueError(f"commands must have shape (n, 3), got {cmds.shape}")
        for c in cmds:
            self.step(c)
        if settle_s > 0:
            self.settle(settle_s, release_s=release_s)
