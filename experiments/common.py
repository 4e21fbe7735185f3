"""Shared runner for the paper's experiments: build the env, train vmapped over seeds in one
jitted program, log per episode, write runs/<name>/metrics.json and figures."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from fp_jax import ddpg, train  # noqa: E402
from fp_jax.jax_setup import enable_compilation_cache  # noqa: E402


@dataclasses.dataclass
class ExperimentConfig:
    """Typed settings of one experiment (CLI flags of the same names)."""

    name: str = "semicircle"
    seeds: int = 2
    seed: int = 0
    episodes: int = 10
    n_steps: int = 10
    ve: float = 0.01  # m/s
    h_conv: float = 250.0  # W/(m^2 K)
    updates_per_step: int = 16
    out: str = "runs"


def parse(defaults: ExperimentConfig) -> ExperimentConfig:
    p = argparse.ArgumentParser(description=f"fp_jax experiment: {defaults.name}")
    for f in dataclasses.fields(defaults):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(getattr(defaults, f.name)), default=getattr(defaults, f.name))
    ns = p.parse_args()
    cfg = ExperimentConfig(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(defaults)})
    if cfg.seeds < 1 or cfg.episodes < 1:
        p.error("--seeds and --episodes must be >= 1")
    return cfg


def run(cfg: ExperimentConfig, make_env) -> dict:
    enable_compilation_cache()
    out = Path(cfg.out) / cfg.name
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(n_steps=cfg.n_steps, ve=cfg.ve)
    from fp_jax import filament

    params = env.make_params(filament.PLA(extrusion_speed=cfg.ve, h_conv=cfg.h_conv))
    tcfg = train.TrainConfig(n_episodes=cfg.episodes, max_updates_per_step=cfg.updates_per_step)
    hyper = ddpg.Hyper(updates_per_step=cfg.updates_per_step)
    train_fn = train.make_train(tcfg, env)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    batched = jax.jit(jax.vmap(train_fn, in_axes=(0, None, None)))
    print(f"[{cfg.name}] {cfg.seeds} seeds x {cfg.episodes} episodes x {cfg.n_steps} moves, "
          f"N={env.sim_config.n_segments} segments, {env.sim_config.substeps} substeps/move; compiling...", flush=True)
    t0 = time.time()
    _, metrics = batched(keys, hyper, params)
    metrics = jax.device_get(metrics)
    wall = time.time() - t0
    rewards = np.asarray(metrics["reward_mean"])  # (seeds, episodes)
    for e in range(cfg.episodes):
        r = rewards[:, e]
        print(f"[{cfg.name}] episode {e + 1:2d}: mean reward {np.median(r):.4f} (median over seeds; min {r.min():.4f}, max {r.max():.4f})")
    gain = float(np.median(rewards[:, -1] / rewards[:, 0]) - 1.0)
    info = metrics["final_info"]
    summary = {
        "config": dataclasses.asdict(cfg),
        "wall_s_including_compile": wall,
        "device": str(jax.devices()[0]),
        "episode_reward_mean": rewards.tolist(),
        "median_gain_last_vs_first": gain,
        "clipped_fraction": float(np.mean(np.asarray(metrics["final_info"]["clipped"]))),
        "overflow_max": int(np.max(info["overflow"])),
        "dt_exceeded_any": bool(np.any(info["dt_exceeded"])),
        "max_gap_m": float(np.max(info["max_gap"])),
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=2))
    np.savez(out / "trajectories.npz", actions=metrics["actions"], feedforward=metrics["feedforward"],
             nodes=info["nodes"], mask=info["mask"], radius=info["radius"], rewards=metrics["rewards"])
    figures(out, cfg, env, params, metrics, rewards)
    print(f"[{cfg.name}] last/first episode reward: {1 + gain:.3f}x (median over seeds); "
          f"wall {wall:.0f} s including compile; wrote {out}/metrics.json and figures", flush=True)
    return summary


def figures(out: Path, cfg, env, params, metrics, rewards):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fp_jax import curves

    # Fig. 7/8: average episode reward, median and spread over seeds
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ep = np.arange(1, rewards.shape[1] + 1)
    ax.plot(ep, np.median(rewards, 0), "o-", label="median over seeds")
    ax.fill_between(ep, rewards.min(0), rewards.max(0), alpha=0.25, label="min-max")
    ax.set_xlabel("episode")
    ax.set_ylabel("average episode reward (Eq. 12)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "reward_curve.png", dpi=120)
    plt.close(fig)

    # Fig. 5/6: rows for episodes 1, 2, 5, 10 (seed 0): strand vs reference; actions vs feedforward
    poly = np.asarray(curves.dense_polyline(env.curve))
    rows = [e for e in (1, 2, 5, 10) if e <= cfg.episodes]
    fig, axes = plt.subplots(len(rows), 2, figsize=(6, 2.6 * len(rows)), squeeze=False)
    for i, e in enumerate(rows):
        nodes = np.asarray(metrics["final_info"]["nodes"][0, e - 1])
        mask = np.asarray(metrics["final_info"]["mask"][0, e - 1])
        k = int(mask.sum()) + 1
        a, b = axes[i]
        a.plot(poly[:, 0] * 1e3, poly[:, 1] * 1e3, color="0.6", lw=4, label="reference")
        a.plot(nodes[:k, 0] * 1e3, nodes[:k, 1] * 1e3, "g-", lw=1.5, label="strand")
        a.set_aspect("equal")
        a.set_title(f"episode {e}: final strand", fontsize=9)
        ff = np.asarray(metrics["feedforward"][0, e - 1])
        act = np.asarray(metrics["actions"][0, e - 1])
        p0 = np.asarray(params.points[0])
        b.plot(*(np.vstack([p0, ff[:, :2]]) * 1e3).T, "g.-", label="feedforward")
        b.plot(*(np.vstack([p0, act[:, :2]]) * 1e3).T, "r.-", label="actual")
        b.set_aspect("equal")
        b.set_title(f"episode {e}: actions (mm)", fontsize=9)
        if i == 0:
            a.legend(fontsize=7)
            b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "episodes.png", dpi=120)
    plt.close(fig)
