"""MJX model of a hot PLA strand extruded into the air by a nozzle moving in the (x, z) plane.

Layout (flat, maximal coordinates, fast to compile in MJX): every segment is a capsule body that is
a child of the world with slide-x, slide-z and hinge-y joints. Neighbours are tied end to start by
`connect` equality constraints, the first bead is pinned to the bed, and the nozzle grips the
newest segment's end at the nozzle tip (a `connect` to the tip's world point). Bending lives in
fixed tendons (relative hinge angle of two neighbours; the base tendon is segment 0's angle
against the bed).

Material law (a Maxwell element, temperature dependent; `fp_jax.sim.material`):
- bending, per joint: M = K (theta - theta0), K = E(T) I / s, d theta0/dt = M / (3 eta(T) I / s),
  s the joint spacing; when K rises on cooling the rest angle moves so that M is unchanged (the new
  stiffness is stress-free: the shape sets instead of springing back to straight);
- stretching, per segment: d ln L / dt = (dN/dt) / (E A) + N / (3 eta A), N the segment's mean
  tension (from the connect constraint forces of the substep before), A = V / L its cross-section.
  Volume (mass) is conserved, so a stretched segment thins (radius, bending stiffness, cooling and
  the camera follow). `SimConfig.axial = False` keeps lengths fixed.
The explicit tendon spring is kept stable by a small parallel damper K * tau_num (implicit in
MuJoCo's `implicitfast`) and a hinge armature dt^2 K; statics do not depend on either. Weight is a
force m g on each body, so the model masses are a numerical device, scaled by `mass_scale` to keep
the soft constraints tight (quasi-static, overdamped; a test shows results do not depend on it).

Extrusion conserves mass: material leaves the nozzle at ve with the nozzle's cross-section into
the bead, the strand between the newest segment and the nozzle. While the nozzle grips the strand
the bead is part of the newest body (its length is the nozzle travel since the last emission, its
weight counts); after every segment length l of travel the bead becomes a segment of its own
(cross-section = extruded volume / travel = A_nozzle ve / v, so a move faster than ve draws a
thinner strand). When the nozzle lets go the bead joins the newest segment. Each segment cools
(lumped, exact per substep) with h(T, r) from `fp_jax.sim.cooling`, from the mean extrusion time of
its material; thin segments cool faster.

Units: SI throughout (metres, seconds, kilograms, newtons; temperatures in deg C).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from fp_jax.sim import cooling
from fp_jax.sim import mjx_private as P
from fp_jax.sim.chain import physics_step
from fp_jax.sim.emission import emit_and_release
from fp_jax.sim.material import PLA
from fp_jax.sim.model import Filament

PARK_Z = 1.0  # m, where inactive segments wait, far above the bed and out of the camera's view


@struct.dataclass
class FilamentState:
    """Everything that evolves. Arrays are (N,) per segment unless noted; SI units, deg C."""

    data: mjx.Data
    active: jax.Array  # bool, extruded segments
    temperature: jax.Array  # deg C
    radius: jax.Array  # m, current radius (volume / length conserved)
    mass: jax.Array  # kg, each segment's material (the bead at the nozzle is mass_pending)
    length0: jax.Array  # m, length at emission (the newest after the bead joined it)
    strain: jax.Array  # log axial strain since then: length = length0 exp(strain)
    tension: jax.Array  # N, mean axial force of each segment at the last substep (> 0 pulls)
    birth_time: jax.Array  # s, mean extrusion time of each segment's material
    rest_angle: jax.Array  # rad, rest angle of bend tendon j (j=0: segment 0 vs the bed)
    stiffness: jax.Array  # N m / rad of bend tendon j at the last substep
    nozzle: jax.Array  # (2,) m, nozzle tip (x, z)
    start: jax.Array  # (2,) m, where the first bead sits on the bed
    n_active: jax.Array  # int32
    path_since_emit: jax.Array  # m, bead length: nozzle travel since the last emitted segment
    mass_pending: jax.Array  # kg, bead mass: extruded since the last emitted segment
    pending_temperature: jax.Array  # deg C, mean temperature of the bead
    pending_time: jax.Array  # s, mean extrusion time of the bead's material
    extruded_mass: jax.Array  # kg, all material that left the nozzle
    time: jax.Array  # s
    holding: jax.Array  # bool, the nozzle grips the newest segment (the bead is part of it)
    hold_point: jax.Array  # (2,) m, world point where the nozzle grips (the nozzle tip)
    overflow: jax.Array  # int32, segments that did not fit in N
    max_gap: jax.Array  # m, largest neighbour gap seen since reset
    dt_exceeded: jax.Array  # bool, a control step needed a substep above dt_max


def init(sim: Filament, pla: PLA, start_xz, key: jax.Array | None = None) -> FilamentState:
    """A fresh print: nozzle at `start_xz` (m) on the bed, nothing extruded yet.

    `key` is accepted for API symmetry (the model is deterministic); it is not used.
    """
    del key
    n = sim.cfg.n_segments
    start = jnp.asarray(start_xz, jnp.float32)
    d = mjx.make_data(sim.mjx_model)
    if sim.cfg.solver == "chain":
        # The chain solver never reads the dense Jacobians (`fp_jax.sim.chain.step` passes them through):
        # carry them with zero columns, not (nefc, nv) + (ntendon, nv) floats per env (6.7 MB at N = 200).
        efc_j, ten_j = P.impl(d).efc_J, P.impl(d).ten_J
        d = P.replace_impl(d, efc_J=jnp.zeros((efc_j.shape[0], 0), efc_j.dtype),
                           ten_J=jnp.zeros((ten_j.shape[0], 0), ten_j.dtype))
    qpos = jnp.zeros(3 * n).at[0::3].set(jnp.arange(n) * 0.01).at[1::3].set(PARK_Z)
    d = d.replace(qpos=qpos, eq_active=jnp.zeros(d.eq_active.shape, bool))
    z = jnp.zeros(n)
    f0 = jnp.float32(0.0)
    return FilamentState(
        data=d,
        active=jnp.zeros(n, bool),
        temperature=jnp.full(n, pla.t_extrude, jnp.float32),
        radius=jnp.full(n, pla.nozzle_radius, jnp.float32),
        mass=z,
        length0=jnp.full(n, sim.cfg.segment_length, jnp.float32),
        strain=z,
        tension=z,
        birth_time=z,
        rest_angle=z,
        stiffness=z,
        nozzle=start,
        start=start,
        n_active=jnp.int32(0),
        path_since_emit=f0,
        mass_pending=f0,
        pending_temperature=jnp.asarray(pla.t_extrude, jnp.float32),
        pending_time=f0,
        extruded_mass=f0,
        time=f0,
        holding=jnp.bool_(True),
        hold_point=start,
        overflow=jnp.int32(0),
        max_gap=f0,
        dt_exceeded=jnp.bool_(False),
    )


def straight_strand(sim: Filament, pla: PLA, start_xz, angle: float, n_active: int, temperature: float):
    """A ready-made straight strand of `n_active` nozzle-radius segments at `angle` (rad from +x
    towards +z), pinned at `start_xz` (m), stress-free, at a uniform `temperature` (deg C), with the
    nozzle released. For validation (e.g. a cold cantilever) and for perception tests.
    """
    cfg = sim.cfg
    n, l = cfg.n_segments, cfg.segment_length
    if not 0 < n_active <= n:
        raise ValueError(f"n_active must be in 1..{n}, got {n_active}")
    s = init(sim, pla, start_xz)
    idx = jnp.arange(n)
    act = idx < n_active
    u = jnp.array([jnp.cos(angle), jnp.sin(angle)])
    starts = s.start[None] + idx[:, None] * l * u[None]
    q = s.data.qpos.reshape(n, 3)
    q = jnp.where(act[:, None], jnp.concatenate([starts, jnp.full((n, 1), angle)], -1), q)
    r = jnp.full(n, pla.nozzle_radius, jnp.float32)
    s = s.replace(
        data=s.data.replace(qpos=q.reshape(-1)),
        active=act,
        temperature=jnp.full(n, temperature, jnp.float32),
        radius=r,
        mass=jnp.where(act, pla.density * jnp.pi * r**2 * l, 0.0),
        n_active=jnp.int32(n_active),
        nozzle=s.start + n_active * l * u,
        holding=jnp.bool_(False),
    )
    theta, jact, inertia, t_j, spacing = _joint_geometry(s)
    k = jnp.where(jact, pla.modulus(t_j) * inertia / spacing, 0.0)
    return s.replace(rest_angle=jnp.where(jact, theta, 0.0), stiffness=k)


def _poses(state: FilamentState):
    q = state.data.qpos.reshape(-1, 3)
    return q[:, 0], q[:, 1], q[:, 2]


def segment_lengths(state: FilamentState) -> jax.Array:
    """(N,) m: each segment's own length, length0 exp(strain)."""
    return state.length0 * jnp.exp(state.strain)


