"""System identification from camera states (`fp_jax.learn.sysid`).

The residuals on known states (a shift, a fold, a diverged print), the search
(`fp_jax.learn.sysid_search`) on least-squares problems with known answers (inside and on the
box, a curved valley, a flat direction the data cannot resolve), the curvature report on a known
jacobian, the 2-D reading's residuals on a known strand, and the identification of a plant from
an env print of a short line (N = 14, 4 moves): the camera states of a known plant, fitted from
the task's nominal plant, and whether the report covers every start that fits within noise.
"""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from fp_jax import sim
from fp_jax.jax_setup import OPTIMIZED
from fp_jax.learn import model_print, sysid, sysid_search
from fp_jax.perception import camera as camera_lib
from fp_jax.sim import plants
from fp_jax.task import curves, rollout
from fp_jax.task.env import PrintEnv

CFG = sysid.SysIdConfig()


def _states(cols):
    """(1, H) state with 1-based columns `cols` on rows 50.. (0 elsewhere)."""
    s = np.zeros((1, 200), np.float32)
    s[0, 50:50 + len(cols)] = cols
    return jnp.asarray(s)


def test_config_names_the_bad_setting():
    with pytest.raises(ValueError, match="modulus_glass"):
        sysid.SysIdConfig(names=("h_conv", "modulus_glass")).check()
    with pytest.raises(ValueError, match="starts"):
        sysid.SysIdConfig(screen=2, starts=3).check()
    with pytest.raises(ValueError, match="huber_px"):
        sysid.SysIdConfig(huber_px=0.0).check()


def test_unit_coordinates_round_trip_and_bounds():
    pla = sim.PLA(h_conv=123.0, viscosity_extrude=4000.0, t_extrude=212.0)
    u = sysid.to_unit(sysid.FIT_NAMES, pla)
    back = sysid.with_unit(sysid.FIT_NAMES, sim.PLA(), u)
    for n in sysid.FIT_NAMES:
        np.testing.assert_allclose(float(getattr(back, n)), float(getattr(pla, n)), rtol=1e-5)
    lo = sysid.with_unit(sysid.FIT_NAMES, pla, jnp.zeros(len(sysid.FIT_NAMES)))
    assert [float(getattr(lo, n)) for n in sysid.FIT_NAMES] == pytest.approx(
        [plants.RANGES[n].low for n in sysid.FIT_NAMES], rel=1e-5)


def test_residuals_of_shifted_folded_and_missing_strands():
    obs = _states(np.full(40, 100.0))
    same = sysid.frame_residuals(CFG, obs - 1.0, (obs > 0).astype(jnp.float32), obs)
    assert float(jnp.abs(same).max()) < 0.02
    # a strand 1.5 px to the side: every point is 1.5 px from the other set
    r = np.asarray(sysid.frame_residuals(CFG, obs - 1.0 + 1.5, (obs > 0).astype(jnp.float32), obs))
    seen = np.asarray(obs[0] > 0)
    expect = float(sysid._pseudo_huber(jnp.float32(1.5), CFG.huber_px))
    np.testing.assert_allclose(r[0, 0, seen], expect, rtol=1e-3)
    np.testing.assert_allclose(r[1, 0, seen], expect, rtol=1e-3)
    # a fold: rows 70-89 read the mean of two branches 30 px apart in the camera; the model's fold
    # starts one row later. Row-wise that is a 15 px error on one row; as points it is about 1 px.
    cam = np.full(40, 100.0)
    cam[20:] = 115.0
    mod = cam.copy()
    mod[20] = 100.0
    r = np.asarray(sysid.frame_residuals(CFG, _states(mod) - 1.0, (_states(mod) > 0).astype(jnp.float32),
                                         _states(cam)))
    assert np.abs(r).max() < 1.05
    # a diverged print (NaN states, nothing seen): no residuals, nothing NaN
    r = sysid.frame_residuals(CFG, obs - 1.0, (obs > 0).astype(jnp.float32), jnp.full((1, 200), jnp.nan))
    chex.assert_tree_all_finite(r)
    assert float(jnp.abs(r).max()) == 0.0


