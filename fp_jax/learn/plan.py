"""Gradient planning of the feedforward print in a (identified) strand model.

A plan is an unconstrained array u (n, 3) per move, decoded smoothly into actions that always lie
strictly inside the env's action limits and the workspace, so the env's clip never acts and no
kink of a clip reaches the gradient (`decode`):

    target offset   o_t = o_max tanh(c_t / o_max),  c_t = sum_{k<=t} d_max tanh(u_k[:2])
    target          p_t = box(P_t + o_t)     (softplus walls at the workspace and bed clearance)
    speed           v_t = ve (a + (b - a) sigmoid(u_t[2] + b0)),  v = ve at u = 0

Every map is 1-Lipschitz per axis, so a step is at most |P_t - P_{t-1}| + sqrt(2) d_max, within the
env's longest step when d_max <= 2 correction_m, and u = 0 is the feedforward print.

The loss is the settled shape (`shape_loss`): the mean squared distance of the settled centre line
to the curve, a p = 4 mean that weighs the worst part (the tip), the distance of the curve to the
strand (it must reach the top), and a barrier before the env's tear limit. It is differentiated
through the whole print and settle of `fp_jax.learn.model_print` (substeps on a fixed arc-length
grid, so segment emission does not make the loss a staircase). Optimiser: Adam with a cosine step
decay and backtracking (a step that made the plan worse is retaken from the best plan at half the
length), restarts vmapped, the best iterate of each restart kept (`make_planner`). Reported beside
it: the settled deviation (m) and Eq. 12 of the settled camera state in the model.

`make_cem` and `make_fd` search the same u with the same loss by the cross-entropy method and by
central finite differences, so the three can be compared on the same number of model prints.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from fp_jax.learn import model_print
from fp_jax.task import curves, rollout
from fp_jax.task.env import TEAR_FRACTION


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    """Settings of the plan parameterisation, the loss and the search (lengths m, speeds as
    fractions of ve).

    offset_max_m: largest target offset per axis; step_offset_max_m: largest change of the
    offset from one move to the next, per axis (<= 2 env.correction_m); speed_min_frac,
    speed_max_frac: the speed range (default: the env's limits); scale_m: the length that
    normalises the loss; max_weight, cover_weight: weights of the p = 4 term and of the curve's
    distance to the strand; restarts / iterations / learning_rate / init_spread: the gradient
    search (starts: u0, u0 at the slowest speed, then u0 + init_spread N(0, 1)); backtrack: after
    a step that made the plan worse, the next step starts from the best plan with half the step
    length (grown by 1.5 after each better one, up to the schedule's); wall_m: softness of the
    workspace walls."""

    offset_max_m: float = 0.008
    step_offset_max_m: float = 0.0015
    speed_min_frac: float | None = None
    speed_max_frac: float | None = None
    scale_m: float = 1e-3
    max_weight: float = 0.5
    cover_weight: float = 1.0
    restarts: int = 4
    iterations: int = 30
    learning_rate: float = 0.1
    backtrack: bool = True
    init_spread: float = 0.3
    wall_m: float = 2.5e-4

    def check(self, env) -> "PlanConfig":
        """ValueError naming the setting that does not fit `env`; returns self."""
        for name in ("offset_max_m", "step_offset_max_m", "scale_m", "learning_rate", "wall_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"PlanConfig.{name} must be a finite number > 0, got {v}")
        if self.step_offset_max_m > 2.0 * env.correction_m + 1e-12:
            raise ValueError(f"PlanConfig.step_offset_max_m {self.step_offset_max_m} m exceeds 2 x the env's "
                             f"correction_m ({2 * env.correction_m} m): a step could pass the env's longest step")
        lo, hi = self.speed_range(env)
        if not env.v_min_frac <= lo < hi <= env.v_max_frac:
            raise ValueError(f"the plan's speed range [{lo}, {hi}] x ve must lie in the env's "
                             f"[{env.v_min_frac}, {env.v_max_frac}] and not be empty")
        if not lo <= 1.0 <= hi:
            raise ValueError(f"the plan's speed range [{lo}, {hi}] x ve must contain ve (u = 0 is the feedforward)")
        if self.restarts < 1 or self.iterations < 1:
            raise ValueError("PlanConfig needs restarts >= 1 and iterations >= 1")
        if min(self.max_weight, self.cover_weight, self.init_spread) < 0:
            raise ValueError("PlanConfig weights and init_spread must be >= 0")
        return self

    def speed_range(self, env) -> tuple[float, float]:
        lo = env.v_min_frac if self.speed_min_frac is None else self.speed_min_frac
        hi = env.v_max_frac if self.speed_max_frac is None else self.speed_max_frac
        return float(lo), float(hi)

    def path_max_m(self, env, points) -> float:
        """The longest nozzle path a plan can have (m): sum of |P_t - P_{t-1}| + sqrt(2) d_max."""
        p = np.asarray(points, np.float64)
        steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
        return float(np.sum(steps) + len(steps) * math.sqrt(2.0) * self.step_offset_max_m) * 1.001


def _walls(env, params, cfg: PlanConfig):
    """(lo (2,), hi (2,)) m: the box targets stay strictly inside (workspace, bed clearance as the
    env's clip, one wall softness inside)."""
    ws = env.workspace
    r = params.pla.nozzle_radius
    bed = -r if params.sim.cfg.bed_z is None else params.sim.cfg.bed_z
    lo = jnp.stack([jnp.float32(ws.x_min_m), jnp.maximum(jnp.float32(ws.z_min_m), bed + 2.0 * r)]) + cfg.wall_m
    hi = jnp.array([ws.x_max_m, ws.z_max_m], jnp.float32) - cfg.wall_m
    return lo, hi


def _soft_box(x, lo, hi, width):
    """lo + w softplus((x - lo) / w) - w softplus((x - hi) / w): smooth, 1-Lipschitz, in (lo, hi),
    the identity well inside."""
    return lo + width * (jax.nn.softplus((x - lo) / width) - jax.nn.softplus((x - hi) / width))


def decode(env, params, cfg: PlanConfig, u) -> jax.Array:
    """Actions (n, 3) [x, z (m), v (m/s)] of the plan u (n, 3) (module docstring)."""
    u = jnp.asarray(u, jnp.float32)
    d, o_max = cfg.step_offset_max_m, cfg.offset_max_m
    c = jnp.cumsum(d * jnp.tanh(u[:, :2]), axis=0)
    offsets = o_max * jnp.tanh(c / o_max)
    lo, hi = _walls(env, params, cfg)
    targets = _soft_box(params.points[1:] + offsets, lo, hi, cfg.wall_m)
    a, b = cfg.speed_range(env)
    b0 = math.log((1.0 - a) / (b - 1.0)) if a < 1.0 < b else (20.0 if b == 1.0 else -20.0)
    v = env.ve * (a + (b - a) * jax.nn.sigmoid(u[:, 2] + b0))
    return jnp.concatenate([targets, v[:, None]], -1)


def _distance_to_strand(points, nodes, mask):
    """(K,) distance (m) of points (K, 2) to the strand's extruded segments (nodes (N+1, 2))."""
    a, b = nodes[:-1][None], nodes[1:][None]
    p = points[:, None, :]
    ab = b - a
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
    d2 = jnp.sum(jnp.square(p - (a + t[..., None] * ab)), -1)
    return jnp.sqrt(jnp.min(jnp.where(mask[None], d2, 1.0), axis=1) + 1e-14)


@struct.dataclass
class Shape:
    """How a settled strand fits the curve: the loss and what is reported beside it."""

    loss: jax.Array  # () the planning loss (dimensionless)
    dev_mean_m: jax.Array  # () mean distance of the strand's nodes to the curve (as settled_deviation)
    dev_max_m: jax.Array  # () their max
    cover_m: jax.Array  # () RMS distance of the curve to the strand
    max_gap_m: jax.Array  # () largest neighbour gap of the print


def shape_loss(env, cfg: PlanConfig, poly, nodes, mask, max_gap) -> Shape:
    """The settled-shape loss of a strand (nodes (N+1, 2) m, mask (N,)) against the dense curve
    `poly` (M, 2) m (module docstring). A non-finite strand has an infinite loss."""
    m = mask.astype(jnp.float32)
    cnt = jnp.maximum(jnp.sum(m), 1.0)
    d = curves.distance_to_polyline(nodes[1:], poly)
    d2 = jnp.sum(m * d * d) / cnt
    d4 = jnp.sum(m * d**4) / cnt
    dc = _distance_to_strand(poly, nodes, mask)
    cover2 = jnp.mean(dc * dc)
    s2 = cfg.scale_m**2
    tear = TEAR_FRACTION * env.segment_length
    barrier = 100.0 * jnp.square(jax.nn.relu(max_gap / tear - 0.5))
    loss = (d2 + cfg.cover_weight * cover2 + cfg.max_weight * jnp.sqrt(d4 + 1e-30)) / s2 + barrier
    ok = jnp.isfinite(loss) & jnp.all(jnp.isfinite(nodes))
    return Shape(loss=jnp.where(ok, loss, jnp.inf), dev_mean_m=jnp.sum(m * d) / cnt, dev_max_m=jnp.max(m * d),
                 cover_m=jnp.sqrt(cover2), max_gap_m=max_gap)


def make_objective(env, model: model_print.Model, cfg: PlanConfig):
    """`objective(params, u, pla) -> Shape` of one model print of the plan u on plant `pla`
    (params: the task's `EnvParams`: strand, camera, curve points)."""
    poly = curves.dense_polyline(env.curve, 128)

    def objective(params, u, pla):
        state, _ = model_print.simulate(model, params, pla, decode(env, params, cfg, u))
        nodes, mask = model_print.settled_shape(params, state)
        return shape_loss(env, cfg, poly, nodes, mask, state.max_gap)

    return objective


def settled_reward(env, params, model: model_print.Model, cfg: PlanConfig, u, pla) -> jax.Array:
    """Eq. 12 of the settled camera state of the plan u in the model (the env's last-step score)."""
    actions = decode(env, params, cfg, u)
    state, _ = model_print.simulate(model, params, pla, actions)
    nodes, mask = model_print.settled_shape(params, state)
    _, centre, weight = model_print.camera_state(params, nodes, state.radius, mask, actions[-1, :2])
    return rollout.score(params, centre, weight, env.n_steps)


@struct.dataclass
class Search:
    """Outcome of a plan search: the best plan and the trace (loss per model print)."""

    u: jax.Array  # (n, 3) best plan
    shape: Shape  # its settled shape in the model
    losses: jax.Array  # (B,) loss of every model print in the order they ran (inf: diverged)
    best_so_far: jax.Array  # (B,) best loss after each print
    # gradient searches: the plan of every model print (B, n, 3) and the loss's gradient there
    # (zeros where the loss or gradient is not finite), in the same order; None for the others
    iterates: jax.Array | None = None
    grads: jax.Array | None = None


def _trace(losses):
    flat = jnp.reshape(losses, (-1,))
    flat = jnp.where(jnp.isfinite(flat), flat, jnp.inf)
    return flat, jax.lax.cummin(flat)


def descend(value_and_grad, u0, cfg: PlanConfig):
    """Adam on `value_and_grad(u) -> (Shape, gradient)` from u0 for cfg.iterations steps (cosine
    step decay from cfg.learning_rate; with cfg.backtrack, a step that made the plan worse is
    retaken from the best plan at half the length, and the length grows by 1.5 after each better
    one, up to the schedule's). Returns (best u, its Shape, loss of every iterate (iterations,),
    the iterates (iterations, *u0.shape), the gradient at each)."""
    opt = optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, cfg.iterations, alpha=0.1))

    def body(carry, _):
        u, st, best_u, best, scale = carry
        here = u
        shape, g = value_and_grad(u)
        better = shape.loss < best.loss
        best_u = jnp.where(better, u, best_u)
        best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), shape, best)
        upd, st = opt.update(g, st, u)
        if cfg.backtrack:
            scale = jnp.where(better, jnp.minimum(1.0, 1.5 * scale), 0.5 * scale)
            u = best_u
        return (u + scale * upd, st, best_u, best, scale), (shape.loss, here, g)

    u0 = jnp.asarray(u0, jnp.float32)
    inf = Shape(*(jnp.float32(jnp.inf),) * 5)
    (_, _, best_u, best, _), (losses, us, grads) = jax.lax.scan(
        body, (u0, opt.init(u0), u0, inf, jnp.float32(1.0)), None, length=cfg.iterations)
    return best_u, best, losses, us, grads


