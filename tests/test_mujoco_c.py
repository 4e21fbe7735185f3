"""C MuJoCo port of the strand model (fp_jax.sim.mujoco_c) against the MJX model, plus behaviour checks.

Tolerance of the MJX comparison: the two runs share MJCF, parameters and equations (the gripping
tip and its bead, the axial Maxwell element, air-speed cooling, a dwell and a release delay are all
in this print) but not the arithmetic (float32 MJX vs float64 C) nor the constraint solver
implementation (MJX's vs C MuJoCo's Newton + line search, 1 iteration each). Measured on this
short print (N=12, 2 mm segments, 4 moves with a 0.2 s dwell, then 0.5 s of settle holding the tip
for 0.2 s): max centre-line node difference 0.0025 mm while printing and 0.023 mm after the
settle, temperatures within 2e-3 K, radii within 2e-5 relative, axial strains (up to 0.4 %) within
3e-5 (2-core CPU). The test allows 0.05 mm
(0.2 px of the 4 px/mm camera): well below what the camera resolves, and far below the physics
the test would catch if it drifted (see `test_cooling_changes_sag`).
"""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax import sim as F
from fp_jax.sim import mujoco_c as C

CFG = F.SimConfig(n_segments=12, segment_length=2e-3, substeps=100)
PLA = F.PLA(extrusion_speed=0.01)
CMDS = np.array(
    [[0.002, 0.004, 0.01], [0.003, 0.008, 0.01], [0.005, 0.012, 0.01], [0.006, 0.016, 0.012]], np.float32
)
SETTLE_S = 0.5
RELEASE_S = 0.2  # the nozzle holds the tip this long after the last move
DWELL_S = 0.2  # after the second move, in DWELL_SUBSTEPS substeps
DWELL_SUBSTEPS = 80
NODE_TOL_M = 5e-5


@jax.jit
def _mjx_print(sim, pla, cmds):
    """The C twin's print (two moves, the dwell, two moves, the settle) as ONE schedule, so the
    program holds one traced substep; returns (state after the last move, state after the settle)."""
    p0 = jnp.zeros(2)
    printing = F.concat(F.path_schedule(sim, p0, cmds[:2]), F.dwell_schedule(sim, cmds[1, :2], DWELL_S, DWELL_SUBSTEPS),
                        F.path_schedule(sim, cmds[1, :2], cmds[2:]))
    sched = F.concat(printing, F.settle_schedule(sim, cmds[-1, :2], SETTLE_S, release_s=RELEASE_S))
    s_set, states = F.run_schedule(sim, pla, F.init(sim, pla, p0), sched, observe=lambda st: st)
    return jax.tree_util.tree_map(lambda x: x[printing.dt.shape[0] - 1], states), s_set


@pytest.fixture(scope="module")
def runs():
    sim = F.build(CFG, PLA)
    m_end, m_set = jax.device_get(_mjx_print(sim, PLA, jnp.asarray(CMDS)))
    c = C.CFilament(CFG, PLA, (0.0, 0.0))
    c.print_path(CMDS[:2])
    c.dwell(DWELL_S, DWELL_SUBSTEPS)
    c.print_path(CMDS[2:])
    c_end = {k: np.copy(getattr(c, k)) for k in ("active", "radius", "temperature", "mass", "hold_point", "strain",
                                                  "tension")}
    c_end["nodes"] = c.centre_line()
    c_end["holding"] = c.holding
    c.settle(SETTLE_S, release_s=RELEASE_S)
    return sim, (m_end, m_set), c_end, c


def test_matches_mjx_while_printing(runs):
    sim, (m_end, _), c_end, _ = runs
    nodes_m = np.asarray(F.centre_line(sim, m_end))
    assert int(m_end.n_active) == int(c_end["active"].sum()) == 8
    np.testing.assert_array_equal(np.asarray(m_end.active), c_end["active"])
    assert bool(m_end.holding) and c_end["holding"]
    err = np.max(np.abs(nodes_m - c_end["nodes"]))
    assert err < NODE_TOL_M, f"centre lines differ by {err * 1e3:.3f} mm while printing"
    np.testing.assert_allclose(np.asarray(m_end.radius), c_end["radius"], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(m_end.temperature), c_end["temperature"], atol=1e-2)
    np.testing.assert_allclose(np.asarray(m_end.hold_point), c_end["hold_point"], atol=1e-6)
    # the axial element: the segments stretch under tension, the same in both
    assert np.abs(c_end["strain"]).max() > 1e-5
    np.testing.assert_allclose(np.asarray(m_end.strain), c_end["strain"], atol=0.05 * np.abs(c_end["strain"]).max())
    np.testing.assert_allclose(np.asarray(m_end.tension), c_end["tension"], atol=0.02 * np.abs(c_end["tension"]).max())