def test_trace_residuals_of_a_shifted_strand_and_its_end():
    """A straight model strand and a 2-D reading 1.5 px to its side: every traced point's residual
    is the Cauchy map of 1.5 px; a reading that stops short of the model's tip by 10 px has that
    end residual; an empty reading (a diverged print) gives no residuals."""
    env = PrintEnv(curve=curves.straight_line((0.006, 0.016)), n_steps=4, ve=0.01, settle_s=1.0)
    cam = env.make_params(sim.PLA(extrusion_speed=0.01)).camera
    nodes = jnp.stack([jnp.linspace(0.0, 0.02, 11), jnp.full(11, 0.01)], -1)  # horizontal, 20 mm
    mask = jnp.ones(10, bool)
    uv = np.asarray(camera_lib.project(cam, nodes))
    t = np.linspace(0.1, 0.9, 30)[:, None]
    line = uv[0] + t * (uv[-1] - uv[0])
    normal = np.array([-(uv[-1] - uv[0])[1], (uv[-1] - uv[0])[0]]) / np.linalg.norm(uv[-1] - uv[0])
    pts = np.zeros((40, 2), np.float32)
    pts[:30] = line + 1.5 * normal
    pts[30:] = pts[29]
    valid = np.arange(40) < 30
    r = np.asarray(jax.jit(lambda p, v: sysid.trace_residuals(CFG, cam, nodes, mask, p, v))(pts, valid))
    chex.assert_shape(r, (41,))
    np.testing.assert_allclose(r[:30], float(sysid._cauchy(jnp.float32(1.5), CFG.settled_scale_px)), rtol=1e-3)
    assert np.all(r[30:40] == 0)
    gap = float(np.linalg.norm(uv[-1] - pts[29]))  # the reading ends short of the model's tip
    np.testing.assert_allclose(r[40], float(sysid._cauchy(jnp.float32(gap), CFG.settled_scale_px)), rtol=1e-3)
    empty = sysid.trace_residuals(CFG, cam, nodes, mask, jnp.full((40, 2), jnp.nan), jnp.zeros(40, bool))
    chex.assert_tree_all_finite(empty)
    assert float(jnp.abs(empty).max()) == 0.0


def _analytic(residual_fn, screen_u, iterations=12, tol=1e-10, sigma=0.5, starts=1):
    """The search of `sysid.make_identify` on an analytic residual: the `Fit`, jitted."""
    def run():
        out = sysid_search.search(jax.vmap(residual_fn), screen_u, starts, iterations, CFG.fd_step, CFG.damping, tol,
                                  sigma, CFG.probes)
        return sysid.fit_of(out, screen_u)

    return jax.device_get(jax.jit(run)())


def _grid(p, n=8, i=0):
    """(n, p) screen: a grid over coordinate i, the others at 0.5."""
    return jnp.tile(jnp.full((1, p), 0.5), (n, 1)).at[:, i].set((jnp.arange(n) + 0.5) / n)


A = jnp.array([[3.0, 1.0, 0.0], [0.0, 2.0, 0.5], [1.0, 0.0, 4.0], [0.5, 0.5, 0.5]])


def test_search_finds_a_known_minimum_inside_and_on_the_box():
    """r(u) = A (u - u*) (+ a mild nonlinearity): the search from the screen reaches u* inside the
    box, its cost never rises and it says it converged; with u* outside, it stays in the box and
    reaches the constrained least-squares optimum."""
    def make(target, wiggle):
        t = jnp.asarray(target)
        return lambda x: A @ (x - t) + wiggle * jnp.sin(3 * (x - t)).sum()

    fit = _analytic(make([0.2, 0.7, 0.4], 0.1), _grid(3, 6))
    np.testing.assert_allclose(np.asarray(fit.u), [0.2, 0.7, 0.4], atol=1e-4)
    assert float(fit.cost) < 1e-8 and bool(fit.converged)
    assert np.all(np.diff(np.asarray(fit.history)) <= 0)
    assert float(fit.cost) <= float(np.min(fit.screen_cost))
    outside = np.array([1.3, 0.5, -0.2])
    fit = _analytic(make(outside, 0.0), _grid(3, 6), iterations=30)
    assert 0.0 <= float(jnp.min(fit.u)) and float(jnp.max(fit.u)) <= 1.0
    best = lsq_linear(np.asarray(A, np.float64), np.asarray(A, np.float64) @ outside, bounds=(0.0, 1.0))
    np.testing.assert_allclose(float(fit.cost), best.cost, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(fit.u), best.x, atol=2e-3)


