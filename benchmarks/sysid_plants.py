"""Identification accuracy over a plant set: print the feedforward print of a task on every plant
(the env's printer: the soft rasteriser's camera states), identify each plant from that one print
(`fp_jax.learn.sysid`, from the task's nominal plant: the camera states and the settled 2-D
reading), and compare with the hidden values.

The plants' material values vary; the machine's settings (print speed, nozzle radius, release
delay) are the task's. Per plant: the fitted values, their 1-sigma and whether the curvature says the data pins them
down, the true values, and whether the fit is within `--tolerance` (relative); summary: on how
many plants h_conv and the viscosity are within tolerance where the curvature says they are
identifiable. The prints and the identifications are vmapped over the plants (one program each).
Writes benchmarks/results/sysid_<split>_<task>_<tag>.json.

    python -m benchmarks.sysid_plants --split heldout --plants 12 --task straight_line
    python -m benchmarks.sysid_plants --split train --plants 2 --quick     # 2-core CPU
    python -m benchmarks.sysid_plants --case rendered    # tests/test_sysid.py's case, timed

`--fit` names the fitted parameters (default `sysid.FIT_NAMES`); `--measured` the ranged ones the
rig measures (a thermometer's t_air): set to each plant's true value, neither fitted nor counted
among the held ones.

`--case rendered`: the identification of `tests/test_sysid.py::rendered` (a 17 mm leaning line,
4 moves, 1 s settle; h_conv 95, viscosity 4500, T_extrude 206, fitted from the nominal plant)
with its trace, compile and run times apart and the report; writes
benchmarks/results/sysid_rendered_<tag>.json.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import parse
from fp_jax.jax_setup import enable_compilation_cache
from fp_jax.learn import model_print, plan, sysid
from fp_jax.report.machine import command, machine
from fp_jax.sim import plants
from fp_jax.task import rollout
from fp_jax.task.tasks import TASKS, get_task


@dataclasses.dataclass(frozen=True)
class SysIdBenchConfig:
    """Settings (flags of the same names)."""

    task: str = "straight_line"  # a built-in task
    split: str = "train"  # plants: train (a seeded sample) or heldout (the fixed held-out set)
    plants: int = 4  # how many plants
    screen: int | None = None  # identification screen per plant (default 12; --quick: 4)
    starts: int | None = None  # Levenberg-Marquardt starts per plant (default 3; --quick: 2)
    iterations: int | None = None  # Levenberg-Marquardt fan rounds at most (default 8; --quick: 5)
    fd_step: float = sysid.SysIdConfig.fd_step  # the jacobian's central-difference step, normalised coordinates
    strata: str | None = None  # with several starts: one per slice of this fitted parameter's range (default t_extrude)
    fit: tuple[str, ...] = sysid.FIT_NAMES  # the fitted parameters (the other ranged ones: held at the task's)
    measured: tuple[str, ...] = ()  # ranged parameters the rig measures (e.g. t_air, a thermometer): true, not fitted
    tolerance: float = 0.10  # relative error that counts as recovered
    quick: bool = False  # 2-core CPU: 6 moves, 3 s settle (and the search's quick defaults)
    case: str = "plants"  # plants (the plant set) or rendered (tests/test_sysid.py's case, timed)
    seed: int = 0
    tag: str | None = None  # results file suffix (default: the backend)
    out_dir: str = "benchmarks/results"

    def check(self):
        if self.task not in TASKS:
            raise ValueError(f"--task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.split not in plants.SPLITS:
            raise ValueError(f"--split must be one of {plants.SPLITS}, got {self.split!r}")
        if self.case not in ("plants", "rendered"):
            raise ValueError(f"--case must be plants or rendered, got {self.case!r}")
        try:
            self.sysid_config()
        except ValueError as e:
            raise ValueError(f"--fit / --screen / --starts / --iterations / --fd-step: {e}") from None
        both = set(self.fit) & set(self.measured)
        if both or not set(self.measured) <= set(sysid.REPORT_NAMES):
            raise ValueError(f"--measured must name ranged plant parameters that are not fitted "
                             f"({list(sysid.REPORT_NAMES)}), got {list(self.measured)}")
        if self.strata is not None and self.strata not in self.fit:
            raise ValueError(f"--strata must be one of the fitted parameters {list(self.fit)}, got {self.strata!r}")
        if self.plants < 1 or not 0 < self.tolerance < 1:
            raise ValueError("need --plants >= 1 and 0 < --tolerance < 1")
        return self

    def sysid_config(self) -> sysid.SysIdConfig:
        """The identification's settings (the search's defaults: full, or --quick's)."""
        pick = lambda v, full, quick: v if v is not None else (quick if self.quick else full)  # noqa: E731
        return sysid.SysIdConfig(names=tuple(self.fit), screen=pick(self.screen, 12, 4), starts=pick(self.starts, 3, 2),
                                 iterations=pick(self.iterations, 8, 5), fd_step=self.fd_step,
                                 strata_name=self.strata or sysid.SysIdConfig.strata_name).check()