def body_lengths(state: FilamentState) -> jax.Array:
    """(N,) m: length of each MuJoCo body: the segment's, and for the newest segment while the
    nozzle grips it, plus the bead (the nozzle travel since the last emission)."""
    tip = jnp.arange(state.active.shape[0]) == state.n_active - 1
    return segment_lengths(state) + jnp.where(tip & state.holding, state.path_since_emit, 0.0)


def segment_ends(state: FilamentState):
    """(N,2) start points and (N,2) end points of every body (world, m); a body's frame (qpos x,
    z, angle) sits at its start."""
    x, z, a = _poses(state)
    start = jnp.stack([x, z], -1)
    return start, start + jnp.stack([jnp.cos(a), jnp.sin(a)], -1) * body_lengths(state)[:, None]


def centre_line(sim: Filament, state: FilamentState) -> jax.Array:
    """(N+1, 2) centre-line nodes in metres: node 0 on the bed, node k = end of segment k-1
    (the last at the nozzle while it grips the strand).

    Nodes of inactive segments repeat the last active node (zero-length, masked segments).
    """
    _, e = segment_ends(state)
    nodes = jnp.concatenate([state.start[None], e], 0)
    idx = jnp.minimum(jnp.arange(sim.cfg.n_segments + 1), state.n_active)
    return nodes[idx]