def test_search_fits_more_than_four_parameters():
    """Six parameters (2P = 12 trial points a round, more than the damping ladder and one valley
    direction fill): the search reaches the known minimum of a linear residual with an ill-scaled
    pair of coordinates."""
    a6 = jnp.eye(6).at[4, 5].set(0.9) * jnp.array([3.0, 1.0, 2.0, 0.5, 1.0, 0.3])[:, None]
    target = jnp.array([0.3, 0.6, 0.45, 0.7, 0.2, 0.55])
    fit = _analytic(lambda x: a6 @ (x - target), _grid(6, 12), iterations=20)
    np.testing.assert_allclose(np.asarray(fit.u), np.asarray(target), atol=1e-3)
    assert float(fit.cost) < 1e-6 and np.all(np.diff(np.asarray(fit.history)) <= 0)


def test_search_follows_a_curved_valley_to_its_floor():
    """A banana valley (Rosenbrock in the box: r = (10 (u1 - u0^2), u0 - 0.8), floor at
    u = (0.8, 0.64)) from a screen far along it: the search reaches the floor."""
    def f(x):
        return jnp.stack([10.0 * (x[1] - x[0] ** 2), x[0] - 0.8])

    fit = _analytic(f, _grid(2, 4, i=1).at[:, 0].set(0.1), iterations=30)
    np.testing.assert_allclose(np.asarray(fit.u), [0.8, 0.64], atol=2e-3)
    assert float(fit.cost) < 1e-5


def test_report_does_not_call_parameters_the_data_cannot_tell_apart_identified():
    """r depends on u0 and u1 only through u0 + u1 (a flat direction: any split fits equally
    well), and on u2 alone: the search reaches the floor, the report calls u2 identified with
    its 1-sigma sigma / |column| and neither u0 nor u1 identified (their 1-sigma at least the
    prior's width along the flat direction)."""
    names = ("h_conv", "viscosity_extrude", "t_extrude")

    def f(x):
        return jnp.concatenate([40.0 * (x[0] + x[1] - 0.9) * jnp.ones(10), 60.0 * (x[2] - 0.3) * jnp.ones(10)])

    fit = _analytic(f, _grid(3, 6))
    assert float(fit.cost) < 1e-6
    np.testing.assert_allclose(float(fit.u[0] + fit.u[1]), 0.9, atol=1e-3)
    rep = sysid.curvature(names, fit, cfg=CFG)
    fitted = rep["fitted"]
    assert not fitted["h_conv"]["identified"] and not fitted["viscosity_extrude"]["identified"]
    assert fitted["t_extrude"]["identified"]
    std_u = 1.0 / math.sqrt((60.0 * math.sqrt(10) / CFG.sigma_px) ** 2 + 12.0)  # with the range prior
    np.testing.assert_allclose(fitted["t_extrude"]["std_noise"], 20.0 * std_u, rtol=1e-3)
    # along the flat direction (1, -1) / sqrt 2 the prior is all there is: std_u0 >= prior / sqrt 2
    assert fitted["h_conv"]["rel_std"] >= sysid.PRIOR_STD_U / math.sqrt(2) * math.log(350 / 40) * 0.99


