"""Compile and run time of the semicircle's noise-free feedforward print (10 moves, its N) under
the CPU choices of the chain solver's block solve and of XLA's YNNPACK fusions.

A variant is "halve_above,unroll,max_runs": `tridiag.THOMAS_BLOCKS` (odd-even halvings run while
more blocks are left; a large value: none), `tridiag.SCAN_UNROLL` (the Thomas scan's unroll) and
`static_index.MAX_RUNS` (-1: plain gathers and scatters instead of static slices). The variants
of one YNNPACK setting run in one process (fresh traces, no persistent cache), interleaved over
`--repeats` runs (the best counts); each setting in its own process, since XLA reads its flags
once, and the settings' processes alternate `--rounds` times (the machine's speed drifts: the best
compile and run of a variant over its rounds are reported).

    python -m benchmarks.cpu_solve [--out runs/bench_cpu_solve] [--ynn off on]

Writes <out>/cpu_solve.json (machine, command, one row per setting and variant) and a table.
"""

from __future__ import annotations

import dataclasses
import os
import time

from benchmarks.subprocess_measure import measure_in_process, write_result
from experiments.cli import parse, run_dir
from fp_jax.jax_setup import XLA_CPU_FLAGS, xla_knows_flag

YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type="


@dataclasses.dataclass(frozen=True)
class SolveBenchConfig:
    """Which variants to time and where the results go."""

    variants: tuple[str, ...] = ("1000,1,-1", "1000,1,24", "24,1,24", "12,1,24")
    ynn: tuple[str, ...] = ("off", "on")  # XLA's YNNPACK fusions (off: fp_jax's default)
    task: str = "semicircle"
    repeats: int = 4  # interleaved rounds of runs within a process (the best is reported)
    rounds: int = 2  # processes per YNNPACK setting, alternating between the settings (the best counts)
    out: str | None = None  # run directory (default runs/bench_cpu_solve)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        for v in self.variants:
            parts = v.split(",")
            if len(parts) != 3 or not all(p.lstrip("-").isdigit() for p in parts) or int(parts[0]) < 1 \
                    or int(parts[1]) < 1:
                raise ValueError(f"--variants: each is 'halve_above,unroll,max_runs' (ints, the first two >= 1), "
                                 f"got {v!r}")
        if not self.ynn or any(y not in ("on", "off") for y in self.ynn):
            raise ValueError(f"--ynn must be among on, off, got {self.ynn}")
        if self.repeats < 1 or self.rounds < 1:
            raise ValueError("need --repeats >= 1 and --rounds >= 1")
        return self


def measure(task: str, variants, repeats: int) -> list[dict]:
    """Each variant's compile and best run in this process (its XLA flags are already set)."""
    import jax
    import numpy as np

    from fp_jax.sim.chain import static_index, tridiag
    from fp_jax.task import rollout
    from fp_jax.task.tasks import TASKS

    env = TASKS[task].env(n_steps=10)
    params = env.make_params()
    progs = []
    for v in variants:
        halve, unroll, runs = (int(p) for p in v.split(","))
        tridiag.THOMAS_BLOCKS, tridiag.SCAN_UNROLL, static_index.MAX_RUNS = halve, unroll, runs

        def run(p):  # a new function per variant: a fresh trace under the constants above
            s, tr = rollout.rollout(env, p, rollout.feedforward_policy(env))
            return tr.reward, s.strand.time

        t0 = time.perf_counter()
        prog = jax.jit(run).lower(params).compile()
        compile_s = time.perf_counter() - t0
        reward, sim_s = jax.block_until_ready(prog(params))
        progs.append({"variant": v, "compile_s": compile_s, "runs": [], "simulated_s": float(sim_s),
                      "reward_sum": float(np.sum(reward)), "fusions": prog.as_text().count(" fusion("), "_p": prog})
    for _ in range(repeats):
        for row in progs:
            t = time.perf_counter()
            jax.block_until_ready(row["_p"](params))
            row["runs"].append(time.perf_counter() - t)
    return [{k: v for k, v in row.items() if k != "_p"} | {"run_s_best": min(row["runs"])} for row in progs]


def _measure_in_process(args, ynn: str) -> list[dict]:
    """`measure` in a new process with XLA's YNNPACK fusions `ynn` ("on": XLA's default)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if ynn == "on":  # fp_jax's other defaults, without the YNNPACK flag
        env["FP_JAX_XLA_DEFAULTS"] = "0"
        kept = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(YNN_OFF[:-1])]
        env["XLA_FLAGS"] = " ".join(kept + [f for f in XLA_CPU_FLAGS if f != YNN_OFF and xla_knows_flag(f)])
    return measure_in_process("benchmarks.cpu_solve", f"measure({args.task!r}, {list(args.variants)!r}, {args.repeats})",
                              env, f"YNNPACK {ynn}")


def main(argv=None):
    args = parse(SolveBenchConfig(), argv, __doc__.splitlines()[0]).check()
    out = run_dir(args.out, "bench_cpu_solve") / "cpu_solve.json"
    best = {}
    for _ in range(args.rounds):
        for ynn in args.ynn:
            for row in _measure_in_process(args, ynn):
                key = (ynn, row["variant"])
                if key in best:
                    row = row | {k: min(row[k], best[key][k]) for k in ("compile_s", "run_s_best")}
                    row["runs"] = best[key]["runs"] + row["runs"]
                best[key] = row
    rows = [{"ynn": ynn, **row} for (ynn, _), row in best.items()]
    for row in rows:
        print(f"YNNPACK {row['ynn']:3s} variant {row['variant']:10s}: compile {row['compile_s']:5.2f} s, run "
              f"{row['run_s_best']:.3f} s ({row['simulated_s']:.2f} s simulated, {row['fusions']} fusions)", flush=True)
    return write_result(out, "benchmarks.cpu_solve", argv, dataclasses.asdict(args), rows)


if __name__ == "__main__":
    main()
