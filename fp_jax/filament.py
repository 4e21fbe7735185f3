"""MJX model of a hot PLA strand extruded into the air by a nozzle moving in the (x, z) plane.

Layout (flat, maximal coordinates, fast to compile in MJX): every segment is a capsule body that is
a child of the world with slide-x, slide-z and hinge-y joints. Neighbours are tied by `connect`
equality constraints, the first bead is pinned to the bed, and the newest segment's end is held by
the nozzle (a `connect` to a world point that the nozzle sets). Bending lives in fixed tendons
(relative hinge angle of two neighbours; the base tendon is segment 0's angle against the bed).

Material law per joint (a Maxwell element, temperature dependent):
    moment M = K(T) * (theta - theta0),  K = E(T) * I / l   (I = pi r^4 / 4, r the drawn radius)
    flow   d theta0 / dt = M / B(T),     B = 3 eta(T) I / l (Trouton: extensional = 3 x shear)
    setting: when K rises on cooling the rest angle is moved so the moment stays the same
             (new stiffness is stress-free: the shape sets, no spring-back to straight).
eta(T) follows WLF, E(T) goes smoothly from the rubbery plateau to the glassy modulus around T_g.
The explicit tendon spring is kept stable by a small parallel damper K * tau_num (implicit in
MuJoCo's `implicitfast`); statics do not depend on it. Weight is applied as a force m_i g on each
active segment, so the model masses are a numerical device: they are scaled by `mass_scale` to keep
the soft constraints tight (quasi-static, overdamped; a test shows results do not depend on it).

Cooling is lumped Newton cooling of each segment from the moment it leaves the nozzle, with
tau = rho c r / (2 h); drawn (thin) segments cool faster. Extrusion conserves mass: material leaves
at ve with the nozzle's cross-section, a segment of length l is emitted whenever the nozzle has
travelled l, and its cross-section is the extruded volume over l (= A_nozzle ve / v).

Units: SI throughout (metres, seconds, kilograms, kelvin differences; temperatures in deg C).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from fp_jax import chain_solver

G = 9.81  # m/s^2
PARK_Z = 1.0  # m, where inactive segments wait, far above the bed and out of the camera's view


@struct.dataclass
class PLA:
    """Material and process parameters (pytree leaves, so they can be vmapped). SI units, deg C.

    Sources: density 1240 kg/m^3, heat capacity ~1800 J/(kg K), T_g ~60 C, E ~3.5 GPa
    (NatureWorks Ingeo 4043D / 2003D technical data sheets; Farah et al., Adv. Drug Deliv. Rev. 2016,
    "Physical and mechanical properties of PLA"); zero-shear melt viscosity 1e3-1e4 Pa s at
    190-220 C (Dorgan et al., J. Rheol. 1999/2005); WLF 'universal' constants C1=17.44, C2=51.6 K
    (Williams, Landel, Ferry 1955); rubbery plateau of amorphous polymers ~1 MPa (Ferry,
    Viscoelastic Properties of Polymers); convective h for sub-millimetre cylinders: still air
    ~20-60, part-cooling fan ~100-300 W/(m^2 K) (Churchill-Bernstein correlation at 0-5 m/s).
    """

    density: float = 1240.0  # kg/m^3
    heat_capacity: float = 1800.0  # J/(kg K)
    glass_transition: float = 60.0  # deg C
    glass_width: float = 5.0  # K, width of the smooth E(T) transition
    modulus_glass: float = 3.5e9  # Pa
    modulus_rubber: float = 1.0e6  # Pa
    viscosity_extrude: float = 3.0e3  # Pa s, zero-shear viscosity at t_extrude
    wlf_c1: float = 17.44
    wlf_c2: float = 51.6  # K
    t_extrude: float = 210.0  # deg C
    t_air: float = 25.0  # deg C
    h_conv: float = 250.0  # W/(m^2 K); ~30 still air, 100 gentle fan, 200-300 part-cooling fan
    nozzle_radius: float = 0.4e-3  # m (0.8 mm nozzle)
    gravity: float = G  # m/s^2
    extrusion_speed: float = 0.01  # m/s, ve: length of nozzle-diameter strand extruded per second

    def viscosity(self, temp_c):
        """Zero-shear viscosity eta(T) in Pa s (WLF referenced to T_g, scaled to eta(t_extrude))."""
        dt = jnp.maximum(temp_c - self.glass_transition, 0.0)
        dt_ex = self.t_extrude - self.glass_transition
        log10 = -self.wlf_c1 * dt / (self.wlf_c2 + dt) + self.wlf_c1 * dt_ex / (self.wlf_c2 + dt_ex)
        return self.viscosity_extrude * 10.0 ** log10

    def modulus(self, temp_c):
        """Young's modulus E(T) in Pa: glassy below T_g, rubbery plateau above (smooth logistic)."""
        s = jax.nn.sigmoid((self.glass_transition - temp_c) / self.glass_width)
        return self.modulus_rubber + (self.modulus_glass - self.modulus_rubber) * s

    def cooling_time(self, radius):
        """Newton cooling time constant tau = rho c r / (2 h) of a cylinder of radius r (s)."""
        return self.density * self.heat_capacity * radius / (2.0 * self.h_conv)

    @property
    def nozzle_area(self):
        return jnp.pi * self.nozzle_radius**2


