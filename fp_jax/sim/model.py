"""The strand's MuJoCo model: static settings (`SimConfig`), the MJCF of N capsule bodies in a
flat layout with `connect` constraints and bending tendons, and its compiled MJX form
(`Filament`)."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from fp_jax.sim.chain.tridiag import AUTO, METHODS
from fp_jax.sim.material import PLA, check

@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static (shape- and compile-relevant) settings of the strand simulator.

    n_segments: pre-allocated segments (static shape). segment_length: metres.
    substeps: physics substeps per control step (dt = step duration / substeps).
    dt_max: the largest allowed substep (s); `step` raises nothing inside jit but reports
    `dt_exceeded` in the state when a command is too slow/long for it.
    axial: the axial Maxwell element (viscous stretching of hot segments, `fp_jax.sim.strand`).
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
    solver: str = "chain"  # "mjx": mjx.step; "chain": fp_jax.sim.chain.step (block-tridiagonal, ~linear in N)
    tridiag: str = "auto"  # the chain solver's block solve: "pcr", "scan", "auto" (scan on a CPU, pcr on a GPU)
    axial: bool = True  # axial Maxwell element: segments stretch under tension (False: fixed lengths)


def mjcf(cfg: SimConfig, pla: PLA = PLA()) -> str:
    """The strand's MJCF: N capsule bodies in a flat layout, constraints and bending tendons."""
    n, l, r = cfg.n_segments, cfg.segment_length, float(pla.nozzle_radius)
    bed_z = -r if cfg.bed_z is None else cfg.bed_z
    m0 = float(pla.density) * np.pi * r**2 * l * cfg.mass_scale
    bodies, eqs, tendons = [], [], []
    # The constraint solve starts from the unconstrained accelerations, not from the last
    # substep's (warm start off): from a warm start the one Newton step is tiny and its line-search
    # length is ill-conditioned in float32 (its derivative scales as 1 / |step|), which makes
    # reverse-mode derivatives wrong by up to 400x in a substep; from the unconstrained start the
    # step is the whole constraint response, solved exactly where the active set holds.
    # Soft constraints: violation ~ (1 - d) timeconst^2 * load / mass. d = 0.99 is as stiff as
    # float32 Newton stays well conditioned. Constant impedance with a 10 m width: MJX evaluates
    # power(1 - |pos|/width, p) in a masked branch, whose gradient is NaN once |pos| > width.
    stiff = 'solref="0.01 1" solimp="0.99 0.99 10"'
    for i in range(n):
        # Segment 0 does not touch the bed: its first bead is bonded to the bed by the `bed` pin,
        # and a contact at the same end would fight the pin (a bead thicker than the nozzle sits
        # in the bed and is pushed out against it; one just touching toggles the contact), which
        # loads the neighbour connect and opens its gap. Its far end rests on segment 1's contact.
        contype = 0 if i == 0 else 1
        bodies.append(
            f'<body name="seg{i}"><joint name="x{i}" type="slide" axis="1 0 0"/>'
            f'<joint name="z{i}" type="slide" axis="0 0 1"/>'
            f'<joint name="a{i}" type="hinge" axis="0 -1 0"/>'
            f'<geom name="cap{i}" type="capsule" fromto="0 0 0 {l} 0 0" size="{r}" '
            f'mass="{m0}" contype="{contype}" conaffinity="0" {stiff} rgba="0.9 0.9 0.85 1"/></body>'
        )
    conn = 'solref="0.01 1" solimp="0.99 0.99 10"'
    eqs.append(f'<connect name="bed" body1="seg0" anchor="0 0 0" {conn}/>')
    for i in range(1, n):
        eqs.append(f'<connect name="c{i}" body1="seg{i-1}" body2="seg{i}" anchor="{l} 0 0" {conn}/>')
    for i in range(n):
        eqs.append(f'<connect name="hold{i}" body1="seg{i}" anchor="{l} 0 0" {conn}/>')
    tendons.append('<fixed name="bend0"><joint joint="a0" coef="1"/></fixed>')
    for i in range(1, n):
        tendons.append(
            f'<fixed name="bend{i}"><joint joint="a{i}" coef="1"/><joint joint="a{i-1}" coef="-1"/></fixed>'
        )
    return f"""<mujoco model="fp_jax_filament">
  <option timestep="{cfg.dt_max}" gravity="0 0 0" integrator="implicitfast" solver="Newton"
          iterations="{cfg.solver_iterations}" ls_iterations="{cfg.ls_iterations}">
    <flag warmstart="disable"/>
  </option>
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
    # connect anchors: a body's frame is at its segment's start, the segment along +x; neighbours
    # meet end-to-start; bed/hold world points (and lengths) are set at run time.
    m.eq_data[1:n, 0:3] = [l, 0, 0]
    m.eq_data[1:n, 3:6] = [0, 0, 0]
    m.eq_data[0, 0:3] = [0, 0, 0]
    m.eq_data[n:, 0:3] = [l, 0, 0]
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
    check(pla)
    if cfg.tridiag not in METHODS + (AUTO,):
        raise ValueError(f"SimConfig.tridiag must be one of {METHODS + (AUTO,)}, got {cfg.tridiag!r}")
    m = mj_model(cfg, pla)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_REFSAFE)
    return Filament(cfg=cfg, mjx_model=mjx.put_model(m))
