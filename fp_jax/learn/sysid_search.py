"""The least-squares search of `fp_jax.learn.sysid`: a screen, then a fan Levenberg-Marquardt on
the box [0, 1]^P, with every model evaluation at one call site.

The residuals come from `evaluate(U (E, P)) -> (E, R)`, a batch of E = starts x 2P points
(vmapped model prints). One `lax.while_loop` round evaluates one batch, so the model is traced
and compiled once, whatever the number of rounds. A round is, per start, one of:

- screen: the next E points of the screen (the first rounds; then start j from the best point of
  stratum j, or the starts from the best `starts` points);
- jacobian: the central-difference stencil u +- h e_i (2P points) at the current point;
- fan: 2P trial points from the current point: Levenberg-Marquardt steps for a ladder of damping
  values (lam x `LADDER`) and steps of +-reach and +-reach/3 along the weakest eigenvector of
  J^T J (the flat valley, where a damped step moves least; with P > 4 the next-weakest ones fill
  the 2P points). The best of them is taken if it lowers the cost (lam becomes its rung's, reach
  doubles if a valley step won); if none does, lam x 10 and reach / 2. A move is followed by a
  jacobian round at the new point;
- probe: at a point where the search would stop (converged: the Gauss-Newton decrease predicted
  there, 0.5 g^T (J^T J)^-1 g, is at most `tol` px^2; or lam above `lam_max`: no descent found),
  2P points at +-1 (then +-3, ...) times the 1-sigma distance along every eigenvector of J^T J.
  A curved or rugged valley is flatter, or lower, at a distance than its curvature at the point
  says: a probe point lower by more than `tol` restarts the descent from there.

A start stops after its last probe round finds nothing, or when the round budget is spent (a
move is always followed by its jacobian, so the returned jacobian is the fit's). Every evaluated
point and its cost is returned: the report (`fp_jax.learn.sysid.curvature`) takes how far the
points within noise of the best cost reach as a measured lower bound of the uncertainty. Pure
functions over arrays; jittable.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

LADDER = (1e-2, 1.0, 1e2, 1e4)
"""Damping multipliers of the fan's Levenberg-Marquardt trial steps."""


@struct.dataclass
class Search:
    """Outcome per start (leading axis S) and of the screen (normalised coordinates)."""

    u: jax.Array  # (S, P) where each start ended
    r: jax.Array  # (S, R) residuals there
    jac: jax.Array  # (S, R, P) jacobian there
    cost: jax.Array  # (S,) 0.5 sum r^2
    predicted: jax.Array  # (S,) Gauss-Newton decrease still predicted at the end (px^2)
    converged: jax.Array  # (S,) bool: predicted <= tol
    history: jax.Array  # (S, 2 iterations + probes + 2) cost at the start and after each later round
    rounds: jax.Array  # () rounds run
    screen_cost: jax.Array  # (M,)
    evals_u: jax.Array  # (rounds x E, P) every point evaluated (rounds not run: cost inf)
    evals_cost: jax.Array  # (rounds x E,)


def stencil(u, h):
    """(2P, P) central-difference points u + h e_i (rows 0..P-1), then u - h e_i."""
    eye = h * jnp.eye(u.shape[-1], dtype=u.dtype)
    return jnp.concatenate([u[None] + eye, u[None] - eye], 0)


def secant_stencil(u, steps):
    """((2P, P) points u + (hi_i - u_i) e_i (rows 0..P-1), then u + (lo_i - u_i) e_i; (P,) spans
    hi - lo) with hi, lo = u +- steps clipped to the box [0, 1]: `secant_jacobian`'s points."""
    eye = jnp.eye(u.shape[-1], dtype=u.dtype)
    hi = jnp.clip(u + jnp.asarray(steps, u.dtype), 0.0, 1.0)
    lo = jnp.clip(u - jnp.asarray(steps, u.dtype), 0.0, 1.0)
    return jnp.concatenate([u[None] + eye * (hi - u)[None], u[None] + eye * (lo - u)[None]], 0), hi - lo