def still_air(**kw) -> PLA:
    return PLA(h_conv=30.0, **kw)


def with_fan(**kw) -> PLA:
    return PLA(h_conv=250.0, **kw)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static (shape- and compile-relevant) settings of the strand simulator.

    n_segments: pre-allocated segments (static shape). segment_length: metres.
    substeps: physics substeps per control step (dt = step duration / substeps).
    dt_max: the largest allowed substep (s); `step` raises nothing inside jit but reports
    `dt_exceeded` in the state when a command is too slow/long for it.
    """

    n_segments: int = 40
    segment_length: float = 1.5e-3
    substeps: int = 200
    dt_max: float = 2.5e-3  # dt <= timeconst / 4 of the 10 ms soft constraints (transients stay damped)
    tau_num: float = 4e-3  # s, numerical parallel damper K * tau_num for the explicit spring
    mass_scale: float = 30.0
    armature_factor: float = 1.0  # hinge armature = factor * dt^2 * (adjacent bend stiffness)
    solver_iterations: int = 1
    ls_iterations: int = 4
    bed_z: float | None = None  # bed surface height; default -nozzle radius (bead centre at z=0)
    solver: str = "chain"  # "mjx": mjx.step; "chain": fp_jax.chain_solver.step (block-tridiagonal, ~linear in N)


def mjcf(cfg: SimConfig, pla: PLA = PLA()) -> str:
    """The strand's MJCF: N capsule bodies in a flat layout, constraints and bending tendons."""
    n, l, r = cfg.n_segments, cfg.segment_length, float(pla.nozzle_radius)
    bed_z = -r if cfg.bed_z is None else cfg.bed_z
    m0 = float(pla.density) * np.pi * r**2 * l * cfg.mass_scale
    bodies, eqs, tendons = [], [], []
    # Soft constraints: violation ~ (1 - d) timeconst^2 * load / mass. d = 0.99 is as stiff as
    # float32 Newton stays well conditioned. Constant impedance with a 10 m width: MJX evaluates
    # power(1 - |pos|/width, p) in a masked branch, whose gradient is NaN once |pos| > width.
    stiff = 'solref="0.01 1" solimp="0.99 0.99 10"'
    for i in range(n):
        bodies.append(
            f'<body name="seg{i}"><joint name="x{i}" type="slide" axis="1 0 0"/>'
            f'<joint name="z{i}" type="slide" axis="0 0 1"/>'
            f'<joint name="a{i}" type="hinge" axis="0 -1 0"/>'
            f'<geom name="cap{i}" type="capsule" fromto="{-l/2} 0 0 {l/2} 0 0" size="{r}" '
            f'mass="{m0}" contype="1" conaffinity="0" {stiff} rgba="0.9 0.9 0.85 1"/></body>'
        )
    conn = 'solref="0.01 1" solimp="0.99 0.99 10"'
    eqs.append(f'<connect name="bed" body1="seg0" anchor="{-l/2} 0 0" {conn}/>')
    for i in range(1, n):
        eqs.append(f'<connect name="c{i}" body1="seg{i-1}" body2="seg{i}" anchor="{l/2} 0 0" {conn}/>')
    for i in range(n):
        eqs.append(f'<connect name="hold{i}" body1="seg{i}" anchor="{l/2} 0 0" {conn}/>')
    tendons.append('<fixed name="bend0"><joint joint="a0" coef="1"/></fixed>')
    for i in range(1, n):
        tendons.append(
            f'<fixed name="bend{i}"><joint joint="a{i}" coef="1"/><joint joint="a{i-1}" coef="-1"/></fixed>'
        )
    return f"""<mujoco model="fp_jax_filament">
  <option timestep="{cfg.dt_max}" gravity="0 0 0" integrator="implicitfast" solver="Newton"
          iterations="{cfg.solver_iterations}" ls_iterations="{cfg.ls_iterations}"/>
  <worldbody>
    <light pos="0 -0.3 0.3" dir="0 1 -1"/>
    <geom name="bed" type="plane" pos="0 0 {bed_z}" size="0.3 0.3 0.01" contype="0" conaffinity="1" {stiff}
          rgba="0.25 0.25 0.28 1"/>
    {''.join(bodies)}
  </worldbody>
  <equality>{''.join(eqs)}</equality>
  <tendon>{''.join(tendons)}</tendon>
</mujoco>"""