def make_planner(env, model: model_print.Model, cfg: PlanConfig):
    """`planner(params, pla, u0 (n, 3), key) -> Search`: Adam on the shape loss (`descend`) from
    u0, from u0 at the slowest speed and from perturbed starts (`restarts` in all), vmapped;
    iterations x restarts model prints (each with its gradient). Jittable."""
    objective = make_objective(env, model, cfg)

    def value_and_grad(params, u, pla):
        def loss_and_shape(x):
            shape = objective(params, x, pla)
            return shape.loss, shape

        (loss, shape), g = jax.value_and_grad(loss_and_shape, has_aux=True)(u)
        ok = jnp.isfinite(loss) & jnp.all(jnp.isfinite(g))
        return shape, jnp.where(ok, g, 0.0)

    def one(params, u0, pla):
        return descend(lambda u: value_and_grad(params, u, pla), u0, cfg)

    def planner(params, pla, u0, key):
        u0 = jnp.asarray(u0, jnp.float32)
        slow = u0.at[:, 2].set(-4.0)  # the slowest print: more cooling per millimetre
        noise = cfg.init_spread * jax.random.normal(key, (cfg.restarts,) + u0.shape)
        starts = jnp.concatenate([u0[None], slow[None], u0[None] + noise], 0)[: cfg.restarts]
        best_u, best, losses, us, grads = jax.vmap(one, in_axes=(None, 0, None))(params, starts, pla)
        k = jnp.argmin(best.loss)
        flat, running = _trace(losses.T)  # print order: iteration by iteration, restarts side by side

        def in_order(x):
            return jnp.reshape(jnp.swapaxes(x, 0, 1), (-1,) + u0.shape)

        return Search(u=best_u[k], shape=jax.tree_util.tree_map(lambda x: x[k], best), losses=flat,
                      best_so_far=running, iterates=in_order(us), grads=in_order(grads))

    return planner


