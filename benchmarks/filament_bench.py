"""Speed of the MJX strand simulator vs the number of segments N (CPU wall clock).

For each N: compile time (first call minus second call) and substeps/s of a jitted `print_path`
over a fixed 6-command leaning line, for one environment and vmapped over a batch of PLA
parameter sets (different extrusion speeds). Writes runs/bench/filament_bench.json.

    python -m benchmarks.filament_bench [--n 10 40 100 200] [--batch 8] [--total-substeps 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax import filament as F

N_COMMANDS = 6
SEGMENT_LENGTH = 1e-3  # m
SPEED = 0.02  # m/s, nozzle speed of every command
MAX_PATH = 0.08  # m, keeps the whole print <= 4 s so dt <= dt_max at 2000 substeps


def commands(n_segments: int) -> np.ndarray:
    """(6, 3) commands: a leaning line up to 80% of the strand (at most MAX_PATH), at SPEED."""
    length = min(0.8 * n_segments * SEGMENT_LENGTH, MAX_PATH)
    d = np.array([np.sin(0.3), np.cos(0.3)])  # 0.3 rad from vertical
    p = np.linspace(0, length, N_COMMANDS + 1)[1:, None] * d[None]
    return np.concatenate([p, np.full((N_COMMANDS, 1), SPEED)], -1).astype(np.float32)


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, out


def bench_one(n_segments: int, total_substeps: int, batch: int, repeats: int = 1) -> dict:
    substeps = max(1, total_substeps // N_COMMANDS)
    cfg = F.SimConfig(n_segments=n_segments, segment_length=SEGMENT_LENGTH, substeps=substeps)
    sim = F.build(cfg)
    cmds = jnp.asarray(commands(n_segments))
    start = jnp.zeros(2)
    total = substeps * N_COMMANDS

    def run(sim, pla, cmds):
        return F.print_path(sim, pla, F.init(sim, pla, start), cmds)

    single = jax.jit(run)
    batched = jax.jit(jax.vmap(run, in_axes=(None, 0, None)))
    pla1 = F.PLA(extrusion_speed=SPEED)
    ves = np.linspace(0.5, 1.5, batch) * SPEED
    plas = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[F.PLA(extrusion_speed=float(v)) for v in ves])

    res = {"n_segments": n_segments, "substeps_per_command": substeps, "total_substeps": total,
           "batch": batch}
    for name, fn, pla, b in (("single", single, pla1, 1), ("batched", batched, plas, batch)):
        t_first, out = _timed(fn, sim, pla, cmds)
        runs = [_timed(fn, sim, pla, cmds)[0] for _ in range(repeats)]
        t_run = min(runs)
        res[name] = {
            "first_call_s": t_first,
            "run_s": t_run,
            "compile_s": t_first - t_run,
            "substeps_per_s": total / t_run,
            "env_substeps_per_s": b * total / t_run,
            "us_per_env_substep": 1e6 * t_run / (b * total),
            "n_active": np.asarray(out.n_active).tolist(),
            "max_gap_m": float(np.max(out.max_gap)),
            "dt_exceeded": bool(np.any(out.dt_exceeded)),
            "finite": bool(np.all(np.isfinite(np.asarray(out.data.qpos)))),
        }
        print(f"  N={n_segments:4d} {name:8s} first {t_first:7.2f}s run {t_run:7.3f}s "
              f"compile {t_first - t_run:7.2f}s  {b * total / t_run:9.0f} env-substeps/s", flush=True)
    return res


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def machine() -> dict:
    return {
        "processor": platform.processor(),
        "cpu_model": _cpu_model(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "devices": [str(d) for d in jax.devices()],
        "jax": jax.__version__,
        "load_avg_at_start": list(os.getloadavg()),
    }


def table(results: list[dict]) -> str:
    base = results[0]
    rows = ["| N | substeps | compile 1 env (s) | substeps/s 1 env | us/substep 1 env | compile batch (s) "
            "| env-substeps/s batch | us/env-substep batch | cost/substep vs N=%d (1 env) |" % base["n_segments"],
            "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        s, b = r["single"], r["batched"]
        rel = s["us_per_env_substep"] / base["single"]["us_per_env_substep"]
        rel_n = r["n_segments"] / base["n_segments"]
        rows.append(f"| {r['n_segments']} | {r['total_substeps']} | {s['compile_s']:.1f} | {s['substeps_per_s']:.0f} "
                    f"| {s['us_per_env_substep']:.0f} | {b['compile_s']:.1f} | {b['env_substeps_per_s']:.0f} "
                    f"| {b['us_per_env_substep']:.0f} | {rel:.2f}x (N ratio {rel_n:.0f}x) |")
    return "\n".join(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[10, 40, 100, 200], help="segment counts N")
    ap.add_argument("--batch", type=int, default=8, help="vmapped PLA parameter sets")
    ap.add_argument("--total-substeps", type=int, default=2000, help="substeps per run (6 commands)")
    ap.add_argument("--total-substeps-large", type=int, default=None,
                    help="substeps per run for N >= --large-n (default: same as --total-substeps)")
    ap.add_argument("--large-n", type=int, default=200, help="N from which --total-substeps-large applies")
    ap.add_argument("--repeats", type=int, default=1, help="timed calls after the first (min is kept)")
    ap.add_argument("--out", default="runs/bench/filament_bench.json")
    args = ap.parse_args(argv)
    info = machine()
    print("machine:", info, flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results = []
    for n in args.n:
        large = n >= args.large_n and args.total_substeps_large
        total = args.total_substeps_large if large else args.total_substeps
        results.append(bench_one(n, total, args.batch, args.repeats))
        # written after every N so a long run keeps what it measured
        out.write_text(json.dumps({"machine": info, "speed_m_s": SPEED, "segment_length_m": SEGMENT_LENGTH,
                                   "n_commands": N_COMMANDS, "argv": vars(args), "results": results}, indent=2))
    print(table(results))
    print("wrote", out)


if __name__ == "__main__":
    main()