@struct.dataclass
class Filament:
    """A compiled strand simulator: static config plus the MJX model (a pytree, so builds that
    differ only in numbers share one compiled program when passed as a jit argument)."""

    cfg: SimConfig = struct.field(pytree_node=False)
    mjx_model: mjx.Model


def mj_model(cfg: SimConfig = SimConfig(), pla: PLA = PLA()) -> mujoco.MjModel:
    """The C MuJoCo model of the strand (anchors set; constraints start inactive)."""
    if cfg.n_segments < 2:
        raise ValueError(f"n_segments must be >= 2, got {cfg.n_segments}")
    if cfg.substeps < 1 or cfg.dt_max <= 0:
        raise ValueError("substeps must be >= 1 and dt_max > 0")
    m = mujoco.MjModel.from_xml_string(mjcf(cfg, pla))
    n, l = cfg.n_segments, cfg.segment_length
    # connect anchors: neighbours meet end-to-start; bed/hold world points are set at run time.
    m.eq_data[1:n, 0:3] = [l / 2, 0, 0]
    m.eq_data[1:n, 3:6] = [-l / 2, 0, 0]
    m.eq_data[0, 0:3] = [-l / 2, 0, 0]
    m.eq_data[n:, 0:3] = [l / 2, 0, 0]
    m.eq_active0[:] = 0
    return m


def build(cfg: SimConfig = SimConfig(), pla: PLA = PLA()) -> Filament:
    """Compile the MJCF for `cfg` (host side, once); physical parameters stay free (pytree).

    MJX's own refsafe (timeconst = max(timeconst, 2 dt)) is switched off in the MJX model and
    applied in `_substep` instead (`_refsafe`), with the same forward result: MJX applies it to
    every constraint row, including the masked rows of inactive `connect`s whose solref it has
    zeroed, where k = 1 / (timeconst dampratio)^2 is inf in the untaken branch of a `where`; with
    a traced dt that turns every reverse-mode derivative through dt into 0 * inf = NaN.
    The C MuJoCo model (`mj_model`) keeps refsafe on.
    """
    m = mj_model(cfg, pla)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_REFSAFE)
    return Filament(cfg=cfg, mjx_model=mjx.put_model(m))


