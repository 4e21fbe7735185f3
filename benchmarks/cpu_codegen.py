"""Compile and run time of the strand's programs under the CPU code-generation choices: the chain
solver's block-tridiagonal solve (`SimConfig.tridiag` "pcr" or "scan") crossed with XLA's CPU
fusion emitters (on, XLA's default, or off, fp_jax's default: `fp_jax.jax_setup.XLA_CPU_FLAGS`).

Programs (no persistent cache; each configuration in its own process, since XLA reads its flags
once): a noise-free feedforward print of the semicircle task (10 moves, its N, forward only:
lower, compile, then the best of `--repeats` runs) and a reverse-mode program (value and gradient
of the tip height after one move of `--grad-substeps` substeps, N = 8, as in
tests/test_substeps.py: lower and compile).

    python -m benchmarks.cpu_codegen [--out runs/bench_cpu_codegen] [--repeats 3]

Writes <out>/cpu_codegen.json (machine, command, one row per configuration) and prints a table.
"""

from __future__ import annotations

import dataclasses
import os
import time

from benchmarks.subprocess_measure import measure_in_process, write_result
from experiments.cli import parse, run_dir


@dataclasses.dataclass(frozen=True)
class CodegenBenchConfig:
    """Which configurations to time and where the results go."""

    tridiag: tuple[str, ...] = ("pcr", "scan")  # SimConfig.tridiag values
    fusion_emitters: tuple[str, ...] = ("on", "off")  # XLA's CPU fusion emitters
    task: str = "semicircle"  # the printed task (forward program)
    repeats: int = 3  # runs of the compiled print (the best is reported)
    grad_substeps: int = 32  # substeps of the reverse-mode program's move
    out: str | None = None  # run directory (default runs/bench_cpu_codegen)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        from fp_jax.sim.chain.tridiag import METHODS

        if not self.tridiag or any(t not in METHODS for t in self.tridiag):
            raise ValueError(f"--tridiag must be among {METHODS}, got {self.tridiag}")
        if not self.fusion_emitters or any(f not in ("on", "off") for f in self.fusion_emitters):
            raise ValueError(f"--fusion-emitters must be among on, off, got {self.fusion_emitters}")
        from fp_jax.jax_setup import xla_knows_flag

        if "off" in self.fusion_emitters and not xla_knows_flag("--xla_cpu_use_fusion_emitters"):
            raise ValueError("--fusion-emitters off: this jaxlib's XLA has no --xla_cpu_use_fusion_emitters flag "
                             "(it has only the fusion emitters)")
        if self.repeats < 1 or self.grad_substeps < 1:
            raise ValueError("need --repeats >= 1 and --grad-substeps >= 1")
        return self


def measure(task: str, tridiag: str, repeats: int, grad_substeps: int) -> dict:
    """One configuration's timings in this process (its XLA flags are already set)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from fp_jax import sim as F
    from fp_jax.task import rollout
    from fp_jax.task.tasks import TASKS

    env = TASKS[task].env(n_steps=10)
    params = env.make_params()
    params = params.replace(sim=F.build(dataclasses.replace(env.sim_config, tridiag=tridiag), params.pla))

    def run(p):
        s, tr = rollout.rollout(env, p, rollout.feedforward_policy(env))
        return tr.reward, s.strand.time

    t0 = time.perf_counter()
    low = jax.jit(run).lower(params)
    t1 = time.perf_counter()
    prog = low.compile()
    t2 = time.perf_counter()
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        reward, sim_s = jax.block_until_ready(prog(params))
        runs.append(time.perf_counter() - t)
    fused = prog.as_text().count(" fusion(")

    cfg = F.SimConfig(n_segments=8, segment_length=1.5e-3, substeps=grad_substeps, tridiag=tridiag)
    pla = F.PLA(extrusion_speed=0.01)
    fil = F.build(cfg, pla)
    s0 = F.init(fil, pla, jnp.zeros(2))
    cmd = jnp.array([0.72e-3, 0.96e-3, 0.015], jnp.float32)

    def tip(c):
        s = F.step(fil, pla, s0, c)
        return F.centre_line(fil, s)[-1, 1]

    t3 = time.perf_counter()
    glow = jax.jit(jax.value_and_grad(tip)).lower(cmd)
    t4 = time.perf_counter()
    gprog = glow.compile()
    t5 = time.perf_counter()
    value, grad = gprog(cmd)
    return {"print": {"lower_s": t1 - t0, "compile_s": t2 - t1, "run_s_best": min(runs), "simulated_s": float(sim_s),
                      "fusions": fused, "reward_sum": float(np.sum(reward))},
            "reverse": {"lower_s": t4 - t3, "compile_s": t5 - t4, "fusions": gprog.as_text().count(" fusion("),
                        "grad_finite": bool(np.all(np.isfinite(np.asarray(grad))))}}


def main(argv=None):
    args = parse(CodegenBenchConfig(), argv, __doc__.splitlines()[0]).check()
    out = run_dir(args.out, "bench_cpu_codegen") / "cpu_codegen.json"
    rows = []
    for emit in args.fusion_emitters:
        for tri in args.tridiag:
            env = dict(os.environ, JAX_PLATFORMS="cpu", FP_JAX_XLA_DEFAULTS="0" if emit == "on" else "1")
            flags = env.get("XLA_FLAGS", "").replace("--xla_cpu_use_fusion_emitters=false", "").strip()
            env["XLA_FLAGS"] = flags
            row = {"tridiag": tri, "fusion_emitters": emit,
                   **measure_in_process("benchmarks.cpu_codegen",
                                        f"measure({args.task!r}, {tri!r}, {args.repeats}, {args.grad_substeps})",
                                        env, f"tridiag={tri} fusion emitters {emit}")}
            rows.append(row)
            p, g = row["print"], row["reverse"]
            print(f"tridiag {tri:4s} fusion emitters {emit:3s}: print lower {p['lower_s']:4.1f} s compile "
                  f"{p['compile_s']:5.1f} s run {p['run_s_best']:5.2f} s ({p['fusions']} fusions); reverse lower "
                  f"{g['lower_s']:4.1f} s compile {g['compile_s']:5.1f} s ({g['fusions']} fusions)", flush=True)
    return write_result(out, "benchmarks.cpu_codegen", argv, dataclasses.asdict(args), rows)


if __name__ == "__main__":
    main()