def plant_set(split: str, n: int) -> list[dict]:
    if split == "heldout":
        return plants.heldout_plants(max(n, 12))[:n]
    v = jax.device_get(plants.sample(jax.random.PRNGKey(0), n, "train"))
    return [{k: float(x[i]) for k, x in v.items()} for i in range(n)]


RENDERED_TRUTH = {"h_conv": 95.0, "viscosity_extrude": 4500.0, "t_extrude": 206.0}
"""The hidden plant of tests/test_sysid.py's case (the rest nominal)."""


def rendered_case(starts: int = 2, iterations: int = 8):
    """(env, nominal params, hidden params, the env's print record, config, model) of
    tests/test_sysid.py's case; the model covers the print's own path (all the fit needs)."""
    from fp_jax import sim
    from fp_jax.task import curves
    from fp_jax.task.env import PrintEnv

    env = PrintEnv(curve=curves.straight_line((0.006, 0.016)), n_steps=4, ve=0.01, settle_s=1.0)
    nominal = env.make_params(sim.PLA(extrusion_speed=0.01, h_conv=150.0))
    hidden = nominal.replace(pla=nominal.pla.replace(**RENDERED_TRUTH))
    rec = jax.device_get(jax.jit(lambda p: rollout.print_record(env, p, env.feedforward))(hidden))
    cfg = sysid.SysIdConfig(screen=4, starts=starts, iterations=iterations)
    length = float(model_print.path_length(nominal.points[0], rec.actions))
    model = model_print.make_model(env, 1.02 * length, chunk=32)
    return env, nominal, hidden, rec, cfg, model


def timed_rendered(a: SysIdBenchConfig, argv):
    """--case rendered: trace, compile and run of the identification apart, and the report."""
    t0 = time.time()
    given = {k: v for k, v in (("starts", a.starts), ("iterations", a.iterations)) if v is not None}
    _, nominal, hidden, rec, cfg, model = rendered_case(**given)
    t_print = time.time() - t0
    traces = (jnp.asarray(rec.trace_px)[None], jnp.asarray(rec.trace_valid)[None])
    args = (nominal, nominal.pla, jnp.asarray(rec.actions)[None], jnp.asarray(rec.states)[None],
            jax.random.PRNGKey(a.seed), traces)
    t0 = time.time()
    lowered = jax.jit(sysid.make_identify(model, cfg)).lower(*args)
    t_trace = time.time() - t0
    t0 = time.time()
    compiled = lowered.compile()
    t_compile = time.time() - t0
    t0 = time.time()
    fit = jax.device_get(compiled(*args))
    t_run = time.time() - t0
    rep = sysid.curvature(cfg.names, fit, cfg=cfg)
    for n, v in rep["fitted"].items():
        v["true"] = float(getattr(hidden.pla, n))
    out = {"command": command("benchmarks.sysid_plants", argv), "machine": machine(), "sysid": dataclasses.asdict(cfg),
           "model_substeps": model.n_path + model.settle_substeps, "print_s": t_print, "trace_s": t_trace,
           "compile_s": t_compile, "run_s": t_run, "rounds": int(fit.rounds), "prints": int(fit.rounds) * 2 * cfg.starts
           * len(cfg.names), "cost": float(fit.cost), "start_cost": np.asarray(fit.start_cost).tolist(),
           "start_u": np.asarray(fit.start_u).tolist(), "converged": bool(fit.converged), "report": rep}
    for n, v in rep["fitted"].items():
        print(f"[sysid] {n}: {v['value']:.4g} (true {v['true']:.4g}) +- {v['std']:.2g} (noise {v['std_noise']:.2g}, "
              f"reach {v['reach']:.2g}, step {v['std_optimisation']:.2g}){' identified' if v['identified'] else ''}")
    print(f"[sysid] cost {float(fit.cost):.4f} px^2, starts {np.round(np.asarray(fit.start_cost), 4).tolist()}; "
          f"print {t_print:.0f} s, trace {t_trace:.0f} s, compile {t_compile:.0f} s, run {t_run:.0f} s "
          f"({int(fit.rounds)} rounds)")
    path = Path(a.out_dir) / f"sysid_rendered_{a.tag or jax.default_backend()}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"[sysid] wrote {path}")