@struct.dataclass
class FilamentState:
    """Everything that evolves. Arrays are (N,) per segment unless noted; SI units, deg C."""

    data: mjx.Data
    active: jax.Array  # bool, extruded segments
    temperature: jax.Array  # deg C
    radius: jax.Array  # m, drawn radius of each segment
    mass: jax.Array  # kg
    birth_time: jax.Array  # s, when each segment left the nozzle
    rest_angle: jax.Array  # rad, rest angle of bend tendon j (j=0: segment 0 vs the bed)
    stiffness: jax.Array  # N m / rad of bend tendon j at the last substep
    nozzle: jax.Array  # (2,) m, nozzle tip (x, z)
    start: jax.Array  # (2,) m, where the first bead sits on the bed
    n_active: jax.Array  # int32
    path_since_emit: jax.Array  # m, nozzle travel since the last emitted segment
    mass_pending: jax.Array  # kg, extruded since the last emitted segment (in the nozzle's bead)
    extruded_mass: jax.Array  # kg, all material that left the nozzle
    time: jax.Array  # s
    holding: jax.Array  # bool, the nozzle holds the newest segment's end
    hold_point: jax.Array  # (2,) m, world point where the nozzle holds the newest end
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
        # The chain solver never reads the dense Jacobians (chain_solver.step passes them through):
        # carry them with zero columns, not (nefc, nv) + (ntendon, nv) floats per env (6.7 MB at N = 200).
        d = d.tree_replace({"_impl.efc_J": jnp.zeros((d._impl.efc_J.shape[0], 0), d._impl.efc_J.dtype),
                            "_impl.ten_J": jnp.zeros((d._impl.ten_J.shape[0], 0), d._impl.ten_J.dtype)})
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
        birth_time=z,
        rest_angle=z,
        stiffness=z,
        nozzle=start,
        start=start,
        n_active=jnp.int32(0),
        path_since_emit=f0,
        mass_pending=f0,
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
    centres = s.start[None] + (idx[:, None] + 0.5) * l * u[None]
    q = s.data.qpos.reshape(n, 3)
    q = jnp.where(act[:, None], jnp.concatenate([centres, jnp.full((n, 1), angle)], -1), q)
    r = jnp.full(n, pla.nozzle_radius, jnp.float32)
    temp = jnp.full(n, temperature, jnp.float32)
    s = s.replace(
        data=s.data.replace(qpos=q.reshape(-1)),
        active=act,
        temperature=temp,
        radius=r,
        mass=jnp.where(act, pla.density * jnp.pi * r**2 * l, 0.0),
        n_active=jnp.int32(n_active),
        nozzle=s.start + n_active * l * u,
        holding=jnp.bool_(False),
    )
    theta, jact, inertia, t_j = _joint_geometry(sim, s)
    clamp = jnp.where(idx == 0, 2.0, 1.0)
    k = jnp.where(jact, clamp * pla.modulus(t_j) * inertia / l, 0.0)
    return s.replace(rest_angle=jnp.where(jact, theta, 0.0), stiffness=k)


def _poses(state: FilamentState):
    q = state.data.qpos.reshape(-1, 3)
    return q[:, 0], q[:, 1], q[:, 2]


def segment_ends(state: FilamentState, half_length: float):
    """(N,2) start points and (N,2) end points of every segment (world, m)."""
    x, z, a = _poses(state)
    d = jnp.stack([jnp.cos(a), jnp.sin(a)], -1) * half_length
    c = jnp.stack([x, z], -1)
    return c - d, c + d


def centre_line(sim: Filament, state: FilamentState) -> jax.Array:
    """(N+1, 2) centre-line nodes in metres: node 0 on the bed, node k = end of segment k-1.

    Nodes of inactive segments repeat the last active node (zero-length, masked segments).
    """
    _, e = segment_ends(state, sim.cfg.segment_length / 2)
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


def _joint_geometry(sim: Filament, state: FilamentState):
    """Per bend tendon j: current relative angle (rad), active flag, I (m^4) and temperature."""
    _, _, a = _poses(state)
    theta = jnp.concatenate([a[:1], a[1:] - a[:-1]])
    active = state.active  # tendon j needs segment j (and j-1, which is active whenever j is)
    r4 = state.radius**4
    r4_j = jnp.concatenate([r4[:1], 0.5 * (r4[1:] + r4[:-1])])
    t_j = jnp.concatenate([state.temperature[:1], 0.5 * (state.temperature[1:] + state.temperature[:-1])])
    return theta, active, jnp.pi * r4_j / 4.0, t_j


