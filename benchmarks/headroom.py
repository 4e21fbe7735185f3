"""Reward headroom over the feedforward print: how much Eq. 12 reward better actions can reach.

For each plant (print speed ve, convection coefficient h) this prints the task with
  * the feedforward actions (episode 1 of every training),
  * every constant normalised correction c on a k^3 grid (a = a_r,t + scale * c at each step),
  * B random per-step correction sequences c_t ~ U[-1, 1]^3 (a crude search over open-loop plans),
and reports the average episode reward (the quantity of the paper's Figs. 7/8), the final-step
reward and the final centre line's distance from the desired curve. The best of these is a lower
bound on what a learned policy can reach, so it says whether "+15% over episode 1" is possible on
that plant at all. All rollouts of one ve are one jitted vmap (fast on a GPU).

    python -m benchmarks.headroom --task semicircle --ve 0.01 0.015 --h-conv 250 120 --grid 3 --random 64
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax import curves, env as env_mod, filament
from fp_jax.jax_setup import enable_compilation_cache

TASKS = {"semicircle": env_mod.semicircle_env, "straight_line": env_mod.straight_line_env}


def rollout(env, params, corrections):
    """Episode with normalised corrections (n_steps, 3); returns (rewards (n,), dev_mean_m,
    dev_max_m) with the deviation of the final centre line from the desired curve."""
    poly = curves.dense_polyline(env.curve)
    s = env.reset(jax.random.PRNGKey(0), params)

    def body(s, c):
        s2 = env.step(s, env.feedforward(s) + env.action_scale * c)
        return s2, s2.reward

    s, r = jax.lax.scan(body, s, corrections)
    nodes, mask = s.info["nodes"], s.info["mask"]
    d = curves.distance_to_polyline(nodes[1:], poly)
    w = mask.astype(d.dtype)
    return r, jnp.sum(d * w) / jnp.maximum(jnp.sum(w), 1.0), jnp.max(jnp.where(mask, d, 0.0))


def run(task, ve, h_list, grid, n_random, correction_m, n_steps, seed=0):
    env = TASKS[task](n_steps=n_steps, ve=ve, correction_m=correction_m)
    base = env.make_params(filament.PLA(extrusion_speed=ve))
    g = np.linspace(-1.0, 1.0, grid) if grid > 1 else np.zeros(1)
    const = np.array(list(itertools.product(g, g, g)), np.float32)  # (k^3, 3)
    plans = np.repeat(const[:, None, :], n_steps, axis=1)
    rnd = np.asarray(jax.random.uniform(jax.random.PRNGKey(seed), (n_random, n_steps, 3), minval=-1, maxval=1))
    plans = np.concatenate([np.zeros((1, n_steps, 3), np.float32), plans, rnd]).astype(np.float32)
    P = plans.shape[0]
    hs = np.repeat(np.asarray(h_list, np.float32), P)
    cs = np.tile(plans, (len(h_list), 1, 1))

    def one(h, c):
        params = base.replace(pla=base.pla.replace(h_conv=h))
        return rollout(env, params, c)

    f = jax.jit(jax.vmap(one))
    t0 = time.time()
    r, dmean, dmax = jax.device_get(f(jnp.asarray(hs), jnp.asarray(cs)))
    wall = time.time() - t0
    rows = []
    for i, h in enumerate(h_list):
        sl = slice(i * P, (i + 1) * P)
        ri, mi, xi = r[sl], dmean[sl], dmax[sl]
        avg = ri.mean(1)
        k_const = 1 + int(np.argmax(avg[1 : 1 + len(const)]))
        k_best = int(np.argmax(avg))
        rows.append(
            {
                "task": task, "ve_m_s": ve, "h_conv": float(h), "correction_m": correction_m,
                "ff_reward_mean": float(avg[0]), "ff_reward_final": float(ri[0, -1]),
                "ff_dev_mean_mm": 1e3 * float(mi[0]), "ff_dev_max_mm": 1e3 * float(xi[0]),
                "best_const_c": plans[k_const, 0].tolist(), "best_const_reward_mean": float(avg[k_const]),
                "best_const_dev_mean_mm": 1e3 * float(mi[k_const]),
                "best_any_reward_mean": float(avg[k_best]), "best_any_dev_mean_mm": 1e3 * float(mi[k_best]),
                "best_any_is_random": bool(k_best > len(const)),
                "n_plans": P, "nan_fraction": float(np.mean(~np.isfinite(avg))),
            }
        )
    return rows, wall, env.sim_config


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=sorted(TASKS), default="semicircle")
    ap.add_argument("--ve", type=float, nargs="+", default=[0.01], help="print = extrusion speed, m/s")
    ap.add_argument("--h-conv", type=float, nargs="+", default=[250.0], help="W/(m^2 K)")
    ap.add_argument("--grid", type=int, default=3, help="points per axis of the constant-correction grid")
    ap.add_argument("--random", type=int, default=16, help="random per-step correction plans")
    ap.add_argument("--correction-m", type=float, default=0.002)
    ap.add_argument("--n-steps", type=int, default=10)
    ap.add_argument("--out", default="runs/bench/headroom.json")
    a = ap.parse_args(argv)
    enable_compilation_cache()
    allrows = []
    print(f"device {jax.devices()[0]}")
    hdr = f"{'ve mm/s':>7} {'h':>5} | {'ff R':>6} {'ff dev mm':>9} | {'const R':>7} {'gain':>6} | {'best R':>6} {'gain':>6} {'dev mm':>6}"
    for ve in a.ve:
        rows, wall, sc = run(a.task, ve, a.h_conv, a.grid, a.random, a.correction_m, a.n_steps)
        print(f"[{a.task}] ve {1e3 * ve:g} mm/s: N={sc.n_segments}, {sc.substeps} substeps/move, "
              f"{rows[0]['n_plans'] * len(rows)} rollouts in {wall:.1f} s (incl. compile)")
        print(hdr)
        for r in rows:
            r["wall_s"] = wall
            print(f"{1e3 * ve:7.1f} {r['h_conv']:5.0f} | {r['ff_reward_mean']:6.3f} {r['ff_dev_mean_mm']:4.2f}/{r['ff_dev_max_mm']:4.2f} | "
                  f"{r['best_const_reward_mean']:7.3f} {r['best_const_reward_mean'] / r['ff_reward_mean'] - 1:+6.1%} | "
                  f"{r['best_any_reward_mean']:6.3f} {r['best_any_reward_mean'] / r['ff_reward_mean'] - 1:+6.1%} {r['best_any_dev_mean_mm']:6.2f}")
        allrows += rows
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": str(jax.devices()[0]), "rows": allrows}, indent=2))
    print("wrote", out)


if __name__ == "__main__":
    main()
