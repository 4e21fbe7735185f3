"""The moves' substep length (`PrintEnv.dt_max`) against the settled shape of the feedforward print.

For each task and each dt_max (the settle keeps its own `settle_dt_max`, 5 ms), the env's
feedforward print (`rollout.rollout`, each move at its own substep count within the budget
ceil(longest move / dt_max)): the settled centre line's largest node change against the finest
dt (mm and % of the strand's extent; nodes are compared index by index, so a print that emits
one segment fewer moves by about a segment), the extruded segments, the largest neighbour gap,
the settled deviation from the curve (mean / max, mm) and the settled step's Eq. 12 reward; and
the same print on the C MuJoCo twin (`PrintGymEnv(backend="c")`, the env's schedule at that dt,
zero corrections): its settled nodes' largest distance from MJX's (mm) and its final reward.
A larger dt is acceptable where dt-halving changes the result by < 2 %.

    python -m benchmarks.move_dt [--tasks semicircle straight_line] [--dts-ms 1.25 2.5 5 7.5] [--out runs/bench_move_dt]
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import jax
import numpy as np

from experiments.cli import parse, run_dir
from fp_jax import sim
from fp_jax.report.machine import command, machine
from fp_jax.task import rollout
from fp_jax.task.tasks import TASKS


@dataclasses.dataclass(frozen=True)
class MoveDtConfig:
    """What to print and where the results go."""

    tasks: tuple[str, ...] = ("semicircle", "straight_line")
    dts_ms: tuple[float, ...] = (1.25, 2.5, 5.0, 7.5)  # moves' dt_max, ms; the first is the reference
    out: str | None = None  # run directory (default runs/bench_move_dt)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        if not self.tasks or set(self.tasks) - set(TASKS):
            raise ValueError(f"--tasks must be among {', '.join(TASKS)}, got {self.tasks}")
        if len(self.dts_ms) < 2 or not all(math.isfinite(d) and d > 0 for d in self.dts_ms):
            raise ValueError(f"--dts-ms needs two or more finite dts > 0 ms, got {self.dts_ms}")
        return self


def settled(task_name: str, dt_s: float) -> dict:
    """The feedforward print of `task_name` with moves at dt_max = dt_s: settled nodes and scores."""
    task = TASKS[task_name]
    env = task.env(dt_max=dt_s)
    params = env.make_params(task.plant())
    t0 = time.perf_counter()
    state, traj = jax.jit(lambda p: rollout.rollout(env, p, rollout.feedforward_policy(env)))(params)
    dev_mean, dev_max = rollout.settled_deviation(env, state)
    n = int(state.strand.n_active)
    nodes = np.asarray(sim.centre_line(params.sim, state.strand))
    return {"nodes": nodes[: n + 1], "n_active": n,
            "budget": env.sim_config.substeps, "max_gap_um": 1e6 * float(state.strand.max_gap),
            "dev_mean_mm": 1e3 * float(dev_mean), "dev_max_mm": 1e3 * float(dev_max),
            "reward_final": float(traj.reward[-1]), "dt_exceeded": bool(state.strand.dt_exceeded),
            "wall_s": time.perf_counter() - t0, **c_twin(env, params, nodes)}


def c_twin(env, params, nodes_mjx) -> dict:
    """The feedforward print of `env` on the C MuJoCo twin: its settled nodes against MJX's
    `nodes_mjx` (N+1, 2) m, and its settled step's reward."""
    from fp_jax.task.gym import PrintGymEnv

    g = PrintGymEnv(env=env, backend="c", action_mode="correction", params=params)
    g.reset(seed=0)
    for _ in range(env.n_steps):
        _, reward, _, _, info = g.step(np.zeros(3, np.float32))
    nodes_c = np.asarray(info["nodes"])
    return {"c_max_node_diff_mm": 1e3 * float(np.max(np.abs(nodes_c - nodes_mjx))), "c_reward_final": float(reward)}


def table(res: dict) -> str:
    rows = ["| task | moves' dt (ms) | budget | segments | max node change (mm) | % of extent | max gap (um) | "
            "settled dev mean / max (mm) | final reward | C twin: node distance (mm) / final reward |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in res.items():
        for row in r["rows"]:
            rows.append(f"| {name} | {row['dt_ms']:g} | {row['budget']} | {row['n_active']} | {row['max_change_mm']:.3f} "
                        f"| {row['pct_extent']:.2f} | {row['max_gap_um']:.1f} | {row['dev_mean_mm']:.2f} / "
                        f"{row['dev_max_mm']:.2f} | {row['reward_final']:.4f} | {row['c_max_node_diff_mm']:.3f} / "
                        f"{row['c_reward_final']:.4f} |")
    return "\n".join(rows)


def main(argv=None):
    cfg = parse(MoveDtConfig(), argv, __doc__.splitlines()[0]).check()
    out = run_dir(cfg.out, "bench_move_dt")
    res = {}
    for name in cfg.tasks:
        runs = [(d, settled(name, 1e-3 * d)) for d in cfg.dts_ms]
        ref = runs[0][1]["nodes"]
        extent = float(np.max(np.linalg.norm(ref - ref[:1], axis=-1)))
        rows = []
        for d, r in runs:
            k = min(len(ref), len(r["nodes"]))
            change = float(np.max(np.abs(r["nodes"][:k] - ref[:k])))
            rows.append({"dt_ms": d, "max_change_mm": 1e3 * change, "pct_extent": 100 * change / extent,
                         **{key: v for key, v in r.items() if key != "nodes"}})
            print(f"  {name} dt {d:g} ms: {json.dumps(rows[-1])}", flush=True)
        res[name] = {"extent_mm": 1e3 * extent, "rows": rows}
    summary = {"machine": machine(), "command": command("benchmarks.move_dt", argv), "config": dataclasses.asdict(cfg),
               "results": res}
    (out / "move_dt.json").write_text(json.dumps(summary, indent=1))
    print(table(res))
    print(f"wrote {out / 'move_dt.json'}")
    return summary


if __name__ == "__main__":
    main()