def _refsafe(m: mjx.Model, eq_active, dt):
    """MuJoCo's refsafe, timeconst >= 2 dt (s), as MJX applies it, but only to active equality
    rows: inactive rows keep the model's constant solref, so no derivative reaches dt through the
    rows MJX masks (see `build`). Contacts: both geoms share one solref, so clamping each geom's
    timeconst equals clamping the mixed one."""
    tc_eq = m.eq_solref[:, 0]
    tc_eq = jnp.where(eq_active, jnp.maximum(tc_eq, 2.0 * dt), tc_eq)
    tc_geom = jnp.maximum(m.geom_solref[:, 0], 2.0 * dt)
    return m.eq_solref.at[:, 0].set(tc_eq), m.geom_solref.at[:, 0].set(tc_geom)


def _substep(sim: Filament, pla: PLA, state: FilamentState, p_new, dt, extruding, hold):
    """One physics substep of length dt (s): nozzle to p_new (m), emit, cool, material law, MJX."""
    cfg = sim.cfg
    n, l = cfg.n_segments, cfg.segment_length
    idx = jnp.arange(n)

    # --- extrusion: mass leaves the nozzle at ve; a segment is emitted per l of nozzle travel
    travel = safe_norm(p_new - state.nozzle)
    dm = jnp.where(extruding, pla.density * pla.nozzle_area * pla.extrusion_speed * dt, 0.0)
    path = state.path_since_emit + jnp.where(extruding, travel, 0.0)
    pending = state.mass_pending + dm
    due = extruding & (path >= l)
    emit = due & (state.n_active < n)
    k = jnp.minimum(state.n_active, n - 1)
    _, ends = segment_ends(state, l / 2)
    p0 = jnp.where(state.n_active > 0, ends[jnp.maximum(state.n_active - 1, 0)], state.start)
    chord = p_new - p0
    dist = safe_norm(chord)
    u = jnp.where(dist > 1e-9, chord / jnp.maximum(dist, 1e-9), jnp.array([0.0, 1.0]))
    _, _, a = _poses(state)
    ang = jnp.arctan2(u[1], u[0])
    prev = jnp.where(state.n_active > 0, a[jnp.maximum(state.n_active - 1, 0)], ang)
    ang = prev + _wrap(ang - prev)
    centre = p0 + u * (l / 2)
    new = emit & (idx == k)
    q = state.data.qpos.reshape(n, 3)
    q = jnp.where(new[:, None], jnp.stack([centre[0], centre[1], ang])[None], q)
    qvel = jnp.where(jnp.repeat(new, 3), 0.0, state.data.qvel)
    seg_mass = jnp.where(new, pending, state.mass)
    radius = jnp.where(new, jnp.sqrt(jnp.maximum(pending, 1e-15) / (pla.density * jnp.pi * l)), state.radius)
    temperature = jnp.where(new, pla.t_extrude, state.temperature)
    birth = jnp.where(new, state.time, state.birth_time)
    active = state.active | new
    n_active = state.n_active + emit.astype(jnp.int32)
    path = jnp.where(due, path - l, path)
    pending = jnp.where(emit, 0.0, pending)
    hold_pt = p0 + u * l  # the nozzle holds the new end where it was extruded
    state = state.replace(
        data=state.data.replace(qpos=q.reshape(-1), qvel=qvel),
        active=active, radius=radius, mass=seg_mass, n_active=n_active, birth_time=birth,
        overflow=state.overflow + (due & ~emit).astype(jnp.int32),
    )

    # --- cooling: exact Newton step per segment, tau = rho c r / (2h)
    tau = pla.cooling_time(state.radius)
    temperature = jnp.where(
        active & ~new, pla.t_air + (temperature - pla.t_air) * jnp.exp(-dt / tau), temperature
    )
    state = state.replace(temperature=temperature)

    # --- material law (Maxwell element with setting on stiffening), per bend tendon
    theta, jact, inertia, t_j = _joint_geometry(sim, state)
    clamp = jnp.where(idx == 0, 2.0, 1.0)  # the base joint represents half a segment
    k_new = clamp * pla.modulus(t_j) * inertia / l
    b_visc = clamp * 3.0 * pla.viscosity(t_j) * inertia / l
    fresh = new | ~state.active  # no stress at birth
    rest = jnp.where(new, theta, state.rest_angle)
    k_old = jnp.where(fresh, k_new, state.stiffness)
    e = (theta - rest) * jnp.minimum(1.0, k_old / k_new) * jnp.exp(-dt * k_new / b_visc)
    rest = jnp.where(jact, theta - e, 0.0)
    k_new = jnp.where(jact, k_new, 0.0)

    # --- constraints: bed pin, neighbour connects, nozzle hold of the newest end
    m = sim.mjx_model
    last = n_active - 1
    hold_on = hold & (n_active > 0)
    eq_active = jnp.concatenate([
        (n_active > 0)[None],
        idx[1:] < n_active,
        hold_on & (idx == last),
    ])
    hold_world = jnp.where(emit, hold_pt, state.hold_point)
    eq_data = m.eq_data
    eq_data = eq_data.at[0, 3:6].set(jnp.array([state.start[0], 0.0, state.start[1]]))
    eq_data = eq_data.at[n:, 3:6].set(jnp.array([hold_world[0], 0.0, hold_world[1]])[None])
    # numerical rotational inertia: keeps the explicit spring + constraint solve stable at dt
    # (omega dt <= ~1.4); quasi-static results do not depend on inertia (see module docstring).
    k_dof = k_new + jnp.concatenate([k_new[1:], jnp.zeros(1)])
    armature = m.dof_armature.at[2::3].set(cfg.armature_factor * dt**2 * k_dof)
    eq_solref, geom_solref = _refsafe(m, eq_active, dt)
    m = m.replace(
        eq_solref=eq_solref,
        geom_solref=geom_solref,
        dof_armature=armature,
        tendon_stiffness=k_new,
        tendon_damping=k_new * cfg.tau_num,
        tendon_lengthspring=jnp.stack([rest, rest], -1),
        eq_data=eq_data,
        opt=m.opt.replace(timestep=dt),
    )
    weight = jnp.where(active, state.mass * pla.gravity, 0.0)
    xfrc = jnp.zeros((n + 1, 6)).at[1:, 2].set(-weight)
    d = state.data.replace(eq_active=eq_active, xfrc_applied=xfrc)
    d = chain_solver.physics_step(cfg.solver)(m, d)

    state = state.replace(data=d, rest_angle=rest, stiffness=k_new, hold_point=hold_world)
    s2, e2 = segment_ends(state, l / 2)
    gaps = safe_norm(s2[1:] - e2[:-1])
    gap = jnp.max(jnp.where(idx[1:] < n_active, gaps, 0.0))
    return state.replace(
        nozzle=p_new.astype(jnp.float32),
        path_since_emit=path,
        mass_pending=pending,
        extruded_mass=state.extruded_mass + dm,
        time=state.time + dt,
        holding=hold_on,
        max_gap=jnp.maximum(state.max_gap, gap),
    )