def secant_jacobian(res, span):
    """(R, P) secant slopes (r(hi) - r(lo)) / (hi - lo) from the residuals (2P, R) at the
    `secant_stencil` points (a zero span, a parameter pinned on both sides: slope 0)."""
    p = res.shape[0] // 2
    span = jnp.asarray(span, res.dtype)
    ok = (span > 0)[:, None]
    return jnp.where(ok, (res[:p] - res[p:]) / jnp.where(ok, span[:, None], 1.0), 0.0).T


def central_jacobian(res, h):
    """(R, P) jacobian from the residuals (2P, R) at the `stencil` points."""
    p = res.shape[0] // 2
    return ((res[:p] - res[p:]) / (2.0 * h)).T


def _free(u, g):
    """1 for coordinates not held on a bound by a gradient pointing out of the box."""
    held = ((u <= 0.0) & (g > 0)) | ((u >= 1.0) & (g < 0))
    return (~held).astype(u.dtype)


def _lm_step(jtj, g, free, lam):
    """Projected, damped Gauss-Newton step -(J^T J + lam diag)^-1 g on the free coordinates."""
    p = g.shape[0]
    eye = jnp.eye(p, dtype=g.dtype)
    d = jnp.diag(jtj) + 1e-6 * jnp.trace(jtj) / p + 1e-12
    a = (jtj + lam * jnp.diag(d)) * jnp.outer(free, free) + jnp.diag(1.0 - free) + 1e-12 * eye
    return -jnp.linalg.solve(a, g * free) * free


def predicted_decrease(jac, r, u):
    """Gauss-Newton decrease 0.5 g^T (J^T J)^-1 g (px^2) at u, on the free coordinates."""
    jtj, g = jac.T @ jac, jac.T @ r
    step = _lm_step(jtj, g, _free(u, g), 1e-6)
    return -(g @ step) - 0.5 * step @ jtj @ step