def truth_costs(model, cfg: sysid.SysIdConfig, nominal, hidden_plas, recs, traces, pla0s):
    """(P, 2) cost (0.5 sum r^2, px^2, the fit's measure) of the model at each hidden plant's
    true values: [:, 0] every ranged parameter true, [:, 1] the fitted ones true and the rest at
    the values the fit held them at (`pla0s`, stacked per plant). Above the fit's cost by more
    than noise in column 0: the model print itself differs from the rig's print (a bias no
    curvature can report); in column 1 only: the held parameters move the fit."""
    names = sysid.REPORT_NAMES
    residuals = sysid.make_residuals(model, cfg, names)
    u_true = jax.vmap(lambda pla: sysid.to_unit(names, pla))(hidden_plas)
    u_nom = jax.vmap(lambda pla: sysid.to_unit(names, pla))(pla0s)
    fitted = jnp.array([n in cfg.names for n in names])
    u_held = jnp.where(fitted[None], u_true, u_nom)

    def cost(u, actions, states, trace):
        r = residuals(nominal, u, nominal.pla, actions, states, trace)
        return 0.5 * jnp.sum(r**2)

    both = jax.vmap(jax.vmap(cost, in_axes=(0, None, None, None)), in_axes=(0, 0, 0, 0))
    return jax.device_get(jax.jit(both)(jnp.stack([u_true, u_held], 1), jnp.asarray(recs.actions)[:, None],
                                        jnp.asarray(recs.states)[:, None], traces))


