"""The strand model against published correlations and printing experiments.

1. Cooling: segment temperatures follow the lumped law dT/dt = -2 h (T - T_air) / (rho c r) with h
   from the published correlations written here (Churchill & Bernstein 1977, forced; Churchill &
   Chu 1975, natural; mixed as Nu^3 = Nu_F^3 + Nu_N^3, Churchill 1977; radiation linearised,
   Incropera Eq. 1.9) and air properties from Incropera et al., Fundamentals of Heat and Mass
   Transfer, Table A.4 (not the model's own functions).
2. A pinned PLA bridge, 20 mm at 10 mm/s, with the fan on and off: the fan cuts the deflection by
   tens of per cent and the sag freezes once the strand is below ~150 C (Pricci, Polymers 17,
   2858, 2025: fan cooling is the dominant factor, up to 65 % less bridge deflection; sagging
   ceases below PLA's minimum flow temperature, ~150-160 C).
3. A short wire-printing strut, 3 mm at 5 mm/s with the fan: its top droops at most the 0.5 mm
   wire-printing settings allow for (Ultimaker Cura's WirePrint implementation, after Mueller et
   al., UIST 2014: connection height 3 mm, upward speed 5 mm/s, 'fall down' 0.5 mm).
4. A horizontal cantilever printed at 2, 5 and 10 mm/s: its sag against the rubbery-cantilever
   estimate delta = rho g L_r^4 / (2 E_r r^2), L_r = v (t_glass - t_flow_stop) the length of strand
   between the flow-stop and glass temperatures (sag ~ v^4).

Bridge, cooling and cantilever share one compiled print (one strand config, ten moves, a settle
of fixed substeps); the strut, a 0.4 mm nozzle, has its own.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax import sim as F
from fp_jax.jax_setup import OPTIMIZED

# --- constants of the default plant, restated (fp_jax.sim.material sources them)
RHO, CP, R0 = 1240.0, 1800.0, 0.4e-3  # kg/m^3, J/(kg K), m
T_EX, T_AIR, T_G, T_FS = 210.0, 25.0, 60.0, 146.6  # deg C
E_RUBBER, EPS, G = 1.0e6, 0.92, 9.81  # Pa, emissivity, m/s^2
SIGMA = 5.670374419e-8  # W/(m^2 K^4)
FAN, STILL = 4.0, 0.0  # m/s: the default part-cooling fan, still air

# --- air at 1 atm, Incropera Table A.4: T (K), nu (m^2/s), k (W/(m K)), Pr
TABLE_T = np.array([300.0, 350.0, 400.0, 450.0, 500.0])
TABLE_NU = np.array([15.89, 20.92, 26.41, 32.39, 38.79]) * 1e-6
TABLE_K = np.array([26.3, 30.0, 33.8, 37.3, 40.7]) * 1e-3
TABLE_PR = np.array([0.707, 0.700, 0.690, 0.686, 0.684])


def h_published(diameter, t_s, t_air, air_speed):
    """Convection (Churchill-Bernstein / Churchill-Chu, mixed n = 3) plus radiation, W/(m^2 K)."""
    t_f = 0.5 * (t_s + t_air) + 273.15
    nu, k, pr = (np.interp(t_f, TABLE_T, c) for c in (TABLE_NU, TABLE_K, TABLE_PR))
    re = air_speed * diameter / nu
    ra = G / t_f * np.maximum(t_s - t_air, 0.0) * diameter**3 / (nu * nu / pr)
    nu_f = 0.3 + 0.62 * np.sqrt(re) * pr ** (1 / 3) / (1 + (0.4 / pr) ** (2 / 3)) ** 0.25 * (1 + (re / 282000) ** 0.625) ** 0.8
    nu_n = (0.60 + 0.387 * ra ** (1 / 6) / (1 + (0.559 / pr) ** (9 / 16)) ** (8 / 27)) ** 2
    ts, ta = t_s + 273.15, t_air + 273.15
    return (nu_f**3 + nu_n**3) ** (1 / 3) * k / diameter + EPS * SIGMA * (ts * ts + ta * ta) * (ts + ta)


def cooled(t0, radius, age, air_speed, steps=400):
    """Temperature after `age` s of the lumped law from t0 (RK4 in the test, deg C)."""
    f = lambda t: -2.0 * h_published(2 * radius, t, T_AIR, air_speed) * (t - T_AIR) / (RHO * CP * radius)  # noqa: E731
    t, dt = np.asarray(t0, float), np.asarray(age, float) / steps
    for _ in range(steps):
        k1 = f(t)
        k2 = f(t + 0.5 * dt * k1)
        k3 = f(t + 0.5 * dt * k2)
        t = t + dt / 6 * (k1 + 2 * k2 + 2 * k3 + f(t + dt * k3))
    return t


# --- one shared print program: ten moves from a start state, then a settle with traces
L_SEG = 1.5e-3
CFG = F.SimConfig(n_segments=28, segment_length=L_SEG, substeps=900)
SETTLE_SUBSTEPS = 2000


# 10 moves of 900 substeps and a 2000-substep settle per print: run-heavy, so compiled at XLA's
# default level (tests/conftest.py)
@functools.partial(jax.jit, compiler_options=OPTIMIZED)
def _print(sim, pla, s0, cmds, settle_s, release_s):
    s = F.print_path(sim, pla, s0, cmds)
    sched = F.settle_schedule(sim, s.nozzle, settle_s, SETTLE_SUBSTEPS, release_s)
    s2, (nodes, temp) = F.run_schedule(sim, pla, s, sched, lambda st: (F.centre_line(sim, st), st.temperature))
    return s, s2, nodes, temp


def line(p0, p1, v, n=10):
    pts = np.asarray(p0)[None] + np.linspace(0, 1, n + 1)[1:, None] * (np.asarray(p1) - np.asarray(p0))[None]
    return np.concatenate([pts, np.full((n, 1), v)], -1).astype(np.float32)


@pytest.fixture(scope="module")
def sim():
    return F.build(CFG)


@pytest.fixture(scope="module")
def bridges(sim):
    """20 mm bridge at 10 mm/s from a pin at z0, the far end held through the 5 s settle (the
    second support), fan on and off."""
    z0, span = 0.02, 0.02
    out = {}
    for air in (FAN, STILL):
        pla = F.PLA(extrusion_speed=0.01, air_speed=air)
        s0 = F.init(sim, pla, jnp.array([0.0, z0]))
        out[air] = jax.device_get(_print(sim, pla, s0, line((0, z0), (span, z0), 0.01), 5.0, 5.0))
    return z0, span, out


def test_cooling_follows_the_published_correlations(bridges):
    """Every segment's temperature is the lumped law's with h from the correlations and the
    table above (from the mean extrusion time of its material), fan on and off: its cooling
    exponent ln((T - T_air) / (T_ex - T_air)) within 2 % (the model's air properties, ideal gas and
    Sutherland, are within 2 % of the table, its h within 1-2 %). Still air gives ~1.5x the
    30 W/(m^2 K) once assumed."""
    *_, out = bridges
    for air, (_, s, _, _) in out.items():
        act = np.asarray(s.active)
        age = float(s.time) - np.asarray(s.birth_time)[act]
        theory = cooled(np.full(act.sum(), T_EX), np.asarray(s.radius)[act], age, air)
        # the cooling exponent ln((T - T_air) / (T_ex - T_air)) = -int 2 h / (rho c r) dt
        sim_exp = np.log((np.asarray(s.temperature)[act] - T_AIR) / (T_EX - T_AIR))
        rel = np.abs(sim_exp / np.log((theory - T_AIR) / (T_EX - T_AIR)) - 1.0)
        print(f"air {air} m/s: cooling exponent within {100 * rel.max():.2f} % of the correlations")
        assert rel.max() < 0.02, (air, rel.max())
    h_still = h_published(2 * R0, 0.5 * (T_EX + T_G), T_AIR, STILL)
    assert 40.0 < h_still < 60.0 and h_still > 1.3 * 30.0
    for d in (0.4e-3, 0.8e-3):  # the model's h (Sutherland air) vs the tables, 0-10 m/s, 60-210 C
        for u in (0.0, 0.5, 2.0, 5.0, 10.0):
            for t in (60.0, 135.0, 210.0):
                h_model = float(F.cooling.heat_transfer(F.PLA(air_speed=u), 0.5 * d, t, np))
                assert h_model == pytest.approx(h_published(d, t, T_AIR, u), rel=0.03), (d, u, t)


def test_bridge_fan_dominates_and_sag_freezes_below_flow_stop(bridges):
    """Mid-span deflection of the pinned bridge: the fan cuts it by tens of per cent (measured
    0.59 vs 1.94 mm, 70 % less); in still air the mid-span is still above 150 C when the print
    ends, and once below 150 C it sags < 5 % more (measured 0.6 %); 2-core CPU."""
    z0, span, out = bridges
    defl = {}
    for air, (s_end, s, nodes, temp) in out.items():
        na = int(s.n_active)
        mid = int(np.argmin(np.abs(np.asarray(nodes)[-1, :na + 1, 0] - span / 2)))
        history = z0 - np.asarray(nodes)[:, mid, 1]
        defl[air] = history[-1]
        t_mid = np.asarray(temp)[:, min(mid, na - 1)]
        if air == STILL:
            assert t_mid[0] > 150.0  # still hot when the print ends
        below = int(np.argmax(t_mid < 150.0))
        assert t_mid[-1] < 150.0 and history[-1] - history[below] < 0.05 * history[-1], air
        assert float(s.max_gap) < 0.01 * L_SEG and not bool(s.dt_exceeded)
    print(f"bridge mid-span deflection: fan {1e3 * defl[FAN]:.3f} mm, still air {1e3 * defl[STILL]:.3f} mm")
    assert defl[FAN] > 0 and defl[FAN] < 0.6 * defl[STILL], defl


@pytest.fixture(scope="module")
def cantilevers(sim):
    """A 36 mm horizontal cantilever printed from a cold stub at 2, 5 and 10 mm/s with the fan,
    let go at the end, cooled for 5 s."""
    z0, length, stub = 0.03, 0.036, 2
    pla0 = F.PLA(air_speed=FAN)
    out = {}
    for v in (0.002, 0.005, 0.01):
        pla = pla0.replace(extrusion_speed=v)
        s0 = F.straight_strand(sim, pla, jnp.array([-stub * L_SEG, z0]), 0.0, stub, T_AIR)
        out[v] = jax.device_get(_print(sim, pla, s0, line((0, z0), (length, z0), v), 5.0, 0.0))
    return z0, out


def test_cantilever_sag_exponent_matches_the_rubbery_estimate(cantilevers):
    """Tip sag after cooling vs delta = rho g L_r^4 / (2 E_r r^2), L_r = v (t_g - t_fs) with the
    cooling times of the lumped law above: the sag grows with speed; from 5 to 10 mm/s (where the
    sag is resolved and small against L_r) its exponent d ln(delta) / d ln(v) is the estimate's 4
    within 1 (measured 3.65), and it is within a factor 5 of the estimate there (measured 0.29x and
    0.23x: the
    nozzle carries the hot end until it lets go). At 2 mm/s the estimate, 0.02 mm, is below what
    the model resolves on a 36 mm cantilever (its soft constraints' compliance, ~0.1 mm)."""
    z0, out = cantilevers
    t = np.linspace(0.0, 10.0, 2001)
    temp = cooled(np.full(t.size, T_EX), np.full(t.size, R0), t, FAN, steps=200)
    t_fs, t_g = np.interp([-T_FS, -T_G], -temp, t)  # temperature falls monotonically
    sag, est = {}, {}
    for v, (_, s, nodes, _) in out.items():
        tip = np.asarray(nodes)[-1, int(s.n_active)]
        sag[v] = z0 - tip[1]
        est[v] = RHO * G * (v * (t_g - t_fs)) ** 4 / (2 * E_RUBBER * R0**2)
        assert np.isfinite(tip).all() and float(s.max_gap) < 0.01 * L_SEG and not bool(s.dt_exceeded)
    print("cantilever sag (mm) / estimate (mm):", {1e3 * v: (round(1e3 * sag[v], 3), round(1e3 * est[v], 3)) for v in sag})
    assert sag[0.002] < sag[0.005] < sag[0.01], sag
    exponent = np.log(sag[0.01] / sag[0.005]) / np.log(2.0)
    print(f"cantilever sag exponent 5 -> 10 mm/s: {exponent:.2f}")
    assert abs(exponent - 4.0) < 1.0, (exponent, sag)
    for v in (0.005, 0.01):
        assert est[v] / 5 < sag[v] < 5 * est[v], (v, sag[v], est[v])
    assert est[0.002] < 1e-4 and sag[0.002] < 1e-4


@pytest.mark.parametrize("lean_deg", [1.0, 45.0])
def test_wire_printing_strut_droops_at_most_half_a_millimetre(lean_deg):
    """A 3 mm strut of a 0.4 mm nozzle at 5 mm/s with the fan, let go at the top and cooled,
    leaning 1 deg (a vertical strut's misalignment) or 45 deg (a diagonal): its top moves at most
    0.5 mm (measured 0.007 / 0.012 mm); it stands because it sets: without cooling the 45 deg strut
    falls (measured 2.1 mm)."""
    r, l, height, v = 0.2e-3, 0.5e-3, 3e-3, 0.005
    cfg = F.SimConfig(n_segments=8, segment_length=l, substeps=int(np.ceil(height / 6 / v / 2.5e-3)) + 1)
    sim = F.build(cfg, F.PLA(nozzle_radius=r))
    a = np.deg2rad(lean_deg)
    cmds = line((0.0, 0.0), (height * np.sin(a), height * np.cos(a)), v, n=6)

    @jax.jit
    def strut(sim_, pla_, c):
        s = F.print_path(sim_, pla_, F.init(sim_, pla_, jnp.zeros(2)), c, settle_s=3.0)
        return F.centre_line(sim_, s)[s.n_active], s

    top, s = jax.device_get(strut(sim, F.PLA(extrusion_speed=v, nozzle_radius=r, air_speed=FAN), jnp.asarray(cmds)))
    droop = np.linalg.norm(top - cmds[-1, :2])
    print(f"strut {lean_deg} deg: top droops {1e3 * droop:.3f} mm")
    assert droop <= 0.5e-3, droop
    assert float(s.max_gap) < 0.01 * l and not bool(s.holding)
    if lean_deg == 45.0:
        hot = F.PLA(extrusion_speed=v, nozzle_radius=r, h_conv=1e-3)  # no cooling: never sets
        top_hot, _ = jax.device_get(strut(sim, hot, jnp.asarray(cmds)))
        print(f"strut {lean_deg} deg without cooling: {1e3 * np.linalg.norm(top_hot - cmds[-1, :2]):.3f} mm")
        assert np.linalg.norm(top_hot - cmds[-1, :2]) > 0.5e-3