@struct.dataclass
class Schedule:
    """K physics substeps to run: nozzle position at the end of each (points (K, 2), m), its
    length (dt (K,), s), and whether the nozzle extrudes and holds the newest end (bool (K,)).
    A whole print (moves, then the settle) is one schedule, so it runs as one `lax.scan` over a
    single traced substep: one compiled physics body per program, forward and backward."""

    points: jax.Array
    dt: jax.Array
    extruding: jax.Array
    hold: jax.Array


def move_schedule(sim: Filament, p0, command) -> Schedule:
    """The substeps of one control step from nozzle position p0 (m): a straight line to
    command[:2] (m) at speed command[2] (m/s, floored at 1e-6), lasting |dp| / v seconds split
    into `sim.cfg.substeps` equal substeps, extruding and holding."""
    command = jnp.asarray(command, jnp.float32)
    target, v = command[:2], jnp.maximum(command[2], 1e-6)
    ks = sim.cfg.substeps
    dt = safe_norm(target - p0) / v / ks
    fr = jnp.arange(1, ks + 1, dtype=jnp.float32) / ks
    on = jnp.ones(ks, bool)
    return Schedule(p0[None] + fr[:, None] * (target - p0)[None], jnp.full(ks, dt), on, on)


def settle_schedule(sim: Filament, nozzle, duration: float, substeps: int | None = None) -> Schedule:
    """End of print: extrusion stops, the nozzle (at `nozzle`, m) lets go, for `duration` s (a
    static float) in `substeps` equal substeps (default ceil(duration / dt_max))."""
    ks = substeps or max(1, int(np.ceil(float(duration) / sim.cfg.dt_max)))
    off = jnp.zeros(ks, bool)
    dt = jnp.full(ks, jnp.asarray(duration, jnp.float32) / ks)
    return Schedule(jnp.broadcast_to(jnp.asarray(nozzle, jnp.float32), (ks, 2)), dt, off, off)


