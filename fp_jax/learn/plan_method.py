"""The method `plan` (the `fp_jax.learn.methods` protocol): identify the plant from the camera,
plan the print by gradient in the identified model, print the plan.

    print 1: the feedforward print
    identify (h_conv, melt viscosity, melt temperature, rubbery modulus; `fp_jax.learn.sysid`)
      from its actions, camera states and the settled strand's 2-D reading
    plan (`fp_jax.learn.plan`) in the identified model, from u = 0 (the feedforward)
    print 2: the plan
    print k >= 3 (refine): re-identify on all prints so far (the plans excite the plant
      differently from the feedforward), re-plan warm-started from the last plan, print it

Only the camera-side fields of the prints are read (actions, states, trace, diverged); a print that
diverged is left out of the identification. Everything numeric runs in programs compiled once
per (env, settings) and reused for every plant (`programs`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax.learn import model_print, plan as planning, sysid
from fp_jax.learn.methods import Case, Printer
from fp_jax.task import curves


def open_loop(actions, state):
    """The policy of a precomputed print: move t's action is actions[t] (actions (n, 3))."""
    return actions[state.t]


@dataclasses.dataclass(frozen=True)
class PlanMethodConfig:
    """Settings of the method (hashable): the planner's and the identification's, whether prints
    3 and later re-identify on all prints (`refine`; else they re-print the last plan) and the
    checkpointed chunk of the model prints (substeps)."""

    plan: planning.PlanConfig = planning.PlanConfig()
    sysid: sysid.SysIdConfig = sysid.SysIdConfig()
    refine: bool = True
    chunk: int = 64


@dataclasses.dataclass(frozen=True)
class Programs:
    """The compiled pieces of the method for one env and config."""

    model: model_print.Model
    identify: Callable  # (params, pla0, actions (K, n, 3), states (K, n, H), key, traces) -> sysid.Fit
    planner: Callable  # (params, pla, u0, key) -> plan.Search
    decode: Callable  # (params, u) -> actions (n, 3)
    jacobian: Callable  # (params, pla, actions, states, traces) -> (R, len(REPORT_NAMES))


@functools.lru_cache(maxsize=8)
def programs(env, cfg: PlanMethodConfig) -> Programs:
    """Jitted identification, planner and decoder of `env` with the settings `cfg`."""
    points = curves.sample(env.curve, env.n_steps)  # the env's P (EnvParams.points)
    pcfg = cfg.plan.check(env)
    model = model_print.make_model(env, pcfg.path_max_m(env, points), cfg.chunk)
    return Programs(
        model=model,
        identify=jax.jit(sysid.make_identify(model, cfg.sysid)),
        planner=jax.jit(planning.make_planner(env, model, pcfg)),
        decode=jax.jit(lambda params, u: planning.decode(env, params, pcfg, u)),
        jacobian=jax.jit(sysid.make_jacobian(model, cfg.sysid)),
    )


def _stack(records):
    """(actions (K, n, 3), states (K, n, H), traces or None) of the prints: the camera side only."""
    actions = jnp.asarray(np.stack([np.asarray(r.actions) for r in records]))
    states = jnp.asarray(np.stack([np.asarray(r.states) for r in records]))
    if getattr(records[0], "trace_px", None) is None:
        return actions, states, None
    traces = (jnp.asarray(np.stack([np.asarray(r.trace_px, np.float32) for r in records])),
              jnp.asarray(np.stack([np.asarray(r.trace_valid, bool) for r in records])))
    return actions, states, traces