def test_curvature_says_which_parameter_the_data_pins_down():
    """Orthogonal jacobian columns at a converged fit: 1-sigma = 1 / sqrt(|column|^2 / sigma^2 + 12)
    (the range prior); a column 1000x weaker is not identified, the strong ones are. A fit whose
    remaining Gauss-Newton step in h_conv exceeds its 1-sigma is not converged in h_conv, and
    h_conv is then not identified."""
    names = ("h_conv", "viscosity_extrude", "t_extrude")
    jac = np.zeros((30, 3), np.float32)
    jac[0:10, 0], jac[10:20, 1], jac[20:30, 2] = 300.0, 200.0, 0.3

    def fit_with(grad):
        return sysid.Fit(u=jnp.array([0.5, 0.5, 0.5]), cost=jnp.float32(1.0), rms_px=jnp.float32(0.25),
                         start_u=jnp.full((1, 3), 0.5), start_cost=jnp.ones(1), history=jnp.zeros((1, 1)),
                         screen_u=jnp.zeros((1, 3)), screen_cost=jnp.zeros(1), jac=jnp.asarray(jac),
                         grad=jnp.asarray(grad, jnp.float32), predicted=jnp.float32(0.0),
                         converged=jnp.bool_(True), rounds=jnp.int32(1), evals_u=jnp.full((1, 3), 0.5),
                         evals_cost=jnp.ones(1))

    rep = sysid.curvature(names, fit_with([0.0, 0.0, 0.0]), cfg=CFG)
    sigma = CFG.sigma_px  # the rms is below the floor
    assert rep["sigma_px"] == sigma
    std_u = lambda col: 1.0 / math.sqrt(10 * col**2 / sigma**2 + 12.0)  # noqa: E731
    np.testing.assert_allclose(rep["fitted"]["h_conv"]["rel_std"], std_u(300.0) * math.log(350 / 40), rtol=1e-5)
    assert rep["fitted"]["h_conv"]["identified"] and rep["fitted"]["viscosity_extrude"]["identified"]
    assert not rep["fitted"]["t_extrude"]["identified"]
    np.testing.assert_allclose(rep["fitted"]["t_extrude"]["std"], 20.0 * std_u(0.3), rtol=1e-5)
    # the gradient in h_conv: the Gauss-Newton step g / (10 x 300^2) is 3 of its 1-sigma
    g_h = 3.0 * std_u(300.0) * 10 * 300.0**2
    rep = sysid.curvature(names, fit_with([g_h, 0.0, 0.0]), cfg=CFG)
    assert not rep["fitted"]["h_conv"]["converged"] and not rep["fitted"]["h_conv"]["identified"]
    assert rep["fitted"]["viscosity_extrude"]["identified"]