def path_schedule(sim: Filament, p0, commands, settle_s: float = 0.0, settle_substeps: int | None = None) -> Schedule:
    """The substeps of a sequence of commands (n, 3) from nozzle position p0 (m), each move
    starting where the previous one ends, then `settle_s` seconds of settle (a static float) in
    `settle_substeps` substeps (default ceil(settle_s / dt_max))."""
    commands = jnp.asarray(commands, jnp.float32)
    if commands.ndim != 2 or commands.shape[1] != 3:
        raise ValueError(f"commands must be (n, 3) rows of target x, z (m) and speed (m/s), got {commands.shape}")
    p0 = jnp.asarray(p0, jnp.float32)
    parts = []
    if commands.shape[0]:
        starts = jnp.concatenate([p0[None], commands[:-1, :2]], 0)
        moves = jax.vmap(lambda a, c: move_schedule(sim, a, c))(starts, commands)
        parts.append(jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), moves))
    if settle_s > 0:
        end = commands[-1, :2] if commands.shape[0] else p0
        parts.append(settle_schedule(sim, end, settle_s, settle_substeps))
    if not parts:
        return Schedule(jnp.zeros((0, 2)), jnp.zeros(0), jnp.zeros(0, bool), jnp.zeros(0, bool))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x, 0), *parts)


def run_schedule(sim: Filament, pla: PLA, state: FilamentState, schedule: Schedule, observe=None):
    """Run the substeps of `schedule` with one `lax.scan`. Sets `dt_exceeded` when any substep
    is longer than dt_max. Returns the state, and `observe(state)` after every substep (stacked
    on a leading axis of length K) when `observe` is given (else None)."""
    too_long = jnp.any(schedule.dt > sim.cfg.dt_max * 1.0001)

    def body(s, x):
        s = _substep(sim, pla, s, x.points, x.dt, x.extruding, x.hold)
        return s, None if observe is None else observe(s)

    state, trace = jax.lax.scan(body, state, schedule)
    return state.replace(dt_exceeded=state.dt_exceeded | too_long), trace


def step(sim: Filament, pla: PLA, state: FilamentState, command) -> FilamentState:
    """One control step: the nozzle moves in a straight line to command[:2] (m) at speed
    command[2] (m/s) while extruding at pla.extrusion_speed; the step lasts |dp| / v seconds
    split into `substeps` equal substeps. Commands must already be inside the workspace and
    speed limits (the env clips and reports clipping); v is floored at 1e-6 m/s here.
    """
    return run_schedule(sim, pla, state, move_schedule(sim, state.nozzle, command))[0]


def settle(sim: Filament, pla: PLA, state: FilamentState, duration: float, substeps: int | None = None):
    """End of print: extrusion stops, the nozzle lets go, the strand cools for `duration` s
    (a static float). Substeps default to ceil(duration / dt_max)."""
    return run_schedule(sim, pla, state, settle_schedule(sim, state.nozzle, duration, substeps))[0]


def print_path(sim: Filament, pla: PLA, state: FilamentState, commands, settle_s: float = 0.0,
               settle_substeps: int | None = None):
    """Run a whole sequence of commands (n, 3), then settle `settle_s` s (static) in
    `settle_substeps` substeps, as one schedule (one scan over all substeps; each move starts at
    the previous command's target). Returns the state."""
    sched = path_schedule(sim, state.nozzle, commands, settle_s, settle_substeps)
    return run_schedule(sim, pla, state, sched)[0]
