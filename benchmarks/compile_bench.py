"""Compile time (lower + XLA compile, no persistent cache) of the semicircle experiment's jitted
programs on the default JAX backend: `env.reset`, `env.step` (one control step: the move's
substeps, the settle of the last step, rasteriser, reward), one DDPG update (`ddpg.update`, the
training's batch), the training's init (networks, Adam states, buffer, env reset) and the whole
10-episode `train`, for 1 and V vmapped seeds.

    python -m benchmarks.compile_bench [--seeds 1 64] [--out runs/bench_compile]
    JAX_PLATFORMS=cpu python -m benchmarks.compile_bench

Writes <out>/compile.json (machine, command, results).
"""

from __future__ import annotations

import dataclasses
import json
import time

from benchmarks.filament_bench import command, machine
from benchmarks.train_bench import check_training_flags, make_task
from experiments.cli import parse, run_dir


def _time(fn, *args) -> dict:
    """Seconds to trace + lower and to compile `fn` (already jitted) for `args`."""
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return {"lower_s": t1 - t0, "compile_s": t2 - t1, "total_s": t2 - t0}


@dataclasses.dataclass(frozen=True)
class CompileBenchConfig:
    """The programs to compile (the semicircle task) and where the results go."""

    seeds: tuple[int, ...] = (1,)  # vmapped seed counts of `train`
    episodes: int = 10
    n_steps: int = 10  # moves per episode
    ve: float = 0.013  # extrusion speed, m/s
    h_conv: float = 150.0  # W/(m^2 K)
    substep_loop: str = "while"  # PrintEnv.substep_loop
    out: str | None = None  # run directory (default runs/bench_compile)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        check_training_flags(self)
        return self


def main(argv=None):
    args = parse(CompileBenchConfig(), argv, __doc__.splitlines()[0])
    out = run_dir(args.out, "bench_compile") / "compile.json"

    import jax
    import jax.numpy as jnp

    from fp_jax.learn import ddpg, train
    from fp_jax.learn.replay import Transition

    info = machine()  # no persistent compilation cache here: compile time is what is measured
    print("machine:", info, flush=True)
    env, params = make_task(args.n_steps, args.ve, args.h_conv, args.substep_loop)
    info["task"] = {"n_segments": env.sim_config.n_segments, "substep_budget_per_move": env.sim_config.substeps,
                    "substep_loop": env.substep_loop, "settle_s": env.settle_s, "solver": env.sim_config.solver}
    key = jax.random.PRNGKey(0)
    rows = []

    r = _time(jax.jit(env.reset), key, params)
    rows.append({"program": "env.reset", "seeds": 1, **r})
    state = jax.jit(env.reset)(key, params)
    r = _time(jax.jit(env.step), state, env.feedforward(state))
    rows.append({"program": "env.step", "seeds": 1, **r})
    tcfg = train.TrainConfig(n_episodes=args.episodes)
    hyper = ddpg.Hyper(updates_per_step=tcfg.max_updates_per_step)
    d = ddpg.init(key, env.obs_dim, env.act_dim, hyper, tcfg.net, env.action_scale)
    b, z = tcfg.batch_size, jnp.zeros
    batch = Transition(z((b, env.obs_dim)), z((b, env.act_dim)), z(b), z((b, env.obs_dim)), z(b))
    rows.append({"program": "ddpg.update", "seeds": 1, **_time(jax.jit(ddpg.update), d, batch, hyper)})
    init_fn, _ = train.make_train_parts(tcfg, env)
    for v in args.seeds:
        fn = jax.jit(jax.vmap(lambda k: init_fn(k, hyper, params)))
        rows.append({"program": "train init", "seeds": v, **_time(fn, jax.random.split(key, v))})
    for v in args.seeds:
        fn = jax.jit(jax.vmap(train.make_train(tcfg, env), in_axes=(0, None, None)))
        r = _time(fn, jax.random.split(key, v), hyper, params)
        rows.append({"program": f"train ({args.episodes} episodes)", "seeds": v, **r})
    for row in rows:
        print(f"  {row['program']:24s} seeds {row['seeds']:5d}: lower {row['lower_s']:6.1f}s "
              f"compile {row['compile_s']:6.1f}s", flush=True)

    out.write_text(json.dumps({"machine": info, "command": command("benchmarks.compile_bench", argv),
                               "seeds": "jax.random.split(PRNGKey(0), V)", "config": dataclasses.asdict(args),
                               "results": rows}, indent=2))
    print("| program | seeds | trace + lower (s) | XLA compile (s) | total (s) |\n|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['program']} | {row['seeds']} | {row['lower_s']:.1f} | {row['compile_s']:.1f} | {row['total_s']:.1f} |")
    print("wrote", out)


if __name__ == "__main__":
    main()