def _fan(u, r, jac, lam, reach):
    """(2P, P) trial points of a fan round (module docstring) and the damping of each."""
    p = u.shape[0]
    jtj, g = jac.T @ jac, jac.T @ r
    free = _free(u, g)
    lams = lam * jnp.asarray(LADDER, u.dtype)
    steps = jax.vmap(lambda l: _lm_step(jtj, g, free, l))(lams)
    big = 1e6 * (jnp.trace(jtj) + 1.0)  # held coordinates are never the weak direction
    _, v = jnp.linalg.eigh(jtj * jnp.outer(free, free) + jnp.diag(1.0 - free) * big)
    lengths = reach * jnp.asarray([1.0, -1.0, 1.0 / 3.0, -1.0 / 3.0], u.dtype)
    # the weakest direction first; with more than 4 parameters the next-weakest fill the 2P rows
    n_dirs = max(1, -(-(2 * p - len(LADDER)) // len(lengths)))
    valley = (lengths[None, :, None] * v[:, :n_dirs].T[:, None, :]).reshape(-1, p)
    steps = jnp.concatenate([steps, valley], 0)[: 2 * p]
    trial = jnp.clip(u + jnp.clip(steps, -0.3, 0.3), 0.0, 1.0)
    lam_of = jnp.concatenate([lams, jnp.full(valley.shape[0], lam, u.dtype)])[: 2 * p]
    is_weak = jnp.arange(2 * p) >= len(LADDER)
    return trial, lam_of, is_weak


def _probe(u, jac, sigma, level, h):
    """(2P, P) points u +- 3^level s_k v_k along every eigenvector v_k of J^T J, s_k = sigma /
    sqrt(w_k) its 1-sigma distance (where the quadratic model predicts a cost 0.5 sigma^2 higher),
    within [h, 0.5]: where the cost is flatter than its curvature at the fit says, or lower."""
    w, v = jnp.linalg.eigh(jac.T @ jac)
    dist = jnp.clip(sigma / jnp.sqrt(jnp.maximum(w, 1e-12)), h, 0.5) * 3.0 ** level
    steps = (v * dist[None, :]).T  # (P, P): row k = s_k v_k
    return jnp.clip(jnp.concatenate([u + steps, u - steps], 0), 0.0, 1.0)


def search(evaluate, screen_u, starts: int, iterations: int, h: float, damping: float, tol: float, sigma: float,
           probes: int = 2, stratum=None, r_size: int | None = None, lam_max: float = 1e8,
           reach0: float = 0.1) -> Search:
    """Screen `screen_u` (M, P), then the fan Levenberg-Marquardt from its best `starts` points (with
    `stratum` (M,) ints in [0, starts): start j from the best point of stratum j) with at most
    `iterations` fan rounds (plus their jacobian rounds) and `probes` probe rounds at a stopping
    point (module docstring). r_size: residuals per point (default: traced from `evaluate`)."""
    m, p = screen_u.shape
    b = 2 * p
    e = starts * b
    n_screen = -(-m // e)
    pad = jnp.concatenate([screen_u, jnp.tile(screen_u[:1], (n_screen * e - m, 1))], 0)
    max_rounds = n_screen + 1 + 2 * iterations + probes
    r_shape = jax.eval_shape(evaluate, pad[:e]).shape[-1] if r_size is None else int(r_size)
    f32 = screen_u.dtype
    state = {
        "k": jnp.int32(0), "u": jnp.tile(screen_u[:1], (starts, 1)), "r": jnp.zeros((starts, r_shape), f32),
        "jac": jnp.zeros((starts, r_shape, p), f32), "cost": jnp.full(starts, jnp.inf, f32),
        "lam": jnp.full(starts, damping, f32), "reach": jnp.full(starts, reach0, f32),
        "need_jac": jnp.ones(starts, bool), "probing": jnp.zeros(starts, bool),
        "level": jnp.zeros(starts, jnp.int32), "done": jnp.zeros(starts, bool),
        "screen_r": jnp.zeros((n_screen * e, r_shape), f32),
        "history": jnp.full((starts, max_rounds + 1), jnp.inf, f32),
        "evals_u": jnp.zeros((max_rounds * e, p), f32), "evals_cost": jnp.full(max_rounds * e, jnp.inf, f32),
    }

    def points(s):
        stencils = jax.vmap(lambda u: stencil(u, h))(s["u"])  # (S, 2P, P)
        fan, lam_of, is_weak = jax.vmap(_fan)(s["u"], s["r"], s["jac"], s["lam"], s["reach"])
        probe = jax.vmap(lambda u, j, lv: _probe(u, j, sigma, lv, h))(s["u"], s["jac"], s["level"])
        lm = jnp.where(s["need_jac"][:, None, None], stencils, jnp.where(s["probing"][:, None, None], probe, fan))
        scr = jax.lax.dynamic_slice_in_dim(pad, jnp.minimum(s["k"], n_screen - 1) * e, e).reshape(starts, b, p)
        return jnp.where(s["k"] < n_screen, scr, lm), lam_of, is_weak

    def body(s):
        u_eval, lam_of, is_weak = points(s)
        res = evaluate(u_eval.reshape(e, p))
        res = jnp.where(jnp.isfinite(res), res, 1e3).reshape(starts, b, -1)
        c = 0.5 * jnp.sum(res * res, axis=-1)  # (S, 2P)
        k = s["k"]
        in_screen, last_screen = k < n_screen, k == n_screen - 1
        active = ~s["done"] & ~in_screen
        # screen rounds: the costs land in evals; after the last one, start from the best
        evals_u = jax.lax.dynamic_update_slice_in_dim(s["evals_u"], u_eval.reshape(e, p), k * e, 0)
        evals_cost = jax.lax.dynamic_update_slice_in_dim(s["evals_cost"], c.reshape(-1), k * e, 0)
        at = jnp.minimum(k, n_screen - 1) * e
        scr_r = jnp.where(in_screen, jax.lax.dynamic_update_slice_in_dim(s["screen_r"], res.reshape(e, -1), at, 0),
                          s["screen_r"])
        scr_c = evals_cost[: n_screen * e]
        scr_c = jnp.where(jnp.arange(n_screen * e) < m, scr_c, jnp.inf)
        if stratum is None:
            best = jnp.argsort(scr_c)[:starts]
        else:
            mine = jnp.asarray(stratum)[None, :] == jnp.arange(starts)[:, None]  # (S, M)
            best = jnp.argmin(jnp.where(mine, scr_c[None, :m], jnp.inf), axis=1)
        # a jacobian round
        got_jac = s["need_jac"] & active
        jac = jnp.where(got_jac[:, None, None], jax.vmap(lambda x: central_jacobian(x, h))(res), s["jac"])
        # a fan or probe round: the best point, if it lowers the cost (a probe: by more than tol)
        i = jnp.argmin(c, axis=1)
        c_best = jnp.take_along_axis(c, i[:, None], 1)[:, 0]
        trial = active & ~s["need_jac"]
        probe = trial & s["probing"]
        better = trial & (c_best < s["cost"] - jnp.where(s["probing"], tol, 0.0))
        failed = trial & ~better
        won_weak = jnp.take_along_axis(is_weak, i[:, None], 1)[:, 0] & ~probe
        take = lambda x: jnp.take_along_axis(x, i[:, None, None], 1)[:, 0]  # noqa: E731
        u_new = jnp.where(better[:, None], take(u_eval), s["u"])
        r_new = jnp.where(better[:, None], take(res), s["r"])
        lam_won = jnp.take_along_axis(lam_of, i[:, None], 1)[:, 0]
        fan_fail = failed & ~probe
        lam = jnp.where(better & ~won_weak & ~probe, lam_won / 3.0, jnp.where(fan_fail, s["lam"] * 10.0, s["lam"]))
        lam = jnp.where(better & probe, damping, lam)
        reach = jnp.where(better & won_weak, 2.0 * s["reach"], jnp.where(fan_fail, 0.5 * s["reach"], s["reach"]))
        reach = jnp.clip(reach, 1e-3, 0.5)
        cost = jnp.where(better, c_best, s["cost"])
        need_jac = better | (s["need_jac"] & ~active)
        level = jnp.where(probe & ~better, s["level"] + 1, s["level"])
        probing = s["probing"] & ~better
        u_new = jnp.where(last_screen, pad[best], u_new)
        r_new = jnp.where(last_screen, scr_r[best], r_new)
        cost = jnp.where(last_screen, scr_c[best], cost)
        need_jac = need_jac | last_screen
        # at a stopping point (converged, or no descent): probe; stop when the probes find nothing
        pred = jax.vmap(predicted_decrease)(jac, r_new, u_new)
        at_rest = active & ~need_jac & ~probing & ((pred <= tol) | (lam > lam_max))
        probing = probing | at_rest
        rounds_left = max_rounds - (k + 1)
        stop = active & ~need_jac & ((probing & (level >= probes)) | (rounds_left < 1) | (~probing & (rounds_left < 2)))
        out = dict(s, k=k + 1, u=u_new, r=r_new, jac=jac, cost=cost, lam=lam, reach=reach, need_jac=need_jac,
                   probing=probing, level=level, done=s["done"] | stop, screen_r=scr_r, evals_u=evals_u,
                   evals_cost=evals_cost,
                   history=s["history"].at[:, k + 1].set(jnp.where(in_screen & ~last_screen, jnp.inf, cost)))
        return out

    def cond(s):
        return (s["k"] < max_rounds) & ~jnp.all(s["done"])

    s = jax.lax.while_loop(cond, body, state)
    # rounds not run repeat the final cost
    hist = jnp.where(jnp.arange(max_rounds + 1)[None] > s["k"], s["cost"][:, None], s["history"])
    pred = jax.vmap(predicted_decrease)(s["jac"], s["r"], s["u"])
    return Search(u=s["u"], r=s["r"], jac=s["jac"], cost=s["cost"], predicted=pred, converged=pred <= tol,
                  history=hist[:, n_screen:], rounds=s["k"], screen_cost=s["evals_cost"][:m],
                  evals_u=s["evals_u"], evals_cost=s["evals_cost"])
