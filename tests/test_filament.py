"""Validation of the MJX strand model against theory (issue 2, tests 1-9) plus API checks.

Compiled programs are shared through module-scoped fixtures; the simulator is passed as a jit
argument so builds that differ only in numbers (mass scale, material) reuse one compile.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax import filament as F

N = 20
L_SEG = 1.5e-3
CFG = F.SimConfig(n_segments=N, segment_length=L_SEG, substeps=200)
N_STEPS = 8
SETTLE_SUBSTEPS = 1200  # 3 s at dt_max


def line_commands(end_xz, v, n=N_STEPS):
    p = np.stack([np.linspace(0, end_xz[0], n + 1), np.linspace(0, end_xz[1], n + 1)], -1)
    return p, np.concatenate([p[1:], np.full((n, 1), v)], -1).astype(np.float32)


@jax.jit
def _print(sim, pla, start, cmds, settle_s):
    """Print `cmds`, then settle for `settle_s` (traced; at most 3 s keeps dt <= dt_max)."""
    s_end = F.print_path(sim, pla, F.init(sim, pla, start), cmds)
    s_set = F.settle(sim, pla, s_end, settle_s, substeps=SETTLE_SUBSTEPS)
    return s_end, s_set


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


def test_cooling_matches_newton_law(sim, lean_prints):
    """Test 2: every segment's temperature follows T_air + (T_ex - T_air) exp(-age / tau(r))."""
    _, out = lean_prints
    pla = F.PLA(extrusion_speed=0.008, h_conv=120.0)
    s_end, s_set = out[(120.0, 0.008)]
    for s in (s_end, s_set):
        act = np.asarray(s.active)
        age = float(s.time) - np.asarray(s.birth_time)[act]
        tau = np.asarray(pla.cooling_time(np.asarray(s.radius)[act]))
        theory = pla.t_air + (pla.t_extrude - pla.t_air) * np.exp(-age / tau)
        rel = np.abs(np.asarray(s.temperature)[act] - theory) / (theory - pla.t_air)
        assert rel.max() < 0.01, rel.max()


@pytest.mark.parametrize("speed_ratio", [0.5, 1.0, 2.0])
def test_mass_conservation_and_drawing(sim, speed_ratio):
    """Tests 3 and 6: extruded mass = rho A ve t (1%); cross-section ~ A ve / v; thin cools faster."""
    ve = 0.008
    pla = F.PLA(extrusion_speed=ve)
    p, cmds = line_commands((0.0, 0.02), ve * speed_ratio)
    s, _ = jax.device_get(_print(sim, pla, p[0], cmds, 0.0))
    expected = pla.density * float(pla.nozzle_area) * ve * float(s.time)
    in_strand = float(np.sum(s.mass) + s.mass_pending)
    assert abs(in_strand - expected) / expected < 0.01
    act = np.asarray(s.active)
    geometric = pla.density * np.pi * np.asarray(s.radius)[act] ** 2 * L_SEG
    np.testing.assert_allclose(geometric, np.asarray(s.mass)[act], rtol=1e-4)
    area_ratio = (np.asarray(s.radius)[act] / pla.nozzle_radius) ** 2
    np.testing.assert_allclose(area_ratio, 1.0 / speed_ratio, rtol=0.02)
    tau_ratio = np.asarray(pla.cooling_time(np.asarray(s.radius)[act])) / float(pla.cooling_time(pla.nozzle_radius))
    np.testing.assert_allclose(tau_ratio, np.sqrt(1.0 / speed_ratio), rtol=0.02)
    assert float(s.max_gap) < 0.01 * L_SEG


def test_drawn_strand_solidifies_sooner(sim):
    """Test 6: faster than ve gives a thinner strand, colder at the same age (sets sooner)."""
    ve = 0.008
    pla = F.PLA(extrusion_speed=ve)
    res = {}
    for ratio in (1.0, 2.0):
        p, cmds = line_commands((0.0, 0.02), ve * ratio)
        s, _ = jax.device_get(_print(sim, pla, p[0], cmds, 0.0))
        res[ratio] = s
    r1 = float(np.asarray(res[1.0].radius)[0])
    r2 = float(np.asarray(res[2.0].radius)[0])
    assert r2 < 0.75 * r1
    # same age of segment 0 -> compare the Newton law at a common age, and time to reach 150 C
    t_set = lambda r: float(pla.cooling_time(r)) * np.log((pla.t_extrude - pla.t_air) / (150.0 - pla.t_air))
    assert t_set(r2) < 0.75 * t_set(r1)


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