def run_plan(case: Case, printer: Printer, n_prints: int, key, cfg: PlanMethodConfig = PlanMethodConfig(),
             log: Callable[[str], object] = lambda s: None, curvature_all: bool = True):
    """The method with its workings: (prints, steps), steps one dict per identification and plan
    (the fit in normalised and physical units, its curvature report, the plan's model loss and
    settled deviation, wall times). `curvature_all` (one more vmapped batch of model prints per
    identification: the jacobian over every ranged parameter) adds the identifiability of each and
    what those held at their nominal values do to the fitted ones (`sysid.curvature`); without it
    the report assumes they are right."""
    if n_prints < 1:
        raise ValueError(f"n_prints must be >= 1, got {n_prints}")
    env, nominal = case.env, case.nominal
    progs = programs(env, cfg)
    names = cfg.sysid.names
    u = jnp.zeros((env.n_steps, 3), jnp.float32)
    records = [printer(open_loop, np.asarray(nominal.feedforward))]
    log(f"print 1 (feedforward): camera's final Eq. 12 {float(records[0].corr[-1]):.3f}"
        + (" DIVERGED" if records[0].diverged else ""))
    steps = []
    fit = None
    for k in range(1, n_prints):
        key, k_id, k_plan = jax.random.split(key, 3)
        if k == 1 or cfg.refine:
            usable = [r for r in records if not bool(r.diverged)] or records[:1]
            actions, states, traces = _stack(usable)
            t0 = time.time()
            fit = jax.device_get(progs.identify(nominal, nominal.pla, actions, states, k_id, traces))
            pla_hat = sysid.fitted_plant(names, nominal.pla, fit)
            jac_all = None
            if curvature_all:
                jac_all = jax.device_get(progs.jacobian(nominal, pla_hat, actions, states, traces,
                                                        jnp.asarray(sysid.consider_steps(cfg.sysid, nominal.pla))))
            report = sysid.curvature(names, fit, jac_all, cfg=cfg.sysid, pla=pla_hat)
            t_id = time.time() - t0
            t0 = time.time()
            search = jax.device_get(progs.planner(nominal, pla_hat, u, k_plan))
            t_plan = time.time() - t0
            u = jnp.asarray(search.u)
            steps.append({
                "before_print": k + 1, "prints_used": len(usable), "fit_unit": np.asarray(fit.u).tolist(),
                "fit_cost": float(fit.cost), "fit_rms_px": float(fit.rms_px), "fit_converged": bool(fit.converged),
                "fit_rounds": int(fit.rounds), "fit_start_cost": np.asarray(fit.start_cost).tolist(),
                "identified": report,
                "plan_loss": float(search.shape.loss), "plan_dev_mean_m": float(search.shape.dev_mean_m),
                "plan_dev_max_m": float(search.shape.dev_max_m), "plan_losses": np.asarray(search.losses).tolist(),
                "identify_s": t_id, "plan_s": t_plan,
            })
            vals = ", ".join(f"{n} {v['value']:.4g} +- {v['std']:.2g}"
                             + (f" ({v['std_held']:.2g} of it from {max(v['held_by'], key=v['held_by'].get)} "
                                f"and the other held parameters)" if v.get("held_by") else "")
                             + ("" if v["identified"] else " (not pinned down)") for n, v in report["fitted"].items())
            log(f"identified from {len(usable)} print(s) ({t_id:.0f} s): {vals}; residual {float(fit.rms_px):.2f} px")
            log(f"planned ({t_plan:.0f} s): model loss {float(search.shape.loss):.3g}, settled deviation "
                f"{1e3 * float(search.shape.dev_mean_m):.2f} / {1e3 * float(search.shape.dev_max_m):.2f} mm (model)")
        records.append(printer(open_loop, np.asarray(progs.decode(nominal, u))))
        log(f"print {k + 1} (plan): camera's final Eq. 12 {float(records[-1].corr[-1]):.3f}"
            + (" DIVERGED" if records[-1].diverged else ""))
    return records, steps


def plan(case: Case, printer: Printer, n_prints: int, key) -> list:
    """The method `plan` (the protocol of `fp_jax.learn.methods`) with the default settings (the
    prints only: no identifiability report)."""
    return run_plan(case, printer, n_prints, key, curvature_all=False)[0]