def segment_mask(state: FilamentState) -> jax.Array:
    """(N,) bool: segments that have been extruded."""
    return state.active


def safe_norm(v, axis=-1):
    """Euclidean norm with a finite gradient at 0 (a plain norm's is NaN there)."""
    return jnp.sqrt(jnp.sum(v * v, axis=axis) + 1e-30)


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _joint_geometry(state: FilamentState):
    """Per bend tendon j: current relative angle (rad), active flag, I (m^4), temperature and the
    joint spacing (m): half of body 0 for the base joint, the mean of the two bodies otherwise."""
    _, _, a = _poses(state)
    theta = jnp.concatenate([a[:1], a[1:] - a[:-1]])
    active = state.active  # tendon j needs segment j (and j-1, which is active whenever j is)
    r4 = state.radius**4
    r4_j = jnp.concatenate([r4[:1], 0.5 * (r4[1:] + r4[:-1])])
    t_j = jnp.concatenate([state.temperature[:1], 0.5 * (state.temperature[1:] + state.temperature[:-1])])
    b = body_lengths(state)
    spacing = jnp.concatenate([0.5 * b[:1], 0.5 * (b[1:] + b[:-1])])
    return theta, active, jnp.pi * r4_j / 4.0, t_j, spacing


def _newton(pla: PLA, temp, radius, dt):
    """Exact Newton cooling over dt s with h frozen at the current temperature (deg C)."""
    tau = cooling.cooling_time(pla, radius, temp)
    return pla.t_air + (temp - pla.t_air) * jnp.exp(-dt / tau)


