"""System identification of the printing plant from what the camera saw.

Given prints (their applied actions and the camera's state vectors after every move, the last one
of the settled strand; `fp_jax.task.rollout.PrintRecord` fields, from the OpenCV path on a rig or
the soft rasteriser on the simulated one), fit plant parameters (`PLA` fields with a range in
`fp_jax.sim.plants.RANGES`; by default h_conv, viscosity_extrude, t_extrude and modulus_rubber)
so that model prints of the same actions (`fp_jax.learn.model_print`, rendered by the same
rasteriser on the same visible rows) give the same states.

Residuals (`frame_residuals`, pixels): every image row with filament is a point (column, row);
each observed point's distance to the nearest model point and each model point's to the nearest
observed one (a chamfer distance: a fold that moves by a row moves points by a pixel, where a
row-wise difference would jump by the branches' distance). In-print frames go through a
pseudo-Huber map; the settled frame, which carries most of the sag but is chaotic once a strand
collapses onto itself or the bed, through a saturating Cauchy map, so a settled shape the model
cannot reproduce weighs little. Where the prints carry the settled strand's 2-D reading
(`PrintRecord.trace_px / trace_valid`, `fp_jax.perception.trace`: it follows a strand that folds
or curls over, which one column per row misreads), every traced point's distance to the model's
settled centre line (projected into the image) and the traced end's distance to the model's tip
are residuals too, through the same Cauchy map (`trace_residuals`). Parameters live in their
normalised coordinates u in [0, 1] (log scale where the range is), so the bounds are the sourced
ranges.

Search (`fp_jax.learn.sysid_search`): a screen, then a fan Levenberg-Marquardt from `starts`
screened plants, with trial points along the weakest Fisher direction and probes at +-1 and +-3
sigma along every one where it would stop; every model print runs in one vmapped batch of
starts x 2P points inside one loop, so the model compiles once. The screen is a regular grid over
h_conv (`grid_name`) with the other parameters nominal: sag grows roughly as (v / h)^4, so the
cost's basin is narrow in h_conv (about +-15 % on the leaning line) and flat beyond it, where a
local search from a random start stalls. With several starts, start j begins from the best grid
point with the melt temperature (`strata_name`) in the j-th slice of its range: the settled
shape leaves a flat valley along (viscosity, T_extrude) with separate basins (on the leaning
line of `tests/test_sysid.py`, 11 C apart at costs within 0.02 px^2), and one start finds one.
Jacobians are central differences in u: the strand's chain solver has a reverse-mode derivative
only (no jvp), and a reverse-mode jacobian would take one pass per residual row; the fitted
parameters are few.

What the data pins down (`curvature`): the Gauss-Newton Fisher information J^T J / sigma^2 at the
fit, in normalised coordinates, with a Gaussian prior of the range's uniform width (a direction
the data leaves flat keeps the prior's width): the marginal 1-sigma of the fitted parameters and,
with the jacobian over all ranged parameters, of each of them, and the eigen-directions. sigma is
the fit's RMS residual, floored at `sigma_px` (the camera path's per-row scatter). The reported
1-sigma also holds the optimisation error: the remaining Gauss-Newton step, and how far the
evaluated points within noise of the best cost reach (a valley flatter than its curvature at the
fit). With the jacobian over every ranged parameter (`make_jacobian` with `consider_steps`: local
differences in the fitted parameters, secants over their plausible spread in the others), the
1-sigma also holds what the parameters that were not fitted do to the fit over their ranges while
they are held at assumed values (a consider analysis, `consider_error`): the cooling sees
h (T - T_air), so a room warmer than the held air temperature reads as a smaller h_conv. Secants,
because the model print is not smooth at the 1 % scale: on a held-out plant of the leaning line a
local derivative of the air temperature moved h_conv by 0.3 % per plausible spread, the secant
over that spread by 3 % (benchmarks/README.md). A parameter counts as identified when
the fit has converged in it (remaining step within its noise-limited 1-sigma) and its 1-sigma is
at most `resolution` of its value (log ranges) or of its range width (linear ranges).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fp_jax.learn import model_print, sysid_search
from fp_jax.perception import camera as camera_lib
from fp_jax.perception import raster
from fp_jax.sim import plants
from fp_jax.sim.material import PLA

FIT_NAMES = ("h_conv", "viscosity_extrude", "t_extrude", "modulus_rubber")
"""The parameters fitted by default: cooling, melt viscosity, melt temperature, rubbery modulus (with the
viscosity it sets where the melt stops flowing; left at the nominal value it biases the viscosity)."""

MACHINE = ("nozzle_radius",)
"""Ranged `PLA` fields that are the machine's (known to the user), not identified."""

