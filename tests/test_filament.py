"""Validation of the MJX strand model against theory plus API checks;
tests 1, 7 and 9's dt study are in test_filament_numerics.py (split so that the two halves run
on two workers).

Compiled programs are shared through module-scoped fixtures; the simulator is passed as a jit
argument so builds that differ only in numbers (mass scale, material) reuse one compile.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filament_prints import CFG, L_SEG, N, line_commands
from filament_prints import print_and_settle as _print

from fp_jax import sim as F


@pytest.fixture(scope="module")
def sim():
    return F.build(CFG)


@pytest.fixture(scope="module")
def lean_prints(sim):
    """Leaning line (0,0)->(8,22) mm with feedforward moves at 4 speeds, still air and fan."""
    out = {}
    p, _ = line_commands((0.008, 0.022), 0.0)
    for h in (120.0, 250.0):
        for ve in (0.004, 0.008, 0.012, 0.016):
            pla = F.PLA(extrusion_speed=ve, h_conv=h)
            _, cmds = line_commands((0.008, 0.022), ve)
            out[(h, ve)] = jax.device_get(_print(sim, pla, p[0], cmds, 3.0))
    return p, out


def line_deviation(nodes, p0, p1):
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    rel = nodes - p0
    return rel[:, 0] * d[1] - rel[:, 1] * d[0]  # > 0: below/right of the line (sag side)


def test_state_api_shapes(sim):
    pla = F.PLA()
    s = F.init(sim, pla, jnp.zeros(2))
    nodes = F.centre_line(sim, s)
    chex.assert_shape(nodes, (N + 1, 2))
    chex.assert_type(nodes, jnp.float32)
    chex.assert_shape(F.segment_mask(s), (N,))
    assert not bool(F.segment_mask(s).any())


def test_path_schedule_is_the_moves_then_the_settle(sim):
    """A print's schedule: `substeps` equal substeps per move along the straight line from the
    previous target at |dp| / v, then the settle (nozzle still, not extruding, not holding)."""
    _, cmds = line_commands((0.004, 0.01), 0.008, n=3)
    sched = jax.jit(lambda c: F.path_schedule(sim, jnp.zeros(2), c, 0.1))(cmds)
    ks, n_settle = CFG.substeps, int(np.ceil(0.1 / CFG.dt_max))
    chex.assert_shape(sched.points, (3 * ks + n_settle, 2))
    chex.assert_shape((sched.dt, sched.extruding, sched.hold), (3 * ks + n_settle,))
    chex.assert_type((sched.points, sched.dt, sched.extruding), (jnp.float32, jnp.float32, bool))
    step_len = np.linalg.norm(cmds[0, :2]) / 0.008 / ks  # s; all moves are the same length
    np.testing.assert_allclose(np.asarray(sched.dt[: 3 * ks]), step_len, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(sched.points[ks - 1 :: ks][:3]), cmds[:, :2], atol=1e-7)
    np.testing.assert_allclose(np.asarray(sched.points[3 * ks :]), np.broadcast_to(cmds[-1, :2], (n_settle, 2)))
    assert bool(sched.extruding[: 3 * ks].all() and sched.hold[: 3 * ks].all())
    assert not bool(sched.extruding[3 * ks :].any() or sched.hold[3 * ks :].any())
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        F.path_schedule(sim, jnp.zeros(2), cmds[:, :2])


def test_cooling_matches_newton_law(sim, lean_prints):
    """Test 2: with a fixed h (h_conv), every segment's temperature follows
    T_air + (T_ex - T_air) exp(-age / tau), tau = rho c r / (2 h), from the mean extrusion time of
    its material (the published correlations for h are tested in test_validation.py)."""
    _, out = lean_prints
    rho, c, h, t_air, t_ex = 1240.0, 1800.0, 120.0, 25.0, 210.0  # the PLA defaults and this print's h
    s_end, s_set = out[(120.0, 0.008)]
    for s in (s_end, s_set):
        act = np.asarray(s.active)
        age = float(s.time) - np.asarray(s.birth_time)[act]
        tau = rho * c * np.asarray(s.radius)[act] / (2.0 * h)
        theory = t_air + (t_ex - t_air) * np.exp(-age / tau)
        rel = np.abs(np.asarray(s.temperature)[act] - theory) / (theory - t_air)
        assert rel.max() < 0.01, rel.max()


@pytest.mark.parametrize("speed_ratio", [0.5, 1.0, 2.0])
def test_mass_conservation_and_drawing(sim, speed_ratio):
    """Tests 3 and 6: extruded mass = rho A ve t (1%); every segment's volume is conserved as it
    stretches (rho pi r^2 L = m); its cross-section at emission is A ve / v; with a fixed h a thin
    segment's cooling time scales as its radius. The slow print (4 mm/s, 2.5 mm moves) gets the
    substeps that keep dt <= dt_max."""
    ve = 0.008
    pla = F.PLA(extrusion_speed=ve, h_conv=150.0)
    p, cmds = line_commands((0.0, 0.02), ve * speed_ratio)
    if speed_ratio < 1:
        sim = F.build(F.SimConfig(**{**CFG.__dict__, "substeps": int(CFG.substeps / speed_ratio)}))
    s, _ = jax.device_get(_print(sim, pla, p[0], cmds, 0.0))
    assert not bool(s.dt_exceeded)
    expected = pla.density * float(pla.nozzle_area) * ve * float(s.time)
    in_strand = float(np.sum(s.mass) + s.mass_pending)
    assert abs(in_strand - expected) / expected < 0.01
    act = np.asarray(s.active)
    length = np.asarray(F.segment_lengths(s))[act]
    geometric = pla.density * np.pi * np.asarray(s.radius)[act] ** 2 * length
    np.testing.assert_allclose(geometric, np.asarray(s.mass)[act], rtol=1e-4)
    area_ratio = np.asarray(s.mass)[act] / (pla.density * np.asarray(s.length0)[act]) / float(pla.nozzle_area)
    np.testing.assert_allclose(area_ratio, 1.0 / speed_ratio, rtol=0.02)
    # the first segment spans the bed point to the nozzle (at least a segment's travel, at most a
    # substep's more); every later one is cut off the gripped tip at exactly one segment length
    assert L_SEG <= float(s.length0[0]) < 1.02 * L_SEG
    np.testing.assert_allclose(np.asarray(s.length0)[act][1:], L_SEG, rtol=1e-6)
    tau_ratio = np.asarray(pla.cooling_time(np.asarray(s.radius)[act])) / float(pla.cooling_time(pla.nozzle_radius))
    np.testing.assert_allclose(tau_ratio, np.sqrt(1.0 / speed_ratio), rtol=0.02)
    assert float(s.max_gap) < 0.01 * L_SEG


def test_drawn_strand_solidifies_sooner(sim):
    """Test 6: faster than ve gives a thinner strand that cools faster (air-speed cooling): the
    cooling time the simulated temperatures imply, -age / ln((T - T_air) / (T_ex - T_air)), is
    shorter for segment 0 of the drawn strand."""
    ve = 0.008
    pla = F.PLA(extrusion_speed=ve)
    res = {}
    for ratio in (1.0, 2.0):
        p, cmds = line_commands((0.0, 0.02), ve * ratio)
        s, _ = jax.device_get(_print(sim, pla, p[0], cmds, 0.0))
        age = float(s.time) - float(s.birth_time[0])
        frac = (float(s.temperature[0]) - pla.t_air) / (pla.t_extrude - pla.t_air)
        res[ratio] = (float(s.radius[0]), -age / np.log(frac))
    assert res[2.0][0] < 0.75 * res[1.0][0]
    assert res[2.0][1] < 0.75 * res[1.0][1], res


def test_straight_up_stays_on_line(sim):
    """Test 4: printing straight up at v = ve stays on the line (error below the strand radius)."""
    pla = F.PLA(extrusion_speed=0.008)
    p, cmds = line_commands((0.0, 0.024), 0.008)
    s_end, s_set = jax.device_get(_print(sim, pla, p[0], cmds, 3.0))
    for s in (s_end, s_set):
        nodes = np.asarray(F.centre_line(sim, s))
        assert np.abs(nodes[:, 0]).max() < pla.nozzle_radius
        assert np.isfinite(nodes).all()
    tip = np.asarray(F.centre_line(sim, s_end))[-1]
    assert np.linalg.norm(tip - np.asarray(s_end.nozzle)) < L_SEG + pla.nozzle_radius


def test_speed_accuracy_tradeoff_and_fan(sim, lean_prints):
    """Test 5: sag of a leaning line grows monotonically with print speed; a fan reduces it."""
    p, out = lean_prints
    speeds = (0.004, 0.008, 0.012, 0.016)
    sag = {}
    for h in (120.0, 250.0):
        sag[h] = []
        for ve in speeds:
            _, s_set = out[(h, ve)]
            nodes = np.asarray(F.centre_line(sim, s_set))[: int(s_set.n_active) + 1]
            sag[h].append(float(np.mean(line_deviation(nodes, p[0], p[-1]))))
            assert float(s_set.max_gap) < 0.01 * L_SEG  # test 9: connected at every step
    assert np.all(np.diff(sag[250.0]) > 0), sag
    assert sag[250.0][-1] > 4 * sag[250.0][0], sag
    assert all(f < s for f, s in zip(sag[250.0], sag[120.0])), sag


def test_inactive_segments_do_not_matter(sim):
    """Test 8: the same print with N and 2N pre-allocated segments gives the same strand."""
    sim2 = F.build(F.SimConfig(n_segments=2 * N, segment_length=L_SEG, substeps=CFG.substeps, dt_max=CFG.dt_max))
    pla = F.PLA(extrusion_speed=0.012)
    p, cmds = line_commands((0.008, 0.022), 0.012)
    a = jax.device_get(_print(sim, pla, p[0], cmds, 1.0))[1]
    b = jax.device_get(_print(sim2, pla, p[0], cmds, 1.0))[1]
    assert int(a.n_active) == int(b.n_active)
    na = int(a.n_active) + 1
    np.testing.assert_allclose(
        np.asarray(F.centre_line(sim, a))[:na], np.asarray(F.centre_line(sim2, b))[:na], atol=2e-6
    )


def test_mass_scale_does_not_change_result(sim):
    """The numerical mass scale changes inertia only: results agree within 1% of strand length."""
    sim_b = F.build(F.SimConfig(**{**CFG.__dict__, "mass_scale": 3 * CFG.mass_scale}))
    pla = F.PLA(extrusion_speed=0.012)
    p, cmds = line_commands((0.008, 0.022), 0.012)
    a = jax.device_get(_print(sim, pla, p[0], cmds, 3.0))[1]
    b = jax.device_get(_print(sim_b, pla, p[0], cmds, 3.0))[1]
    length = int(a.n_active) * L_SEG
    diff = np.abs(np.asarray(F.centre_line(sim, a)) - np.asarray(F.centre_line(sim_b, b))).max()
    assert diff < 0.01 * length, diff / length