def _refsafe(m: mjx.Model, eq_active, dt):
    """MuJoCo's refsafe, timeconst >= 2 dt (s), as MJX applies it, but only to active equality
    rows: inactive rows keep the model's constant solref, so no derivative reaches dt through the
    rows MJX masks (see `build`). Contacts: both geoms share one solref, so clamping each geom's
    timeconst equals clamping the mixed one."""
    tc_eq = m.eq_solref[:, 0]
    tc_eq = jnp.where(eq_active, jnp.maximum(tc_eq, 2.0 * dt), tc_eq)
    tc_geom = jnp.maximum(m.geom_solref[:, 0], 2.0 * dt)
    return m.eq_solref.at[:, 0].set(tc_eq), m.geom_solref.at[:, 0].set(tc_geom)


def tensions(n: int, state: FilamentState, efc_force) -> jax.Array:
    """(N,) mean axial force (N, > 0 pulls) of each segment from the connect forces (the first
    3 x (2N) efc rows: bed pin, neighbour connects, nozzle grips; x, y, z each): the mean of the
    pull at its start and at its end, along its axis."""
    f = efc_force[: 3 * 2 * n].reshape(2 * n, 3)[:, 0::2]  # (x, z) force on body1 of each connect
    _, _, a = _poses(state)
    u = jnp.stack([jnp.cos(a), jnp.sin(a)], -1)
    along = lambda fk, uk: jnp.sum(fk * uk, -1)  # noqa: E731
    start = jnp.concatenate([-along(f[:1], u[:1]), along(f[1:n], u[1:])])  # bed pin / connect with i-1
    end = jnp.concatenate([along(f[1:n], u[:-1]), jnp.zeros(1)]) + along(f[n:], u)  # connect with i+1 / grip
    return jnp.where(state.active, 0.5 * (start + end), 0.0)