def make_cem(env, model: model_print.Model, cfg: PlanConfig, population: int, generations: int,
             elite_frac: float = 0.25, smoothing: float = 0.3):
    """`cem(params, pla, u0, key) -> Search`: the cross-entropy method on the same u and loss, a Gaussian
    over u (mean u0, std init_spread, at least 1) refitted to the elite each generation;
    population x generations model prints (forward only), the population vmapped."""
    if population < 2 or generations < 1 or not 0 < elite_frac <= 1:
        raise ValueError("CEM needs population >= 2, generations >= 1 and 0 < elite_frac <= 1")
    objective = make_objective(env, model, cfg)
    n_elite = max(1, int(round(elite_frac * population)))

    def cem(params, pla, u0, key):
        u0 = jnp.asarray(u0, jnp.float32)
        std0 = jnp.full_like(u0, max(cfg.init_spread, 1.0))

        def gen(carry, k):
            mean, std, best_u, best = carry
            cand = mean[None] + std[None] * jax.random.normal(k, (population,) + u0.shape)
            cand = cand.at[0].set(mean)
            shapes = jax.vmap(objective, in_axes=(None, 0, None))(params, cand, pla)
            loss = jnp.where(jnp.isfinite(shapes.loss), shapes.loss, jnp.inf)
            order = jnp.argsort(loss)
            elite = cand[order[:n_elite]]
            i = order[0]
            better = loss[i] < best.loss
            best_u = jnp.where(better, cand[i], best_u)
            best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a[i], b), shapes, best)
            mean = smoothing * mean + (1 - smoothing) * jnp.mean(elite, 0)
            std = smoothing * std + (1 - smoothing) * (jnp.std(elite, 0) + 1e-3)
            return (mean, std, best_u, best), loss

        inf = Shape(*(jnp.float32(jnp.inf),) * 5)
        keys = jax.random.split(key, generations)
        (_, _, best_u, best), losses = jax.lax.scan(gen, (u0, std0, u0, inf), keys)
        flat, running = _trace(losses)
        return Search(u=best_u, shape=best, losses=flat, best_so_far=running)

    return cem


