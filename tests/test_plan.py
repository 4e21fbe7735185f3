"""Gradient planning (`fp_jax.learn.plan`) and its model print (`fp_jax.learn.model_print`).

A short leaning line (17 mm, 4 moves, N = 14, 1 s settle) keeps the programs small. Checked:
the plan decoding never leaves the env's clip or the safety layer's limits; the model print's
emissions sit on its arc-length grid; the model print follows the env's print of the same
actions; the shape loss on known strands; the planning loss's reverse-mode gradient against
central differences; the planner's plan against the feedforward one.
"""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax import sim
from fp_jax.hardware.safety import UnsafeCommand, check_move
from fp_jax.jax_setup import OPTIMIZED
from fp_jax.learn import model_print, plan
from fp_jax.task import curves, rollout
from fp_jax.task.env import PrintEnv

H_WEAK = 110.0  # W/(m^2 K): the short line sags visibly once released


@pytest.fixture(scope="module")
def setup():
    env = PrintEnv(curve=curves.straight_line((0.006, 0.016)), n_steps=4, ve=0.01, settle_s=1.0)
    params = env.make_params(sim.PLA(extrusion_speed=0.01, h_conv=H_WEAK))
    cfg = plan.PlanConfig(restarts=2, iterations=6, learning_rate=0.15).check(env)
    model = model_print.make_model(env, cfg.path_max_m(env, params.points), chunk=32)
    return env, params, cfg, model


def test_config_refuses_what_the_env_does_not_allow(setup):
    env, _, _, _ = setup
    with pytest.raises(ValueError, match="step_offset_max_m"):
        plan.PlanConfig(step_offset_max_m=2.5 * env.correction_m).check(env)
    with pytest.raises(ValueError, match="speed range"):
        plan.PlanConfig(speed_max_frac=2 * env.v_max_frac).check(env)
    with pytest.raises(ValueError, match="learning_rate"):
        plan.PlanConfig(learning_rate=float("nan")).check(env)


def test_decode_stays_inside_the_clip_and_the_safety_limits(setup):
    """Every decoded plan, however extreme u is, passes the env's clip unchanged and every
    action passes `safety.check_move`; u = 0 is the feedforward print."""
    env, params, cfg, _ = setup
    key = jax.random.PRNGKey(3)
    us = jnp.concatenate([20.0 * jax.random.normal(key, (64, env.n_steps, 3)),
                          jnp.full((1, env.n_steps, 3), 50.0), jnp.full((1, env.n_steps, 3), -50.0)])
    decode = jax.jit(jax.vmap(lambda u: plan.decode(env, params, cfg, u)))
    acts = np.asarray(decode(us))
    chex.assert_tree_all_finite(acts)

    def clipped(a):
        noz = jnp.concatenate([params.points[:1], a[:-1, :2]], 0)
        return jax.vmap(lambda n, t, x: rollout.clip_action(env, params, n, t, x)[1])(noz, jnp.arange(env.n_steps), a)

    flags = np.asarray(jax.jit(jax.vmap(clipped))(jnp.asarray(acts)))
    assert not flags.any()
    for plan_actions in acts:
        for x, z, v in plan_actions:
            check_move(env.workspace, x, z, v)  # raises UnsafeCommand if refused
    lo, hi = cfg.speed_range(env)
    assert acts[..., 2].min() >= lo * env.ve and acts[..., 2].max() <= hi * env.ve
    ff = np.asarray(plan.decode(env, params, cfg, jnp.zeros((env.n_steps, 3))))
    np.testing.assert_allclose(ff, np.asarray(params.feedforward), atol=1e-6)
    with pytest.raises(UnsafeCommand):  # the check is live: a point outside the box is refused
        check_move(env.workspace, env.workspace.x_max_m + 1e-3, 0.01, env.ve)