def _substep(sim: Filament, pla: PLA, state: FilamentState, p_new, dt, extruding, hold):
    """One physics substep of length dt (s): nozzle to p_new (m), extrude, emit, cool, material
    law, MJX step, axial flow."""
    cfg = sim.cfg
    n = cfg.n_segments
    idx = jnp.arange(n)
    state, new, holding = emit_and_release(sim, pla, state, p_new, dt, extruding, hold)
    active, n_active = state.active, state.n_active

    # --- cooling of the segments emitted before this substep
    temperature = jnp.where(active & ~new, _newton(pla, state.temperature, state.radius, dt), state.temperature)
    state = state.replace(temperature=temperature, holding=holding)

    # --- bending (Maxwell element with setting on stiffening), per bend tendon
    theta, jact, inertia, t_j, spacing = _joint_geometry(state)
    k_new = pla.modulus(t_j) * inertia / spacing
    b_visc = 3.0 * pla.viscosity(t_j) * inertia / spacing
    fresh = new | ~state.active  # no stress at birth
    rest = jnp.where(new, theta, state.rest_angle)
    k_old = jnp.where(fresh, k_new, state.stiffness)
    e = (theta - rest) * (k_old / k_new) * jnp.exp(-dt * k_new / b_visc)
    rest = jnp.where(jact, theta - e, 0.0)
    k_new = jnp.where(jact, k_new, 0.0)

    # --- constraints: bed pin, neighbour connects end to start, the nozzle's grip of the newest end
    m = sim.mjx_model
    blen = body_lengths(state)
    tip = holding & (idx == n_active - 1)
    eq_active = jnp.concatenate([(n_active > 0)[None], idx[1:] < n_active, tip])
    eq_solref, geom_solref = _refsafe(m, eq_active, dt)
    # A soft constraint treats its anchors as fixed in their body and its world point as still: the
    # grip's world point moves with the nozzle and its anchor with the growing end, so in steady
    # motion the grip would lag by tau = b / (k imp) = 2 timeconst dampratio^2 times their speed.
    # Both are led by tau times their velocity (exactly a velocity reference for the constraint):
    # the strand's end stays at the nozzle instead of trailing it.
    lag = 2.0 * eq_solref[n:, 0] * eq_solref[n:, 1] ** 2
    safe_dt = jnp.where(dt > 0, dt, 1.0)
    v_noz = jnp.where(dt > 0, (p_new - state.nozzle) / safe_dt, 0.0)
    growth = jnp.where(tip & extruding, safe_norm(p_new - state.nozzle) / safe_dt, 0.0)
    zero = jnp.zeros(n)
    eq_data = m.eq_data
    eq_data = eq_data.at[0, 0:6].set(jnp.stack([0.0, 0.0, 0.0, state.start[0], 0.0, state.start[1]]))
    eq_data = eq_data.at[1:n, 0:6].set(jnp.stack([blen[:-1], zero[1:], zero[1:], zero[1:], zero[1:], zero[1:]], -1))
    grip_xz = state.hold_point + lag[:, None] * v_noz[None]
    grip = jnp.stack([blen + lag * growth, zero, zero, grip_xz[:, 0], zero, grip_xz[:, 1]], -1)
    eq_data = eq_data.at[n:, 0:6].set(grip)
    # numerical rotational inertia: keeps the explicit spring + constraint solve stable at dt
    # (omega dt <= ~1.4); quasi-static results do not depend on inertia (see module docstring).
    k_dof = k_new + jnp.concatenate([k_new[1:], jnp.zeros(1)])
    armature = m.dof_armature.at[2::3].set(cfg.armature_factor * dt**2 * k_dof)
    bed_z = -pla.nozzle_radius if cfg.bed_z is None else cfg.bed_z
    half = jnp.where(active, 0.5 * blen, m.geom_size[1:, 1])  # capsules from the body frame along +x
    geom_size = m.geom_size.at[1:, 0].set(jnp.where(active, state.radius, m.geom_size[1:, 0])).at[1:, 1].set(half)
    m = m.replace(
        eq_solref=eq_solref,
        geom_solref=geom_solref,
        geom_size=geom_size,
        geom_pos=m.geom_pos.at[0, 2].set(bed_z).at[1:, 0].set(half),
        body_ipos=m.body_ipos.at[1:, 0].set(half),
        dof_armature=armature,
        tendon_stiffness=k_new,
        tendon_damping=k_new * cfg.tau_num,
        tendon_lengthspring=jnp.stack([rest, rest], -1),
        eq_data=eq_data,
        opt=m.opt.replace(timestep=dt),
    )
    weight = jnp.where(active, (state.mass + jnp.where(tip, state.mass_pending, 0.0)) * pla.gravity, 0.0)
    xfrc = jnp.zeros((n + 1, 6)).at[1:, 2].set(-weight)
    d = state.data.replace(eq_active=eq_active, xfrc_applied=xfrc)
    d = physics_step(cfg.solver, cfg.tridiag)(m, d)
    state = state.replace(data=d, rest_angle=rest, stiffness=k_new)

    s2, e2 = segment_ends(state)
    gaps = safe_norm(s2[1:] - e2[:-1])
    gap = jnp.max(jnp.where(idx[1:] < n_active, gaps, 0.0))

    # --- axial Maxwell element: d ln L = dN / (E A) + dt N / (3 eta A), volume conserved
    tension = tensions(n, state, P.impl(d).efc_force)
    if cfg.axial:
        length = segment_lengths(state)
        mass = jnp.where(active, state.mass, 1.0)  # inactive: any positive value (masked below)
        area = mass / (pla.density * length)
        temp = state.temperature
        d_strain = (tension - state.tension) / (pla.modulus(temp) * area) + dt * tension / (
            3.0 * pla.viscosity(temp) * area)
        strain = state.strain + jnp.where(active, d_strain, 0.0)
        radius = jnp.where(active, jnp.sqrt(area * length / (jnp.pi * state.length0 * jnp.exp(strain))),
                           state.radius)
        state = state.replace(strain=strain, radius=radius)
    return state.replace(
        tension=tension,
        nozzle=p_new.astype(jnp.float32),
        time=state.time + dt,
        max_gap=jnp.maximum(state.max_gap, gap),
    )
