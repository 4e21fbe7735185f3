"""Gradient planning against the cross-entropy method and finite differences on the same budget of
model prints (`fp_jax.learn.plan`): the same plan parameterisation, the same settled-shape loss,
the same model (the task's strand on a given plant), from the feedforward plan u = 0.

    gradient: `restarts` vmapped Adam runs of budget / restarts iterations (one print + its gradient each),
              with backtracking and without (`PlanConfig.backtrack`)
    CEM:      `population` plans per generation, budget / population generations (forward prints)
    FD:       central differences in all 3n coordinates, budget / (6n + 1) Adam steps

Reports per search the best loss, its settled deviation in the model (mean / max, mm), the model
print at which the best-so-far first reached the CEM's best (gradient and FD), the gradient's norm
at every model print (gradient), compile time and
run time (one timed call after compiling, so compile is not counted in the run). One run holds
all three, so the timings share a machine. Writes benchmarks/results/plan_search_<tag>.json.

    python -m benchmarks.plan_search --task straight_line --budget 64 --restarts 4 --population 16
    python -m benchmarks.plan_search --quick      # a small version for a 2-core CPU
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
from fp_jax.learn import model_print, plan
from fp_jax.report.machine import command, machine
from fp_jax.sim import plants
from fp_jax.task.tasks import TASKS, get_task


@dataclasses.dataclass(frozen=True)
class SearchBenchConfig:
    """Settings of the comparison (flags of the same names)."""

    task: str = "straight_line"  # a built-in task
    plant_index: int = 0  # the plant: sample k of the training plants (seed 0); -1: the task's default
    budget: int = 64  # model prints per search
    restarts: int = 4  # gradient restarts (vmapped)
    population: int = 16  # CEM plans per generation (vmapped)
    n_steps: int | None = None  # moves (default: the task's)
    settle_s: float | None = None  # settle time, s (default: the env's)
    seed: int = 0
    quick: bool = False  # a small version for a 2-core CPU: 5 moves, 3 s settle, budget 16, 1 restart, 8 per generation
    tag: str | None = None  # results file suffix (default: the platform)
    out_dir: str = "benchmarks/results"

    def check(self):
        if self.task not in TASKS:
            raise ValueError(f"--task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.budget < 2 or self.restarts < 1 or self.population < 2 or self.plant_index < -1:
            raise ValueError("need --budget >= 2, --restarts >= 1, --population >= 2, --plant-index >= -1")
        return self


def _timed(fn, *args):
    """(result, compile s, run s) of a jitted fn: compiled ahead of time, then one timed call."""
    t0 = time.time()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.time() - t0
    t0 = time.time()
    out = jax.block_until_ready(compiled(*args))
    return jax.device_get(out), t_compile, time.time() - t0


def _first_reach(best_so_far, target):
    hit = np.nonzero(np.asarray(best_so_far) <= target * (1 + 1e-6))[0]
    return int(hit[0]) + 1 if hit.size else None


def main(argv=None):
    a = parse(SearchBenchConfig(), argv, __doc__.splitlines()[0])
    n_steps, settle_s, budget, restarts, population = a.n_steps, a.settle_s, a.budget, a.restarts, a.population
    if a.quick:
        n_steps, settle_s = n_steps or 5, settle_s or 3.0
        budget, restarts, population = 16, 1, 8
    enable_compilation_cache()
    task = get_task(a.task)
    kw = {k: v for k, v in (("n_steps", n_steps), ("settle_s", settle_s)) if v is not None}
    env = task.env(**kw)
    params = env.make_params(task.plant())
    if a.plant_index >= 0:
        v = jax.device_get(plants.sample(jax.random.PRNGKey(0), a.plant_index + 1, "train"))
        plant = {k: float(x[a.plant_index]) for k, x in v.items() if k not in ("ve", "nozzle_radius", "release_s")}
    else:
        plant = {"h_conv": float(task.h_conv)}
    pla = plants.to_pla(plant, params.pla)
    iters = max(1, budget // restarts)
    cfg = plan.PlanConfig(restarts=restarts, iterations=iters).check(env)
    model = model_print.make_model(env, cfg.path_max_m(env, params.points))
    u0 = jnp.zeros((env.n_steps, 3), jnp.float32)
    key = jax.random.PRNGKey(a.seed)
    p = u0.size
    fd_steps = max(1, budget // (2 * p + 1))
    searches = {
        "gradient": (plan.make_planner(env, model, cfg), iters * restarts),
        "gradient_no_backtrack": (plan.make_planner(env, model, dataclasses.replace(cfg, backtrack=False)),
                                  iters * restarts),
        "cem": (plan.make_cem(env, model, cfg, population, max(1, budget // population)),
                population * max(1, budget // population)),
        "fd": (plan.make_fd(env, model, cfg, fd_steps), fd_steps * (2 * p + 1)),
    }
    print(f"[plan_search] {task.name}, plant {plants.describe(plant)}, {env.n_steps} moves, budget {budget} model "
          f"prints, on {jax.devices()[0].device_kind}", flush=True)
    rows = {}
    for name, (fn, prints) in searches.items():
        res, t_c, t_r = _timed(fn, params, pla, u0, key)
        rows[name] = {"prints": prints, "best_loss": float(res.shape.loss),
                      "dev_mean_mm": 1e3 * float(res.shape.dev_mean_m),
                      "dev_max_mm": 1e3 * float(res.shape.dev_max_m), "compile_s": t_c, "run_s": t_r,
                      "best_so_far": np.asarray(res.best_so_far).tolist()}
        if res.grads is not None:  # the gradient's size at every model print (how noisy the descent's steps are)
            g = np.asarray(res.grads, np.float64)
            rows[name]["grad_norm"] = np.linalg.norm(g.reshape(g.shape[0], -1), axis=1).tolist()
        print(f"[plan_search] {name:21s}: {prints} prints, best loss {rows[name]['best_loss']:.4g}, settled "
              f"{rows[name]['dev_mean_mm']:.2f} / {rows[name]['dev_max_mm']:.2f} mm (model), compile {t_c:.0f} s, "
              f"run {t_r:.1f} s", flush=True)
    target = rows["cem"]["best_loss"]
    for name in ("gradient", "gradient_no_backtrack", "fd"):
        rows[name]["prints_to_reach_cem_best"] = _first_reach(rows[name]["best_so_far"], target)
    ff = float(jax.jit(plan.make_objective(env, model, cfg))(params, u0, pla).loss)
    summary = {
        "command": command("benchmarks.plan_search", argv), "config": dataclasses.asdict(a),
        "task": task.name, "plant": plant, "n_steps": env.n_steps, "settle_s": env.settle_s, "budget": budget,
        "feedforward_loss": ff, "machine": machine(),
        "searches": rows,
        "gradient_at_least_cem": rows["gradient"]["best_loss"] <= target,
        "gradient_faster_than_cem": rows["gradient"]["run_s"] < rows["cem"]["run_s"],
    }
    tag = a.tag or jax.default_backend()
    path = Path(a.out_dir) / f"plan_search_{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=1))
    print(f"[plan_search] feedforward loss {ff:.4g}; gradient >= CEM: {summary['gradient_at_least_cem']}, "
          f"faster: {summary['gradient_faster_than_cem']}; wrote {path}")


if __name__ == "__main__":
    main()