def main(argv=None):
    a = parse(SysIdBenchConfig(), argv, __doc__.splitlines()[0])
    enable_compilation_cache()
    if a.case == "rendered":
        return timed_rendered(a, argv)
    task = get_task(a.task)
    env = task.env(**({"n_steps": 6, "settle_s": 3.0} if a.quick else {}))
    nominal = env.make_params(task.plant())
    cfg = a.sysid_config()
    model = model_print.make_model(env, plan.PlanConfig().path_max_m(env, nominal.points))
    vals = plant_set(a.split, a.plants)
    # the material plant; the machine's settings (print speed, nozzle, release delay) stay the task's
    hidden = [{k: v for k, v in p.items() if k not in ("ve", "nozzle_radius", "release_s")} for p in vals]
    stack = lambda plas: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *plas)  # noqa: E731
    stacked = stack([plants.to_pla(h, nominal.pla) for h in hidden])
    # what the fit starts from and holds: the task's plant, with the measured parameters true
    pla0s = stack([nominal.pla.replace(**{n: h[n] for n in a.measured}) for h in hidden])
    report_names = tuple(n for n in sysid.REPORT_NAMES if n not in a.measured)
    t0 = time.time()
    recs = jax.jit(jax.vmap(lambda pla: rollout.print_record(env, nominal.replace(pla=pla), env.feedforward)))(stacked)
    recs = jax.device_get(recs)
    t_print = time.time() - t0
    ident = jax.jit(jax.vmap(sysid.make_identify(model, cfg), in_axes=(None, 0, 0, 0, 0, 0)))
    keys = jax.random.split(jax.random.PRNGKey(a.seed), len(hidden))
    traces = (jnp.asarray(recs.trace_px)[:, None], jnp.asarray(recs.trace_valid)[:, None])
    t0 = time.time()
    fits = jax.device_get(ident(nominal, pla0s, jnp.asarray(recs.actions)[:, None],
                                jnp.asarray(recs.states)[:, None], keys, traces))
    t_id = time.time() - t0
    tag = a.tag or jax.default_backend()
    path = Path(a.out_dir) / f"sysid_{a.split}_{task.name}_{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    fits_path = path.with_suffix(".fits.npz")  # the fits first: a failure after them loses nothing
    np.savez(fits_path, **{k: np.asarray(v) for k, v in dataclasses.asdict(fits).items()})
    print(f"[sysid] identification {t_id:.0f} s (incl. compile); fits in {fits_path}", flush=True)
    # the jacobian over every ranged parameter that is not measured at each fit: what the unfitted
    # ones, held at the task's values, do to the fitted ones (the report's std_held)
    fitted = jax.vmap(lambda pla0, u: sysid.with_unit(cfg.names, pla0, u))(pla0s, jnp.asarray(fits.u))
    t0 = time.time()
    jacs = jax.device_get(jax.jit(jax.vmap(sysid.make_jacobian(model, cfg, report_names),
                                           in_axes=(None, 0, 0, 0, 0, None)))(
        nominal, fitted, jnp.asarray(recs.actions)[:, None], jnp.asarray(recs.states)[:, None], traces,
        jnp.asarray(sysid.consider_steps(cfg, nominal.pla, report_names))))
    t_jac = time.time() - t0
    c_truth = truth_costs(model, cfg, nominal, stacked, recs, traces, pla0s)
    rows, hits, claimed = [], {n: 0 for n in cfg.names}, {n: 0 for n in cfg.names}
    for i, h in enumerate(hidden):
        fit = jax.tree_util.tree_map(lambda x: x[i], fits)
        pla_i = jax.tree_util.tree_map(lambda x: x[i], fitted)
        rep = sysid.curvature(cfg.names, fit, jacs[i], report_names, cfg=cfg, pla=pla_i)["fitted"]
        row = {"plant": h, "describe": plants.describe(h), "ff_dev_mean_mm": 1e3 * float(recs.dev_mean_m[i]),
               "ff_dev_max_mm": 1e3 * float(recs.dev_max_m[i]), "ff_diverged": bool(recs.diverged[i]),
               "rms_px": float(fit.rms_px), "cost": float(fit.cost), "cost_at_truth": float(c_truth[i, 0]),
               "cost_at_truth_held_nominal": float(c_truth[i, 1]), "fitted": rep}
        for n, v in rep.items():
            v["true"] = h[n]
            v["error_rel"] = v["value"] / h[n] - 1.0
            v["within_tolerance"] = abs(v["error_rel"]) <= a.tolerance
            claimed[n] += v["identified"]
            hits[n] += v["identified"] and v["within_tolerance"]
        rows.append(row)
        print(f"[sysid] {row['describe']}: ff {row['ff_dev_mean_mm']:.2f} / {row['ff_dev_max_mm']:.2f} mm; cost "
              f"{row['cost']:.3g} px^2 at the fit, {row['cost_at_truth']:.3g} at the truth, "
              f"{row['cost_at_truth_held_nominal']:.3g} at the truth with the held ones nominal; "
              + ", ".join(
            f"{n} {v['value']:.4g} ({100 * v['error_rel']:+.1f} %, +- {100 * v['rel_std']:.1f} %, held "
            f"{100 * v['std_held'] / abs(v['value']):.1f} %"
            f"{', pinned' if v['identified'] else ''})" for n, v in rep.items()), flush=True)
    n = len(hidden)
    summary = {
        "command": command("benchmarks.sysid_plants", argv), "config": dataclasses.asdict(a),
        "task": task.name, "n_steps": env.n_steps, "settle_s": env.settle_s, "sysid": dataclasses.asdict(cfg),
        "machine": machine(),
        "print_s": t_print, "identify_s": t_id, "jacobian_s": t_jac, "plants": rows,
        "summary": {name: {"identified": claimed[name], "identified_and_within": hits[name], "of": n,
                           "within_all": sum(abs(r["fitted"][name]["error_rel"]) <= a.tolerance for r in rows)}
                    for name in cfg.names},
    }
    path.write_text(json.dumps(summary, indent=1))
    for name, s in summary["summary"].items():
        print(f"[sysid] {name}: pinned down on {s['identified']} of {n}, of those within {100 * a.tolerance:g} %: "
              f"{s['identified_and_within']}; within {100 * a.tolerance:g} % overall: {s['within_all']} of {n}")
    print(f"[sysid] prints {t_print:.0f} s, identification {t_id:.0f} s, jacobian {t_jac:.0f} s (incl. compile); "
          f"wrote {path}")


if __name__ == "__main__":
    main()
