"""Strand-model validation that needs its own programs: a cold cantilever vs beam theory, no
NaN/Inf for random commands at N = 200, and the time-step study (halving dt changes the final
centre line little)."""

import jax
import jax.numpy as jnp
import numpy as np
from filament_prints import CFG, L_SEG, SETTLE_SUBSTEPS, line_commands
from filament_prints import print_and_settle as _print

from fp_jax import sim as F


def test_halving_dt_changes_little():
    """Test 9 (second half): halving dt changes the final centre line by < 2% of its length."""
    sim = F.build(CFG)
    fine = F.build(F.SimConfig(**{**CFG.__dict__, "substeps": 2 * CFG.substeps}))
    pla = F.PLA(extrusion_speed=0.012)
    p, cmds = line_commands((0.008, 0.022), 0.012)
    a = jax.device_get(_print(sim, pla, p[0], cmds, 3.0))[1]

    @jax.jit
    def fine_print(sim_, pla_, start, c):  # print and settle 3 s in one schedule (one scan)
        return F.print_path(sim_, pla_, F.init(sim_, pla_, start), c, 3.0, settle_substeps=2 * SETTLE_SUBSTEPS)

    b = jax.device_get(fine_print(fine, pla, p[0], cmds))
    length = int(a.n_active) * L_SEG
    diff = np.abs(np.asarray(F.centre_line(sim, a)) - np.asarray(F.centre_line(fine, b))).max()
    assert diff < 0.02 * length, diff / length
    assert float(b.max_gap) < 0.01 * L_SEG
    # nor do the segments: each one cut off the gripped tip is one segment length at any dt (the
    # first is placed towards the nozzle, the last took in the bead at the release)
    na = int(a.n_active)
    assert int(b.n_active) == na
    for s in (a, b):
        np.testing.assert_allclose(np.asarray(s.length0)[1 : na - 1], L_SEG, rtol=1e-6)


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
    def run(sim_, pla_, c):  # then a 0.4 s settle: long enough for the strand to fall onto the bed
        return F.print_path(sim_, pla_, F.init(sim_, pla_, jnp.zeros(2)), c, settle_s=0.4)

    s = run(sim, pla, cmds)
    for leaf in jax.tree_util.tree_leaves(s):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.isfinite(leaf).all())
    assert int(s.n_active) > 10
    assert not bool(s.dt_exceeded)


def test_hot_strand_stretches_at_the_trouton_rate():
    """Axial Maxwell element vs theory: a hot strand hanging from a pin (no cooling) carries, in
    segment i, the weight below its middle, N_i = rho g A (n - i - 1/2) l (statics), and stretches
    at d ln L / dt = N / (3 eta A) with A = V / L (Trouton's extensional viscosity 3 eta, volume
    conserved), plus the elastic N / (E A): ln(L / L0) = -ln(1 - N t / (3 eta A0)) + N / (E A0).
    Measured: within 0.2 % (2-core CPU). With the element off, lengths stay fixed."""
    n, t_end = 20, 1.0
    rho, g, r, eta, e_rubber = 1240.0, 9.81, 0.4e-3, 3.0e3, 1.0e6  # PLA defaults at 210 C
    a0 = np.pi * r**2
    tension = rho * g * a0 * (n - np.arange(n) - 0.5) * L_SEG
    theory = -np.log(1.0 - tension * t_end / (3.0 * eta * a0)) + tension / (e_rubber * a0)
    pla = F.PLA(h_conv=1e-6)  # no cooling: the strand stays at 210 C

    @jax.jit
    def hang(sim_, pla_):
        s = F.straight_strand(sim_, pla_, jnp.array([0.0, 0.05]), -np.pi / 2, n, 210.0)
        return F.settle(sim_, pla_, s, t_end, substeps=400)

    for axial in (True, False):
        sim = F.build(F.SimConfig(**{**CFG.__dict__, "axial": axial}))
        s = jax.device_get(hang(sim, pla))
        np.testing.assert_allclose(np.asarray(s.tension), tension, rtol=0, atol=1e-3 * tension[0])
        strain = np.asarray(s.strain)
        if not axial:
            assert np.all(strain == 0.0)
            continue
        np.testing.assert_allclose(strain, theory, rtol=0.01)
        volume = np.asarray(s.radius) ** 2 * np.asarray(F.segment_lengths(s))
        np.testing.assert_allclose(volume, r**2 * L_SEG, rtol=1e-5)
        assert float(s.max_gap) < 0.01 * L_SEG


def test_grip_release_and_dwell():
    """The nozzle grips the newest end at the tip while printing (within 20 um of the nozzle), a
    dwell holds it there without extruding, and a release delay decides how far the still-soft
    end droops: held for the whole settle it stays at the nozzle, let go at once it falls."""
    sim = F.build(CFG)
    pla = F.PLA(extrusion_speed=0.01, h_conv=150.0)
    p, cmds = line_commands((0.008, 0.022), 0.01)

    @jax.jit
    def run(sim_, pla_, c, release_s):
        s0 = F.init(sim_, pla_, jnp.zeros(2))
        sched = F.path_schedule(sim_, s0.nozzle, c, dwell_s=jnp.zeros(c.shape[0]).at[3].set(0.4), dwell_substeps=200)
        tip = lambda s: (F.centre_line(sim_, s)[s.n_active], s.extruded_mass, s.holding, s.n_active)  # noqa: E731
        s, (tips, mass, holding, n_act) = F.run_schedule(sim_, pla_, s0, sched, tip)
        settled = F.settle(sim_, pla_, s, 2.0, substeps=800, release_s=release_s)
        return sched, tips, mass, holding, n_act, F.centre_line(sim_, settled)[settled.n_active], settled

    sched, tips, mass, holding, n_act, end_held, s_held = jax.device_get(run(sim, pla, cmds, 2.0))
    *_, end_free, s_free = jax.device_get(run(sim, pla, cmds, 0.0))
    pts, still = np.asarray(sched.points), ~np.asarray(sched.extruding)  # dwells; 0 s ones have dt 0
    dwelling = still & (np.asarray(sched.dt) > 0)
    started = np.asarray(n_act) > 0  # the first segment is out (before, the bead hangs from the nozzle)
    assert np.asarray(holding)[started].all() and started[-1]
    assert np.abs(np.asarray(tips) - pts)[started].max() < 2e-5
    assert dwelling.sum() == 200 and np.ptp(np.asarray(mass)[dwelling]) == 0.0  # nothing extruded
    np.testing.assert_allclose(np.asarray(sched.dt)[dwelling], 0.4 / 200, rtol=1e-6)
    assert np.linalg.norm(end_held - cmds[-1, :2]) < 5e-5
    assert np.linalg.norm(end_free - cmds[-1, :2]) > 20 * np.linalg.norm(end_held - cmds[-1, :2])
    assert bool(s_held.holding) and float(s_held.mass_pending) > 0.0
    assert not bool(s_free.holding) and float(s_free.mass_pending) == 0.0  # the bead joined the strand
    for s in (s_held, s_free):
        assert not bool(s.dt_exceeded) and float(s.max_gap) < 0.01 * L_SEG
        np.testing.assert_allclose(float(np.sum(s.mass) + s.mass_pending), float(s.extruded_mass), rtol=1e-4)