def test_halving_dt_changes_little(sim):
    """Test 9 (second half): halving dt changes the final centre line by < 2% of its length."""
    fine = F.build(F.SimConfig(**{**CFG.__dict__, "substeps": 2 * CFG.substeps}))
    pla = F.PLA(extrusion_speed=0.012)
    p, cmds = line_commands((0.008, 0.022), 0.012)
    a = jax.device_get(_print(sim, pla, p[0], cmds, 3.0))[1]

    @jax.jit
    def fine_print(sim_, pla_, start, c, settle_s):
        s = F.print_path(sim_, pla_, F.init(sim_, pla_, start), c)
        return F.settle(sim_, pla_, s, settle_s, substeps=2 * SETTLE_SUBSTEPS)

    b = jax.device_get(fine_print(fine, pla, p[0], cmds, 3.0))
    length = int(a.n_active) * L_SEG
    diff = np.abs(np.asarray(F.centre_line(sim, a)) - np.asarray(F.centre_line(fine, b))).max()
    assert diff < 0.02 * length, diff / length
    assert float(b.max_gap) < 0.01 * L_SEG


def test_cold_cantilever_matches_beam_theory():
    """Test 1: a solid horizontal strand clamped at one end sags w L^4 / (8 E I) at the tip (5%)."""
    n = 40
    # statics do not depend on the (numerical) mass scale; a large one keeps the soft connect
    # constraints' shear compliance far below the bending sag being measured.
    # The bending damper (tau_num) is raised to damp the slow beam mode of the heavy model within
    # the settle time; neither mass nor damping enters the static deflection.
    cfg = F.SimConfig(n_segments=n, segment_length=L_SEG, substeps=100, mass_scale=1e4, tau_num=0.5)
    sim = F.build(cfg)
    pla = F.PLA()
    z0 = 0.02

    @jax.jit
    def run(sim_, pla_):
        s = F.straight_strand(sim_, pla_, jnp.array([0.0, z0]), 0.0, n, pla_.t_air)
        return F.settle(sim_, pla_, s, 4.0)

    s = run(sim, pla)
    tip = np.asarray(F.centre_line(sim, s))[-1]
    r = pla.nozzle_radius
    w = pla.density * pla.gravity * np.pi * r**2
    ei = float(pla.modulus(pla.t_air)) * np.pi * r**4 / 4
    length = n * L_SEG
    theory = w * length**4 / (8 * ei)
    sag = z0 - tip[1]
    assert abs(sag - theory) / theory < 0.05, (sag, theory)
    assert float(s.max_gap) < 0.01 * L_SEG


def test_no_nan_random_commands_large_n():
    """Test 7: no NaN/Inf for random commands inside workspace and speed limits, N = 200."""
    n = 200
    sim = F.build(F.SimConfig(n_segments=n, segment_length=1.0e-3, substeps=160))
    pla = F.PLA(extrusion_speed=0.01)
    rng = np.random.default_rng(0)
    # random moves of up to 3 mm inside the workspace at 0.75-1.5 ve (the env's limits), so
    # dt = |dp| / v / substeps stays <= dt_max
    steps = rng.uniform(-1.0, 1.0, (8, 2)) * np.array([0.003, 0.0015]) + np.array([0.0, 0.0015])
    pts = np.cumsum(steps, 0)
    v = rng.uniform(0.75, 1.5, (8, 1)) * pla.extrusion_speed
    cmds = np.concatenate([pts, v], -1).astype(np.float32)

    @jax.jit
    def run(sim_, pla_, c):
        s = F.print_path(sim_, pla_, F.init(sim_, pla_, jnp.zeros(2)), c)
        return F.settle(sim_, pla_, s, 0.4)  # s; long enough for the strand to fall onto the bed

    s = run(sim, pla, cmds)
    for leaf in jax.tree_util.tree_leaves(s):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.isfinite(leaf).all())
    assert int(s.n_active) > 10
    assert not bool(s.dt_exceeded)