def test_emissions_sit_on_the_grid(setup):
    """The first segment is emitted at l + ds/2 of path, every later one l further on (cut at
    exactly l, m grid substeps after the previous one), whatever the plan (here two plans)."""
    env, params, cfg, model = setup
    run = jax.jit(lambda a: model_print.simulate(model, params, params.pla, a, settle=False)[0])
    m = model.substeps_per_segment
    for u in (jnp.zeros((env.n_steps, 3)), 0.7 * jnp.ones((env.n_steps, 3))):
        a = plan.decode(env, params, cfg, u)
        s = run(a)
        n = int(s.n_active)
        length = float(model_print.path_length(params.points[0], a))
        l_seg = m * model.ds_m
        assert l_seg == pytest.approx(env.segment_length, rel=1e-9)
        assert n == 1 + int((length - l_seg - 0.5 * model.ds_m) // l_seg)
        np.testing.assert_allclose(np.asarray(s.length0)[1:n], l_seg, rtol=1e-5)
        first_grid = (m + 0.5) * model.ds_m  # the first segment spans the bed point to the nozzle there
        assert float(s.length0[0]) <= first_grid * (1 + 1e-5) and float(s.length0[0]) > l_seg


def test_model_print_follows_the_env(setup):
    """The model print of the feedforward actions and the env's print of them: same settled
    strand within 0.05 mm (the two place the moves' substeps differently, both at dt <= dt_max;
    the settle is the env's: a settle at 4.5 ms instead of the env's 5 ms leaves 0.076 mm, the
    env's 0.022 mm)."""
    env, params, _, model = setup
    rec = jax.jit(lambda p: rollout.print_record(env, p, env.feedforward))(params)
    s, _ = jax.jit(lambda p: model_print.simulate(model, p, p.pla, p.feedforward))(params)
    nodes, mask = model_print.settled_shape(params, s)
    n = int(min(np.asarray(mask).sum(), np.asarray(rec.mask).sum()))
    assert n >= 6
    gap = np.linalg.norm(np.asarray(nodes)[: n + 1] - np.asarray(rec.nodes)[: n + 1], axis=-1)
    assert gap.max() < 5e-5, gap
    assert float(rec.dev_max_m) > 5e-4  # the feedforward print sags: the comparison is not trivial


def test_shape_loss_on_known_strands(setup):
    env, _, cfg, _ = setup
    poly = curves.dense_polyline(env.curve, 128)
    nodes = jnp.asarray(np.asarray(poly)[np.linspace(0, 127, 17).astype(int)])
    mask = jnp.ones(nodes.shape[0] - 1, bool)
    on = plan.shape_loss(env, cfg, poly, nodes, mask, jnp.float32(0.0))
    assert float(on.dev_max_m) < 1e-6 and float(on.loss) < 1e-4
    normal = jnp.array([0.016, -0.006]) / np.hypot(0.016, 0.006)
    off = plan.shape_loss(env, cfg, poly, nodes + 1e-3 * normal, mask, jnp.float32(0.0))
    np.testing.assert_allclose(float(off.dev_mean_m), 1e-3, rtol=1e-3)
    np.testing.assert_allclose(float(off.cover_m), 1e-3, rtol=0.05)
    torn = plan.shape_loss(env, cfg, poly, nodes, mask, jnp.float32(0.4 * env.segment_length))
    assert float(torn.loss) > float(on.loss) + 1.0
    bad = plan.shape_loss(env, cfg, poly, nodes.at[2, 0].set(jnp.nan), mask, jnp.float32(0.0))
    assert float(bad.loss) == np.inf


@pytest.fixture(scope="module")
def batch_objective(setup):
    """The model print's shape of a batch of plans (one vmapped program, reused; run-heavy, so
    compiled at XLA's default level, tests/conftest.py)."""
    env, params, cfg, model = setup
    objective = plan.make_objective(env, model, cfg)
    return jax.jit(jax.vmap(lambda u: objective(params, u, params.pla)), compiler_options=OPTIMIZED)


@pytest.fixture(scope="module")
def planned(setup):
    """Two iterations of the planner on the true plant: the feedforward plan u = 0 and the plan
    one Adam step from it (one restart; the planner's program is the suite's one reverse-mode
    program of the model print, and its run grows with the iterations; the first step, iterate 1
    and its gradient do not depend on the iteration count)."""
    env, params, cfg, model = setup
    cfg = dataclasses.replace(cfg, restarts=1, iterations=2)
    u0 = jnp.zeros((env.n_steps, 3))
    return cfg, jax.jit(plan.make_planner(env, model, cfg))(params, params.pla, u0, jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def gradients(setup, batch_objective, planned):
    """The planning loss's gradient at the planner's second iterate (away from u = 0: one Adam
    step moved every resolved coordinate) and central differences along each move's x-offset and
    speed coordinate, at three step sizes (median kept); the same batch also prints the
    feedforward plan u = 0 and the iterate (returned: g, its projections, the differences, the
    feedforward Shape, the loss at the iterate)."""
    env = setup[0]
    _, res = planned
    u1, g = np.asarray(res.iterates[1]), np.asarray(res.grads[1])
    assert np.abs(u1).max() > 0.05
    dirs = []
    for t in range(env.n_steps):
        for c in (0, 2):
            d = np.zeros((env.n_steps, 3), np.float32)
            d[t, c] = 1.0
            dirs.append(d)
    scales = np.array([1.0, 2.0, 4.0]) * 1e-2
    pts = [u1 + s * sgn * d for d in dirs for s in scales for sgn in (1.0, -1.0)]
    shapes = batch_objective(jnp.stack(pts + [jnp.zeros_like(u1), jnp.asarray(u1)]))
    vals = np.asarray(shapes.loss)[:-2].reshape(len(dirs), len(scales), 2)
    fd = np.median((vals[..., 0] - vals[..., 1]) / (2 * scales[None]), axis=1)
    pred = np.array([float(np.sum(g * d)) for d in dirs])
    return g, pred, fd, jax.tree_util.tree_map(lambda x: float(x[-2]), shapes), float(shapes.loss[-1])


def test_planning_gradient_is_finite_and_matches_central_differences(gradients, planned):
    """Through the whole print and settle: the gradient along every move's x offset and speed
    agrees with central differences to 10 % where it is resolved (> 2 % of the largest); the
    planner's loss at the iterate is the batched objective's there."""
    g, pred, fd, _, loss_u1 = gradients
    chex.assert_tree_all_finite(g)
    assert np.abs(g).max() > 0
    big = np.abs(fd) > 0.02 * np.abs(fd).max()
    assert big.sum() >= 4
    for p, f in zip(pred[big], fd[big]):
        print(f"grad {p: .5e}   central difference {f: .5e}")
    np.testing.assert_allclose(pred[big], fd[big], rtol=0.1)
    # the planner at XLA's backend level 0, the batch at 3: float32 rounding (measured 1.0e-3 here)
    np.testing.assert_allclose(float(planned[1].losses[1]), loss_u1, rtol=3e-3)


def test_planner_improves_on_the_feedforward_and_stays_safe(setup, planned, gradients):
    """One Adam step on the true plant lowers the settled-shape loss well below the feedforward
    plan's (measured: to 0.21 of it) and brings the strand closer to the curve; the plan passes
    the safety layer; the trace is the running minimum of the losses, with every iterate and its
    gradient."""
    env, params, _, _ = setup
    cfg, res = planned
    chex.assert_shape(res.losses, (cfg.restarts * cfg.iterations,))
    chex.assert_shape([res.iterates, res.grads], (cfg.restarts * cfg.iterations, env.n_steps, 3))
    np.testing.assert_array_equal(np.asarray(res.iterates[0]), 0.0)  # restart 0 starts at u0
    ff = gradients[3]  # the feedforward plan's Shape, from the batched objective
    # the planner's and the batched objective's programs round differently
    # (float32; measured 5.6e-4 between the planner at XLA's backend level 0 and the batch at 3)
    np.testing.assert_allclose(float(res.losses[0]), ff.loss, rtol=1e-3)
    assert float(res.shape.loss) < 0.8 * ff.loss
    assert float(res.shape.dev_mean_m) < ff.dev_mean_m
    np.testing.assert_array_equal(np.asarray(res.best_so_far), np.minimum.accumulate(np.asarray(res.losses)))
    for x, z, v in np.asarray(plan.decode(env, params, cfg, res.u)):
        check_move(env.workspace, x, z, v)


def _bowl(u):
    """A narrow quadratic bowl (minimum 0 at u = 1) whose Adam steps at lr 0.8 overshoot it."""
    loss = jnp.sum(jnp.square(u - 1.0) * jnp.array([1.0, 50.0]))
    shape = plan.Shape(loss=loss, dev_mean_m=loss, dev_max_m=loss, cover_m=loss, max_gap_m=jnp.float32(0.0))
    return shape, jax.grad(lambda x: jnp.sum(jnp.square(x - 1.0) * jnp.array([1.0, 50.0])))(u)


def test_backtracking_returns_to_the_best_plan_after_a_worse_step():
    """After a step that raised the loss, the next iterate starts from the best plan with half the
    step: the loss of the iterate after a worse one is below that worse one, and the search ends
    lower than plain Adam on the same budget (same schedule, same starts)."""
    cfg = plan.PlanConfig(iterations=12, learning_rate=0.8)
    run = jax.jit(lambda c, u0: plan.descend(_bowl, u0, c), static_argnums=0)
    u0 = jnp.zeros(2)
    best_u, best, losses, _, _ = jax.device_get(run(cfg, u0))
    _, plain, plain_losses, _, _ = jax.device_get(run(dataclasses.replace(cfg, backtrack=False), u0))
    losses, plain_losses = np.asarray(losses), np.asarray(plain_losses)
    chex.assert_shape(losses, (12,))
    assert float(best.loss) == pytest.approx(losses.min()) and float(plain.loss) == pytest.approx(plain_losses.min())
    worse = np.nonzero(losses[1:] > np.minimum.accumulate(losses)[:-1])[0] + 1  # iterates worse than the best before
    assert worse.size and np.all(losses[worse[worse < 11] + 1] < losses[worse[worse < 11]])
    assert np.any(plain_losses[1:] > np.minimum.accumulate(plain_losses)[:-1])  # plain Adam overshoots too
    assert float(best.loss) < 0.5 * float(plain.loss)
    np.testing.assert_allclose(np.asarray(best_u), 1.0, atol=0.2)