REPORT_NAMES = tuple(n for n in plants.RANGES if n in {f.name for f in dataclasses.fields(PLA)} and n not in MACHINE)
"""Every plant `PLA` field with a range (`fp_jax.sim.plants.RANGES`): their identifiability is reported."""


@dataclasses.dataclass(frozen=True)
class SysIdConfig:
    """Settings of the identification (pixels where a unit is given)."""

    names: tuple = FIT_NAMES
    screen: int = 12  # forward prints of the screen at least (rounded up to whole batches)
    starts: int = 3  # Levenberg-Marquardt starts (one per slice of strata_name, from its best screened plant)
    iterations: int = 8  # at most this many fan rounds per start (each move adds a jacobian round)
    converge: float = 0.5  # converged: predicted decrease <= converge x 0.5 sigma_px^2 (half of 1 sigma's)
    probes: int = 2  # probe rounds at a stopping point (+-1, +-3 sigma along each Fisher eigenvector)
    huber_px: float = 2.0  # scale of the robust column residual
    presence_weight: float = 1.0  # residual of a row seen by only one of camera and model
    sigma_px: float = 0.5  # floor of the residual scale in the curvature
    damping: float = 1e-2  # initial Levenberg-Marquardt damping (relative to diag J^T J)
    resolution: float = 0.05  # identified: 1-sigma <= resolution x value (log) or x range width
    fd_step: float = 0.01  # central-difference step of the jacobian, normalised coordinates
    settled_weight: float = 1.0  # weight of the settled frame (0: in-print frames only, no settle simulated)
    settled_scale_px: float = 3.0  # scale of the settled frame's saturating (Cauchy) loss
    trace_weight: float = 1.0  # weight of the settled 2-D reading, where the prints have one (0: unused)
    grid_name: str = "h_conv"  # the screen is a grid over this fitted parameter (others nominal); else random
    strata_name: str = "t_extrude"  # with several starts: one per slice of this parameter's range

    def check(self) -> "SysIdConfig":
        """ValueError naming the setting; returns self."""
        if not self.names or len(set(self.names)) != len(self.names):
            raise ValueError(f"SysIdConfig.names must be distinct parameter names, got {self.names}")
        for n in self.names:
            if n not in REPORT_NAMES:
                raise ValueError(f"cannot fit {n!r}: the fitted names are plant PLA fields with a range in "
                                 f"fp_jax.sim.plants.RANGES: {list(REPORT_NAMES)}")
        if self.screen < 1 or not 1 <= self.starts <= self.screen or self.iterations < 0 or self.probes < 0:
            raise ValueError("SysIdConfig needs screen >= 1, 1 <= starts <= screen, iterations >= 0 and probes >= 0")
        for name in ("huber_px", "sigma_px", "damping", "resolution", "fd_step", "settled_scale_px", "converge"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SysIdConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.presence_weight < 0 or self.settled_weight < 0 or self.trace_weight < 0:
            raise ValueError("SysIdConfig.presence_weight, settled_weight and trace_weight must be >= 0")
        return self


def to_unit(names, pla) -> jax.Array:
    """(P,) normalised coordinates of the `names` of a plant (0.5, mid-range, for a parameter
    the plant leaves unset, e.g. h_conv None: cooling from the air speed)."""
    return jnp.stack([jnp.float32(0.5) if getattr(pla, n) is None
                      else plants.RANGES[n].to_unit(jnp.asarray(getattr(pla, n), jnp.float32)) for n in names])


def with_unit(names, pla, u):
    """The plant `pla` with `names` set from normalised coordinates u (P,)."""
    return pla.replace(**{n: plants.RANGES[n].from_unit(u[i]) for i, n in enumerate(names)})


def _pseudo_huber(r, c):
    """Signed residual whose square is the pseudo-Huber loss 2 c^2 (sqrt(1 + (r/c)^2) - 1)."""
    return jnp.sign(r) * c * jnp.sqrt(2.0 * (jnp.sqrt(1.0 + jnp.square(r / c)) - 1.0) + 1e-30)


def _cauchy(r, c):
    """Signed residual whose square is the Cauchy loss c^2 log(1 + (r/c)^2): it saturates, so
    points far from any counterpart weigh little."""
    return jnp.sign(r) * c * jnp.sqrt(jnp.log1p(jnp.square(r / c)) + 1e-30)


def frame_distances(centre, weight, observed):
    """(2, L, H) point distances (px) of the model's camera rows (centre (L, H), 0-based px, and
    row weight (L, H)) against observed states (L, H) (1-based columns, 0 = no filament), with
    (2, L, H) weights (which points exist).

    Each row with filament is a point (column, row) of the image: for every observed point its
    distance to the nearest model point, and for every model point its distance to the nearest
    observed point (a chamfer distance). Points, not rows, are compared because one column per
    row is discontinuous where a strand folds (a row that crosses two branches reads their mean):
    a fold that moves by a row moves the points by a pixel, while the row-wise difference jumps
    by the branches' distance. Frames without any observed filament (a diverged print) weigh 0."""
    observed = jnp.where(jnp.isfinite(observed), observed, 0.0)
    seen = (observed > 0.5).astype(jnp.float32)
    c_obs = observed - 1.0
    rows = jnp.arange(centre.shape[-1], dtype=jnp.float32)
    dv2 = jnp.square(rows[:, None] - rows[None, :])  # (H obs, H model)

    def one(c_m, w_m, c_o, s_o):
        far = 1e4 * (1.0 - w_m)[None, :]  # model rows without filament are far away
        d2 = jnp.square(c_o[:, None] - c_m[None, :]) + dv2 + far
        d_obs = jnp.sqrt(jnp.min(d2, axis=1) + 1e-4)  # each observed point to the model
        far_o = 1e4 * (1.0 - s_o)[:, None]
        d_mod = jnp.sqrt(jnp.min(d2 - far + far_o, axis=0) + 1e-4)  # each model point to the camera's
        any_obs = jnp.any(s_o > 0).astype(jnp.float32)
        return jnp.stack([d_obs, d_mod]), any_obs * jnp.stack([s_o, w_m])

    d, w = jax.vmap(one)(centre, weight, c_obs, seen)
    return jnp.moveaxis(d, 1, 0), jnp.moveaxis(w, 1, 0)


def frame_residuals(cfg: SysIdConfig, centre, weight, observed, settled_last: bool = False):
    """(2, L, H) robust residuals (px) of `frame_distances`: pseudo-Huber of scale `huber_px`
    for in-print frames; with `settled_last`, the last frame (the settled strand) through the
    saturating Cauchy loss of scale `settled_scale_px`, weighted by sqrt(settled_weight)."""
    d, w = frame_distances(centre, weight, observed)
    w = w * jnp.array([1.0, cfg.presence_weight])[:, None, None]
    r = w * _pseudo_huber(d, cfg.huber_px)
    if settled_last:
        last = math.sqrt(cfg.settled_weight) * w[:, -1] * _cauchy(d[:, -1], cfg.settled_scale_px)
        r = r.at[:, -1].set(last)
    return r


def trace_residuals(cfg: SysIdConfig, camera, nodes, mask, trace_px, trace_valid):
    """(T + 1,) residuals (px) of a settled strand's 2-D reading (trace_px (T, 2) [u, v], valid
    (T,) a prefix) against a model strand (nodes (N+1, 2) m, extruded mask (N,)): each valid traced
    point's distance to the model's centre line in the image, then the traced end's distance to
    the model's tip; Cauchy of scale `settled_scale_px`, weighted by sqrt(trace_weight). Only the
    traced points are matched to the model (the part on the bed is never traced); the end term
    tells a model strand that reaches too far."""
    uv = camera_lib.project(camera, nodes)
    trace_px = jnp.where(jnp.isfinite(trace_px), trace_px, 0.0)
    d = raster.segment_distance_px(trace_px, uv[:-1], uv[1:])
    d = jnp.min(jnp.where(mask[None, :], d, 1e4), axis=1)
    n_valid = jnp.sum(trace_valid)
    end = trace_px[jnp.maximum(n_valid - 1, 0)]
    tip = uv[jnp.sum(mask)]
    d_end = jnp.sqrt(jnp.sum(jnp.square(end - tip)) + 1e-4)
    w = jnp.concatenate([trace_valid.astype(jnp.float32), (n_valid >= 2).astype(jnp.float32)[None]])
    w = w * (jnp.any(mask) & (n_valid >= 2)).astype(jnp.float32)
    return math.sqrt(cfg.trace_weight) * w * _cauchy(jnp.concatenate([d, d_end[None]]), cfg.settled_scale_px)


def make_residuals(model: model_print.Model, cfg: SysIdConfig, names=None):
    """`residuals(params, u, pla0, actions (K, n, 3), states (K, n, H), traces=None) -> (R,)` of
    K prints for the plant pla0 with `names` (default cfg.names) at normalised coordinates u
    (params: the task's `EnvParams`: strand, camera; traces: (trace_px (K, T, 2), trace_valid
    (K, T)) of the settled strands, or None). Without a settled weight the settle is not
    simulated and the in-print frames alone are compared (and the traces are not used)."""
    names = cfg.names if names is None else tuple(names)
    settle = cfg.settled_weight > 0

    def one(params, pla, actions, observed, trace):
        _, frames = model_print.simulate(model, params, pla, actions, frames=True, settle=settle)
        _, centre, weight = model_print.frame_states(params, frames)
        r = frame_residuals(cfg, centre, weight, observed[: centre.shape[0]], settled_last=settle).reshape(-1)
        if trace is None or not settle or cfg.trace_weight == 0:
            return r
        tr = trace_residuals(cfg, params.camera, frames.nodes[-1], frames.mask[-1], *trace)
        return jnp.concatenate([r, tr])

    def residuals(params, u, pla0, actions, states, traces=None):
        pla = with_unit(names, pla0, u)
        r = jax.vmap(one, in_axes=(None, None, 0, 0, 0))(params, pla, actions, states, traces)
        return jnp.where(jnp.isfinite(r), r, 1e3).reshape(-1)

    return residuals


def residual_count(model: model_print.Model, cfg: SysIdConfig, states, traces=None) -> int:
    """Residuals per plant of `make_residuals` for K prints of states (K, n, H) (static)."""
    k, _, h = states.shape
    settle = cfg.settled_weight > 0
    frames = model.n_steps if settle else model.n_steps - 1
    per = 2 * frames * h + (traces[0].shape[1] + 1 if traces is not None and settle and cfg.trace_weight else 0)
    return k * per


@struct.dataclass
class Fit:
    """Outcome of `identify` (normalised coordinates u of `names`, see the module docstring)."""

    u: jax.Array  # (P,) best fit
    cost: jax.Array  # () 0.5 sum of squared residuals at the fit (px^2)
    rms_px: jax.Array  # () RMS residual over rows with filament in camera or model
    start_u: jax.Array  # (S, P) where each start ended
    start_cost: jax.Array  # (S,)
    history: jax.Array  # (S, 2 iterations + probes + 2) cost per start: at the start, after each round
    screen_u: jax.Array  # (M, P) the screened plants
    screen_cost: jax.Array  # (M,)
    jac: jax.Array  # (R, P) jacobian of the residuals at the fit
    grad: jax.Array  # (P,) J^T r at the fit (px^2 per unit u)
    predicted: jax.Array  # () Gauss-Newton decrease of the cost still predicted at the fit (px^2)
    converged: jax.Array  # () bool: predicted <= the tolerance (`SysIdConfig.converge`)
    rounds: jax.Array  # () model batches evaluated (screen, jacobians, fans, probes)
    evals_u: jax.Array  # (E, P) every point the search evaluated (not run: cost inf)
    evals_cost: jax.Array  # (E,)


def screen_points(cfg: SysIdConfig, nominal_u, key) -> tuple[jax.Array, jax.Array]:
    """((M, P) screened plants, (M,) stratum of each). With `grid_name` fitted: per stratum j <
    starts, a grid over `grid_name` with `strata_name` at the centre of the j-th of `starts` equal
    slices of its range (one start: nominal) and the others nominal; else the nominal plant and
    random ones (no strata). M is `screen` rounded up to whole batches of starts x 2P
    (`fp_jax.learn.sysid_search`: a batch's spare slots screen more plants at no cost)."""
    p = len(cfg.names)
    e = cfg.starts * 2 * p
    m = e * (-(-cfg.screen // e))
    if cfg.grid_name not in cfg.names:
        rand = jax.random.uniform(key, (m - 1, p))
        return jnp.concatenate([nominal_u[None], rand], 0), None
    n = m // cfg.starts
    stratum = jnp.repeat(jnp.arange(cfg.starts), n)
    u = jnp.tile(nominal_u[None], (m, 1)).at[:, cfg.names.index(cfg.grid_name)].set(
        jnp.tile((jnp.arange(n, dtype=jnp.float32) + 0.5) / n, cfg.starts))
    if cfg.starts > 1 and cfg.strata_name in cfg.names:
        u = u.at[:, cfg.names.index(cfg.strata_name)].set((stratum.astype(jnp.float32) + 0.5) / cfg.starts)
    return u, stratum


def fit_of(out: sysid_search.Search, screen_u) -> Fit:
    """The `Fit` of a search: its best start, with every start's end and every evaluated point."""
    k = jnp.argmin(out.cost)
    r = out.r[k]
    rows = jnp.sum(jnp.abs(r) > 0)
    return Fit(u=out.u[k], cost=out.cost[k], rms_px=jnp.sqrt(2.0 * out.cost[k] / jnp.maximum(rows, 1)),
               start_u=out.u, start_cost=out.cost, history=out.history, screen_u=screen_u,
               screen_cost=out.screen_cost, jac=out.jac[k], grad=out.jac[k].T @ r, predicted=out.predicted[k],
               converged=out.converged[k], rounds=out.rounds, evals_u=out.evals_u, evals_cost=out.evals_cost)


def make_identify(model: model_print.Model, cfg: SysIdConfig):
    """`identify(params, pla0, actions (K, n, 3), states (K, n, H), key, traces=None) -> Fit`
    (traces: as `make_residuals`), jittable: the screen, then the fan Levenberg-Marquardt from
    its best `cfg.starts` plants (`fp_jax.learn.sysid_search`: every model print of the search is
    one vmapped batch inside one loop, so the model compiles once). pla0 gives every parameter
    that is not fitted (e.g. the task's nominal plant)."""
    cfg = cfg.check()
    residuals = make_residuals(model, cfg)
    tol = cfg.converge * 0.5 * cfg.sigma_px**2

    def identify(params, pla0, actions, states, key, traces=None):
        evaluate = jax.vmap(lambda u: residuals(params, u, pla0, actions, states, traces))
        screen_u, stratum = screen_points(cfg, jnp.clip(to_unit(cfg.names, pla0), 0.0, 1.0), key)
        out = sysid_search.search(evaluate, screen_u, cfg.starts, cfg.iterations, cfg.fd_step, cfg.damping, tol,
                                  cfg.sigma_px, cfg.probes, stratum, residual_count(model, cfg, states, traces))
        return fit_of(out, screen_u)

    return identify


def make_jacobian(model: model_print.Model, cfg: SysIdConfig, names=REPORT_NAMES):
    """`jacobian(params, pla, actions, states, traces=None, steps=None) -> (R, len(names))`: the
    residual jacobian in the normalised coordinates of `names` at the plant `pla`, for
    `curvature`: central differences of cfg.fd_step, or with `steps` (len(names),) normalised
    secants over u +- steps clipped to the range ([0, 1]; `consider_steps`)."""
    residuals = make_residuals(model, cfg, names)

    def jacobian(params, pla, actions, states, traces=None, steps=None):
        u = to_unit(names, pla)
        run = jax.vmap(lambda x: residuals(params, x, pla, actions, states, traces))
        if steps is None:
            return sysid_search.central_jacobian(run(sysid_search.stencil(u, cfg.fd_step)), cfg.fd_step)
        pts, span = sysid_search.secant_stencil(u, steps)
        return sysid_search.secant_jacobian(run(pts), span)

    return jacobian


def consider_steps(cfg: SysIdConfig, pla, names=REPORT_NAMES) -> np.ndarray:
    """(len(names),) normalised steps of `make_jacobian` for `curvature`: cfg.fd_step for the
    fitted parameters (the fit's local curvature), and for the held ones their spread over the
    range (`nuisance_spread_u` at `pla`): a secant over where the parameter may plausibly be,
    since the model print is not smooth at the 1 % scale (a segment emitted a substep earlier, a
    pixel row) and a local derivative of a held parameter misses most of what it does over its
    range."""
    held = [n for n in names if n not in cfg.names]
    spread = dict(zip(held, nuisance_spread_u(held, pla))) if held else {}
    return np.array([spread.get(n, cfg.fd_step) for n in names], np.float32)


PRIOR_STD_U = 1.0 / math.sqrt(12.0)
"""Prior 1-sigma of a parameter in normalised coordinates: uniform over its range."""


def _sigma_unit(jtj, prior_std=PRIOR_STD_U):
    """1-sigma in normalised coordinates from J^T J / sigma^2 and a Gaussian prior of `prior_std`
    (a direction the data leaves flat keeps its prior width, never a pseudo-inverse's 0)."""
    cov = np.linalg.inv(jtj + np.eye(jtj.shape[0]) / prior_std**2)
    return np.sqrt(np.maximum(np.diag(cov), 0.0)), cov


def _to_unit_std(rg, value, std_u):
    """(std in the parameter's unit, relative std, within `resolution` test value) of std_u."""
    if rg.log:
        rel = float(std_u * math.log(rg.high / rg.low))
        return rel * value, rel, rel
    std = float(std_u * (rg.high - rg.low))
    return std, (std / abs(value) if value else float("inf")), std / (rg.high - rg.low)


def _describe(names, u, std_u, resolution, opt_u=None, stat_u=None, reach_u=None):
    """Per parameter: value, 1-sigma (in the parameter's unit), relative 1-sigma and identified; with
    the remaining step opt_u, the noise-limited stat_u and the plausible reach_u (normalised),
    those too, and identified also needs the step within the noise (the fit converged in it)."""
    out = {}
    for i, n in enumerate(names):
        rg = plants.RANGES[n]
        value = float(rg.from_unit(jnp.float32(u[i])))
        std, rel, test = _to_unit_std(rg, value, std_u[i])
        d = {"value": value, "std": std, "rel_std": rel, "unit": rg.unit, "identified": bool(test <= resolution)}
        if opt_u is not None:
            d["std_noise"] = _to_unit_std(rg, value, stat_u[i])[0]
            d["std_optimisation"] = _to_unit_std(rg, value, opt_u[i])[0]
            d["reach"] = _to_unit_std(rg, value, reach_u[i])[0]
            d["converged"] = bool(opt_u[i] <= stat_u[i])
            d["identified"] = d["identified"] and d["converged"]
        out[n] = d
    return out


def optimisation_error(fit: Fit, sigma: float, cov) -> tuple[np.ndarray, np.ndarray]:
    """((P,) step, (P,) reach), normalised: how far the fit may still be from the cost's floor
    (the remaining Gauss-Newton step with the range prior; coordinates held on a bound by the
    gradient do not move), and how far the evaluated points within noise of the best cost
    (0.5 chi^2 <= 0.5: other starts, fan and probe points) reach from the fit, a measured lower
    bound of the uncertainty where the valley is flatter than its curvature at the fit."""
    u, g = np.asarray(fit.u, np.float64), np.asarray(fit.grad, np.float64) / sigma**2
    free = ~(((u <= 0.0) & (g > 0)) | ((u >= 1.0) & (g < 0)))
    step = np.zeros_like(u)
    if free.any():
        info = np.linalg.inv(cov)[np.ix_(free, free)]
        step[free] = -np.linalg.solve(info, g[free])
    eu, ec = np.asarray(fit.evals_u, np.float64), np.asarray(fit.evals_cost, np.float64)
    near = np.isfinite(ec) & ((ec - float(fit.cost)) / sigma**2 <= 0.5)
    reach = np.max(np.abs(eu[near] - u[None]), axis=0) if near.any() else np.zeros_like(u)
    return np.abs(step), reach


def nuisance_spread_u(names, pla) -> np.ndarray:
    """(n,) RMS distance in normalised coordinates between a plant drawn uniformly over each
    parameter's range and the value `pla` holds it at: sqrt(1/12 + (1/2 - u)^2)."""
    u = np.clip(np.asarray(to_unit(names, pla), np.float64), 0.0, 1.0)
    return np.sqrt(1.0 / 12.0 + (0.5 - u) ** 2)


def consider_error(jac_fit, jac_nuisance, sigma: float, spread_u, prior_std=PRIOR_STD_U):
    """What the parameters held at their assumed values do to the fit (a consider analysis,
    Schmidt 1966; Tapley, Schutz & Born, Statistical Orbit Determination, Sec. 6.3): to first
    order a held parameter off by du_n moves the fit by -A du_n, A = H^-1 J_f^T J_n / sigma^2,
    H = J_f^T J_f / sigma^2 + I / prior_std^2; with du_n of RMS `spread_u` (normalised, e.g.
    `nuisance_spread_u`), independent: ((P,) 1-sigma of the fit from all of them, (P, n) the
    share of each held parameter), normalised. A cooling coefficient fitted with the air
    temperature held is the case in point: the sag sees h (T - T_air), and a warmer room reads as
    a smaller h."""
    jf, jn = np.asarray(jac_fit, np.float64), np.asarray(jac_nuisance, np.float64)
    h = jf.T @ jf / sigma**2 + np.eye(jf.shape[1]) / prior_std**2
    a = np.linalg.solve(h, jf.T @ jn / sigma**2)
    share = np.abs(a) * np.asarray(spread_u, np.float64)[None]
    return np.sqrt(np.sum(share**2, axis=1)), share


def curvature(fit_names, fit: Fit, jac_all=None, all_names=REPORT_NAMES, cfg: SysIdConfig = SysIdConfig(),
              pla=None) -> dict:
    """Host-side report of what the data pins down (module docstring): 'sigma_px', 'converged'
    (the fit's predicted decrease within tolerance), 'fitted' (the fitted parameters: value; std =
    the larger of the noise-limited std_noise (marginal, with the range prior) and the reach of
    the plausible points, in quadrature with std_optimisation, the remaining step
    (`optimisation_error`) and, with `jac_all`, std_held, what the parameters of `all_names` that
    were not fitted (held at `pla`'s values) do to the fit over their ranges (`consider_error`;
    per held parameter in 'held_by'); rel_std, unit; converged: std_optimisation <= std_noise;
    identified: converged and std within `resolution`), and with `jac_all` (the jacobian over
    `all_names` at the fitted plant `pla`) 'all' (what the data could pin down of every ranged
    parameter: marginal noise-limited 1-sigma) and 'eigen' (eigenvalues and unit eigenvectors of the
    Fisher information in normalised coordinates, stiffest first). Without `jac_all` the report
    assumes the unfitted parameters are at their values in the fitted plant ('held': null)."""
    jac = np.asarray(fit.jac, np.float64)
    sigma = max(float(fit.rms_px), cfg.sigma_px)
    stat, cov = _sigma_unit(jac.T @ jac / sigma**2)
    step, reach = optimisation_error(fit, sigma, cov)
    u = np.asarray(fit.u, np.float64)
    held, held_u, share = None, np.zeros_like(u), None
    if jac_all is not None and pla is None:
        raise ValueError("sysid.curvature: jac_all needs pla, the fitted plant it was taken at")
    ja = None if jac_all is None else np.asarray(jac_all, np.float64)
    if ja is not None:
        all_names = tuple(all_names)
        held = [n for n in all_names if n not in fit_names]
        if held:
            held_u, share = consider_error(ja[:, [all_names.index(n) for n in fit_names]],
                                           ja[:, [all_names.index(n) for n in held]], sigma,
                                           nuisance_spread_u(held, pla))
    out = {"sigma_px": sigma, "rms_px": float(fit.rms_px), "converged": bool(fit.converged),
           "predicted_decrease_px2": float(fit.predicted), "held": held,
           "fitted": _describe(fit_names, u, np.sqrt(np.maximum(stat, reach)**2 + step**2 + held_u**2),
                               cfg.resolution, step, stat, reach)}
    if held:
        for i, n in enumerate(fit_names):
            value = out["fitted"][n]["value"]
            out["fitted"][n]["std_held"] = _to_unit_std(plants.RANGES[n], value, held_u[i])[0]
            out["fitted"][n]["held_by"] = {m: _to_unit_std(plants.RANGES[n], value, share[i, j])[0]
                                           for j, m in enumerate(held)}
    if ja is not None:
        info = ja.T @ ja / sigma**2
        u_all = np.asarray(to_unit(all_names, pla), np.float64)
        out["all"] = _describe(all_names, u_all, _sigma_unit(info)[0], cfg.resolution)
        w, v = np.linalg.eigh(info)
        order = np.argsort(w)[::-1]
        out["eigen"] = [{"value": float(w[i]), "vector": {n: round(float(v[j, i]), 4) for j, n in enumerate(all_names)}}
                        for i in order]
    return out


def fitted_plant(names, pla0, fit: Fit):
    """The identified plant: pla0 with the fitted values."""
    return with_unit(names, pla0, fit.u)