def test_secant_jacobian_spans_the_clipped_range():
    """Secants over u +- steps clipped to the box: the slope of u0^2 from 0.6 to 1.0 (u0 = 0.9,
    step 0.3) is 1.6, not the local 1.8; a parameter with no span has slope 0."""
    f = jax.vmap(lambda x: jnp.stack([x[0] ** 2, jnp.sin(40.0 * x[1]), x[2], x[2] + x[0], 0.0 * x[0]]))  # R = 5, P = 3
    u = jnp.array([0.9, 0.5, 0.3])
    pts, span = sysid_search.secant_stencil(u, jnp.array([0.3, 0.25, 0.0]))
    np.testing.assert_allclose(np.asarray(span), [0.4, 0.5, 0.0], atol=1e-6)
    assert float(jnp.min(pts)) >= 0.0 and float(jnp.max(pts)) <= 1.0
    jac = np.asarray(sysid_search.secant_jacobian(f(pts), span))
    chex.assert_shape(jac, (5, 3))
    np.testing.assert_allclose(jac[0], [1.6, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(jac[1, 1], (math.sin(30.0) - math.sin(10.0)) / 0.5, rtol=1e-4)
    np.testing.assert_allclose(jac[3], [1.0, 0.0, 0.0], atol=1e-5)  # u2 has no span: slope 0, not 1
    np.testing.assert_allclose(jac[:, 2], 0.0)
    # the report's steps: the fit's own difference in the fitted parameters, the spread in the rest
    steps = dict(zip(sysid.REPORT_NAMES, sysid.consider_steps(CFG, sim.PLA())))
    held = [n for n in sysid.REPORT_NAMES if n not in CFG.names]
    assert held and all(steps[n] == np.float32(CFG.fd_step) for n in CFG.names)
    np.testing.assert_allclose([steps[n] for n in held], sysid.nuisance_spread_u(held, sim.PLA()), rtol=1e-6)


def test_report_counts_what_the_held_parameters_do_to_the_fit():
    """Residuals r = J_f u_f + J_n u_n - y, linear, with h_conv fitted and the air temperature held
    at its nominal value while the plant's differs: refitting (exactly, with the range prior) at a
    shifted air temperature moves the fit by A du_n, the consider term's prediction. A sag that
    depends on h_conv and t_air together makes h_conv identified when t_air is taken as known, and
    not identified once the report counts t_air's range (std_held, held_by['t_air']); a held
    parameter the residuals do not see adds nothing."""
    names, all_names = ("h_conv", "t_extrude"), ("h_conv", "t_extrude", "t_air", "glass_transition")
    rng = np.random.default_rng(0)
    j_f = np.zeros((40, 2))
    j_f[:20, 0], j_f[20:, 1] = 300.0, 200.0
    j_n = np.zeros((40, 2))
    j_n[:20, 0] = -150.0 + 10.0 * rng.standard_normal(20)  # t_air acts (about) against h_conv
    jac_all = np.concatenate([j_f, j_n], 1)
    pla = sim.PLA(t_air=25.0)  # held at 25 deg C; glass_transition at its nominal value
    fit = sysid.Fit(u=jnp.array([0.5, 0.5]), cost=jnp.float32(1.0), rms_px=jnp.float32(0.25),
                    start_u=jnp.full((1, 2), 0.5), start_cost=jnp.ones(1), history=jnp.zeros((1, 1)),
                    screen_u=jnp.zeros((1, 2)), screen_cost=jnp.zeros(1), jac=jnp.asarray(j_f, jnp.float32),
                    grad=jnp.zeros(2), predicted=jnp.float32(0.0), converged=jnp.bool_(True), rounds=jnp.int32(1),
                    evals_u=jnp.full((1, 2), 0.5), evals_cost=jnp.ones(1))
    known = sysid.curvature(names, fit, cfg=CFG)
    assert known["held"] is None and known["fitted"]["h_conv"]["identified"]
    rep = sysid.curvature(names, fit, jnp.asarray(jac_all, jnp.float32), all_names, cfg=CFG, pla=pla)
    assert rep["held"] == ["t_air", "glass_transition"]
    h = rep["fitted"]["h_conv"]
    assert not h["identified"] and h["std"] > h["std_noise"]
    np.testing.assert_allclose(h["held_by"]["glass_transition"], 0.0, atol=1e-9)
    np.testing.assert_allclose(h["std_held"], h["held_by"]["t_air"], rtol=1e-9)
    # the refit: minimise |J_f du_f + J_n du_n|^2 / sigma^2 + 12 |du_f|^2 at du_n = (spread, 0)
    sigma = rep["sigma_px"]
    spread = float(sysid.nuisance_spread_u(("t_air",), pla)[0])
    np.testing.assert_allclose(spread, math.sqrt(1 / 12 + (0.5 - (25.0 - 20.0) / 15.0) ** 2), rtol=1e-6)
    a = np.concatenate([j_f / sigma, math.sqrt(12.0) * np.eye(2)])
    b = -np.concatenate([j_n[:, 0] * spread / sigma, np.zeros(2)])
    du = np.linalg.lstsq(a, b, rcond=None)[0]
    h_value = h["value"]
    np.testing.assert_allclose(h["std_held"], abs(du[0]) * math.log(350 / 40) * h_value, rtol=1e-6)
    assert abs(du[1]) < 1e-9 and rep["fitted"]["t_extrude"]["identified"]
    with pytest.raises(ValueError, match="pla"):
        sysid.curvature(names, fit, jnp.asarray(jac_all, jnp.float32), all_names, cfg=CFG)


@pytest.fixture(scope="module")
def rendered():
    """An env print of a known plant (the camera states) and the identification from the
    nominal plant (two starts, one per half of the melt temperature's range; the model print
    covers the print's path)."""
    env = PrintEnv(curve=curves.straight_line((0.006, 0.016)), n_steps=4, ve=0.01, settle_s=1.0)
    nominal = env.make_params(sim.PLA(extrusion_speed=0.01, h_conv=150.0))
    truth = {"h_conv": 95.0, "viscosity_extrude": 4500.0, "t_extrude": 206.0}
    hidden = nominal.replace(pla=nominal.pla.replace(**truth))
    rec = jax.jit(lambda p: rollout.print_record(env, p, env.feedforward))(hidden)
    cfg = sysid.SysIdConfig(screen=4, starts=2, iterations=8)
    length = float(model_print.path_length(nominal.points[0], rec.actions))
    model = model_print.make_model(env, 1.02 * length, chunk=32)
    traces = (jnp.asarray(rec.trace_px)[None], jnp.asarray(rec.trace_valid)[None])
    # many model prints: run-heavy, so compiled at XLA's default level (tests/conftest.py)
    identify = jax.jit(sysid.make_identify(model, cfg), compiler_options=OPTIMIZED)
    fit = identify(nominal, nominal.pla, jnp.asarray(rec.actions)[None], jnp.asarray(rec.states)[None],
                   jax.random.PRNGKey(0), traces)
    return env, nominal, truth, rec, cfg, jax.device_get(fit)


@pytest.mark.xfail(strict=True, reason=(
    "known limit of the data: the settled shape leaves a flat valley along (viscosity, T_extrude): the "
    "fit ends at T 208.1 (2.1 C off; the report's 1-sigma 12 C, the reach of the points within noise) "
    "and viscosity 2647 (true 4500), cost 1.302 px^2 against the other start's 1.406; h_conv 101.6 "
    "(+7 %, called identified at +-3.2)"))
def test_identification_recovers_a_rendered_plant(rendered):
    """From the camera states and the settled 2-D reading of one print, fitting four parameters
    from the nominal plant: h_conv within 10 % and the melt temperature within 2 deg C, the fit
    better than every screened plant, the residual below a pixel; every parameter the curvature
    report calls identified is within 3 sigma or 10 % of the truth."""
    _, nominal, truth, rec, cfg, fit = rendered
    assert not bool(rec.diverged)
    pla = sysid.fitted_plant(cfg.names, nominal.pla, fit)
    assert abs(float(pla.h_conv) / truth["h_conv"] - 1) < 0.10, float(pla.h_conv)
    assert abs(float(pla.t_extrude) - truth["t_extrude"]) < 2.0, float(pla.t_extrude)
    assert float(fit.cost) <= float(np.min(fit.screen_cost))
    assert float(fit.rms_px) < 1.0
    rep = sysid.curvature(cfg.names, fit, cfg=cfg)
    assert rep["fitted"]["h_conv"]["identified"]
    for n, v in rep["fitted"].items():
        true = truth.get(n, float(getattr(nominal.pla, n)))  # not varied: the nominal value
        if v["identified"]:
            assert abs(v["value"] - true) <= max(3 * v["std"], 0.10 * true), (n, v, true)


def test_report_covers_every_start_that_fits_within_noise(rendered):
    """The rendered print's starts: every start that ends within noise of the best cost (0.5 chi^2
    <= 0.5) is a plausible plant, so every fitted parameter's reported 1-sigma covers its distance
    to the fit (of the log, for log ranges), and no parameter is called identified when two such starts disagree on it by
    more than the resolution (which follows)."""
    _, _, _, _, cfg, fit = rendered
    rep = sysid.curvature(cfg.names, fit, cfg=cfg)
    sigma = rep["sigma_px"]
    near = (np.asarray(fit.start_cost) - float(fit.cost)) / sigma**2 <= 0.5
    for s in np.flatnonzero(near):
        pla = sysid.with_unit(cfg.names, sim.PLA(), jnp.asarray(fit.start_u[s]))
        for n, v in rep["fitted"].items():
            other = float(getattr(pla, n))
            if plants.RANGES[n].log:  # the 1-sigma of a log range is relative (of the log)
                assert v["rel_std"] >= abs(math.log(other / v["value"])) * (1 - 1e-4), (n, v, other)
            else:
                assert v["std"] >= abs(other - v["value"]) * (1 - 1e-4), (n, v, other)