def test_matches_mjx_after_settle(runs):
    sim, (_, m_set), _, c = runs
    nodes_m = np.asarray(F.centre_line(sim, m_set))
    err = np.max(np.abs(nodes_m - c.centre_line()))
    assert err < NODE_TOL_M, f"centre lines differ by {err * 1e3:.3f} mm after settling"
    assert not bool(m_set.holding) and not c.holding
    np.testing.assert_allclose(float(m_set.extruded_mass), c.extruded_mass, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(m_set.mass), c.mass, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(np.asarray(m_set.temperature), c.temperature, atol=1e-2)
    np.testing.assert_allclose(float(m_set.time), c.time, rtol=1e-5)
    assert int(m_set.overflow) == c.overflow == 0
    assert bool(m_set.dt_exceeded) == bool(c.dt_exceeded)
    # the strand has cooled and set: it did not fall onto the bed or blow up
    assert np.all(np.isfinite(c.centre_line()))
    assert c.centre_line()[c.n_active, 1] > 0.012


def test_mass_conserved_and_counted(runs):
    *_, c = runs
    assert c.substeps_done == len(CMDS) * CFG.substeps + DWELL_SUBSTEPS + int(np.ceil(SETTLE_S / CFG.dt_max))
    np.testing.assert_allclose(c.mass[c.active].sum() + c.mass_pending, c.extruded_mass, rtol=1e-9)
    expected = PLA.density * np.pi * PLA.nozzle_radius**2 * PLA.extrusion_speed * (c.time - SETTLE_S - DWELL_S)
    np.testing.assert_allclose(c.extruded_mass, expected, rtol=1e-6)


def test_move_runs_its_own_count_as_sim_move():
    """`CFilament.move`: ceil(duration / dt_max) substeps of its own (the count `sim.move_substeps`
    gives, within the budget), the same strand as `step` on a budget of that count; a move longer
    than the budget keeps the budget and sets dt_exceeded."""
    ve = PLA.extrusion_speed
    cmd = np.array([0.9e-3, 1.2e-3, ve])  # 1.5 mm at ve: 0.15 s, 60 substeps at dt_max
    k = int(F.move_substeps(F.build(CFG, PLA), jnp.zeros(2), jnp.asarray(cmd, jnp.float32)))
    assert k == 60 < CFG.substeps
    own = C.CFilament(CFG, PLA, (0.0, 0.0))
    own.move(cmd)
    ref = C.CFilament(F.SimConfig(**{**CFG.__dict__, "substeps": k}), PLA, (0.0, 0.0))
    ref.step(cmd)
    assert own.substeps_done == ref.substeps_done == k and not own.dt_exceeded
    np.testing.assert_array_equal(own.centre_line(), ref.centre_line())
    np.testing.assert_array_equal(own.temperature, ref.temperature)
    assert own.time == pytest.approx(0.15, rel=1e-12)
    long = C.CFilament(CFG, PLA, (0.0, 0.0))
    long.move(np.array([0.0, 4e-3, ve / 2]))  # 0.8 s: 320 substeps needed, the budget is 100
    assert long.substeps_done == CFG.substeps and long.dt_exceeded


def test_to_filament_state_roundtrip(runs):
    sim, _, _, c = runs
    like = F.init(sim, PLA, jnp.zeros(2))
    fs = c.to_filament_state(like)
    chex.assert_trees_all_equal_shapes_and_dtypes(fs, like)
    nodes = jax.jit(F.centre_line)(sim, fs)
    chex.assert_shape(nodes, (CFG.n_segments + 1, 2))
    np.testing.assert_allclose(np.asarray(nodes), c.centre_line(), atol=1e-6)
    with pytest.raises(ValueError, match="segments"):
        c.to_filament_state(F.init(F.build(F.SimConfig(n_segments=5)), PLA, jnp.zeros(2)))


def test_cooling_changes_sag():
    """Slower cooling (still air) leaves the strand soft for longer: after the nozzle lets go it
    moves much further from the commanded end point than with a fan (C model on its own)."""
    k = np.arange(1, 5)
    cmds = np.stack([0.004 * k, 0.004 * k, np.full(4, 0.01)], -1)  # 45 degrees: gravity bends it
    # the soft strand's fold in still air needs a finer step than CFG's 5.7 ms to converge: the
    # still-air end point at 100 / 200 / 400 / 800 substeps a move: 5.0 / 17 / 11.0 / 10.8 mm
    cfg = dataclasses.replace(CFG, substeps=400)
    dev = {}
    for h in (30.0, 250.0):
        c = C.CFilament(cfg, F.PLA(extrusion_speed=0.01, h_conv=h), (0.0, 0.0))
        c.print_path(cmds, settle_s=SETTLE_S)
        dev[h] = np.linalg.norm(c.centre_line()[c.n_active] - cmds[-1, :2])
        assert np.all(c.temperature[c.active] < F.PLA().t_extrude)
    # measured: 11.0 mm (still air, the soft strand folds over) vs 2.4 mm (fan)
    assert dev[30.0] > 3 * dev[250.0] and dev[250.0] > 10 * NODE_TOL_M, dev


def test_overflow_when_strand_is_full():
    cfg = F.SimConfig(n_segments=3, segment_length=2e-3, substeps=50)
    c = C.CFilament(cfg, PLA, (0.0, 0.0))
    c.step([0.0, 0.012, 0.01])  # 12 mm of travel: 3 segments fit, the rest overflows
    assert c.n_active == 3 and c.overflow >= 2
    # every millimetre of travel is in a segment, counted as overflow, or in the bead
    laid = c.length0.sum() + c.overflow * cfg.segment_length + c.path_since_emit
    assert laid == pytest.approx(0.012, rel=1e-9)


def test_bad_input_raises():
    c = C.CFilament(F.SimConfig(n_segments=3, substeps=5), PLA)
    with pytest.raises(ValueError, match="finite"):
        c.step([0.0, np.nan, 0.01])
    with pytest.raises(ValueError, match="3 finite"):
        c.step([0.0, 0.01])
    with pytest.raises(ValueError, match="duration"):
        c.settle(0.0)
    with pytest.raises(ValueError, match="release_s"):
        c.settle(1.0, release_s=-1.0)
    with pytest.raises(ValueError, match="dwell"):
        c.dwell(float("nan"))
    with pytest.raises(ValueError, match="start_xz"):
        c.reset((0.0,))
    with pytest.raises(ValueError, match="scalar"):
        C.CFilament(F.SimConfig(n_segments=3), F.PLA(extrusion_speed=jnp.array([0.01, 0.02])))
    with pytest.raises(ValueError, match="n_segments"):
        C.CFilament(F.SimConfig(n_segments=1), PLA)


def test_instability_is_flagged_and_cleared_by_reset():
    """A blown-up state (here forced: absurd joint velocities) triggers MuJoCo's bad-state
    warning and reset of mjData; CFilament flags it for this print and counts it, reset clears
    the flag. (A real case: the semicircle env's N=46 strand, first move along the bed, second
    move up, 787 substeps, blows up in both MJX (NaN) and C; see the integration report.)"""
    c = C.CFilament(CFG, PLA)
    c.step(CMDS[0])
    assert not c.unstable and c.instabilities == 0
    c.data.qvel[:] = 1e30
    c.substep(c.nozzle, 1e-3, True, True)
    assert c.unstable and c.instabilities == 1
    assert np.all(np.isfinite(c.qpos))  # MuJoCo reset the state instead of propagating NaN
    c.reset((0.0, 0.0))
    assert not c.unstable and c.instabilities == 1
    c.print_path(CMDS[:2])
    assert not c.unstable and c.n_active == 4