def make_fd(env, model: model_print.Model, cfg: PlanConfig, steps: int, eps: float = 0.05):
    """`fd(params, pla, u0, key) -> Search`: Adam (the planner's schedule) on central finite differences
    of the loss in u (step `eps`), 2 * 3n + 1 model prints per step (vmapped)."""
    if steps < 1 or not eps > 0:
        raise ValueError("FD needs steps >= 1 and eps > 0")
    objective = make_objective(env, model, cfg)
    opt = optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, steps, alpha=0.1))

    def fd(params, pla, u0, key):
        del key
        u0 = jnp.asarray(u0, jnp.float32)
        p = u0.size
        basis = jnp.eye(p, dtype=jnp.float32).reshape((p,) + u0.shape) * eps

        def body(carry, _):
            u, st, best_u, best = carry
            cand = jnp.concatenate([u[None], u[None] + basis, u[None] - basis], 0)
            shapes = jax.vmap(objective, in_axes=(None, 0, None))(params, cand, pla)
            loss = jnp.where(jnp.isfinite(shapes.loss), shapes.loss, jnp.inf)
            g = ((loss[1:p + 1] - loss[p + 1:]) / (2 * eps)).reshape(u0.shape)
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            i = jnp.argmin(loss)
            better = loss[i] < best.loss
            best_u = jnp.where(better, cand[i], best_u)
            best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a[i], b), shapes, best)
            upd, st = opt.update(g, st, u)
            return (optax.apply_updates(u, upd), st, best_u, best), loss

        inf = Shape(*(jnp.float32(jnp.inf),) * 5)
        (_, _, best_u, best), losses = jax.lax.scan(body, (u0, opt.init(u0), u0, inf), None, length=steps)
        flat, running = _trace(losses)
        return Search(u=best_u, shape=best, losses=flat, best_so_far=running)

    return fd
