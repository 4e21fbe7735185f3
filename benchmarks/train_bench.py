"""Wall time per seed of the semicircle experiment (10 episodes of 10 moves): fp_jax's jitted
DDPG (1 seed, or V vmapped seeds) vs Stable-Baselines3 DDPG (PyTorch) on the Gymnasium wrapper
with the C MuJoCo strand (`fp_jax.task.gym.PrintGymEnv(backend="c")`).

Both learn the same thing: a normalised correction c in [-1, 1]^3 on top of the feedforward
action (Eq. 9, `action_mode="correction"`), with the same hyperparameters, read from the
fp_jax.learn.ddpg.Hyper / train.TrainConfig defaults at run time (recorded in the JSON): actor and
critic learning rates (SB3 has one; the subclass below sets the two optimisers separately), the
actor's L2 pull to the feedforward (`actor_l2`, added to SB3's actor loss), the per-episode OU
sigma decay (`sigma_decay`, a callback), tau, gamma, batch 16, buffer 1024,
16 gradient updates per env step once 16 transitions are stored (the same count; checked),
64-64 ReLU nets with tanh actor output and U[-3e-3, 3e-3] last layers, Adam(0.9, 0.999, 1e-8),
OU noise theta 0.15 (per env step), reset every episode, added to the actor output and clipped
to [-1, 1]. SB3 explores with the policy from step 1 (its uniform-random warm-up is switched
off, as fp_jax has none). Differences that remain: SB3's OU noise is Euler-discretised, so its
sigma is set to sigma sqrt((2 - theta) / 2) to give the same stationary std as fp_jax's exact
OU; PyTorch's default init of the hidden layers; float32 torch vs float32 JAX numerics.

fp_jax is timed as compile (lower + compile of the jitted vmapped train) and run (the compiled
call); "per seed" = run / V. SB3 is timed per seed (`model.learn`); the env's first reset/step
(jit compiles of PrintEnv's rasteriser/observation) are timed separately and not included.
SB3 and torch are imported only inside the SB3 part: the fp_jax part runs without them.
Rewards are the env's training reward (PrintEnv's, incl. its weighting of the settled last
step), mean per step of an episode, median over seeds. Episodes whose strand simulation blew up
(`info["diverged"]` at the episode's end; fp_jax: the same flag of PrintEnv, or a non-finite
strand) are counted.

    python -m benchmarks.train_bench [--episodes 10] [--seeds 1] [--sb3-seeds 1]
        [--skip-fp-jax] [--skip-sb3] [--substep-loop while] [--out runs/bench_train]
    python -m benchmarks.train_bench --seeds 1 64 1024 4096 --skip-sb3     # on the GPU machine

Writes <out>/train.json (machine, command, seeds, results).
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from benchmarks.filament_bench import command, machine
from experiments.cli import parse, run_dir


def make_task(n_steps: int, ve: float, h_conv: float, substep_loop: str = "while"):
    """The semicircle experiment's env and params (as experiments.semicircle with defaults)."""
    from fp_jax import sim
    from fp_jax.task.tasks import TASKS

    env = TASKS["semicircle"].env(n_steps=n_steps, ve=ve, substep_loop=substep_loop)
    return env, env.make_params(sim.PLA(extrusion_speed=ve, h_conv=h_conv))


def summary(rewards: np.ndarray) -> dict:
    """rewards (seeds, episodes) of per-step mean reward -> episode 1 vs last (median over seeds)."""
    r = np.asarray(rewards, np.float64)
    return {"episode_reward_mean": r.tolist(), "first_median": float(np.median(r[:, 0])),
            "last_median": float(np.median(r[:, -1])), "best_median": float(np.median(r.max(1)))}


# --- fp_jax --------------------------------------------------------------------------------
def bench_fp_jax(env, params, episodes: int, n_seeds: int, seed: int = 0) -> dict:
    import jax

    from fp_jax.learn import ddpg, train

    tcfg = train.TrainConfig(n_episodes=episodes)
    hyper = ddpg.Hyper(updates_per_step=tcfg.max_updates_per_step)
    fn = jax.jit(jax.vmap(train.make_train(tcfg, env), in_axes=(0, None, None)))
    keys = jax.random.split(jax.random.PRNGKey(seed), n_seeds)
    t0 = time.perf_counter()
    compiled = fn.lower(keys, hyper, params).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, metrics = compiled(keys, hyper, params)
    metrics = jax.device_get(metrics)
    t_run = time.perf_counter() - t0
    fin = metrics["final_info"]  # env info at each episode's end, leading axes (V, E)
    nodes = np.asarray(fin["nodes"])
    unstable = ~np.isfinite(nodes).reshape(*nodes.shape[:2], -1).all(-1)
    if "diverged" in fin:
        unstable |= np.asarray(fin["diverged"], bool)
    res = {
        "backend": f"fp_jax-{jax.devices()[0].platform}",
        "unstable_episodes_per_seed": unstable.sum(1).tolist(), "seeds": n_seeds, "episodes": episodes,
        "compile_s": t_compile, "run_s": t_run, "wall_per_seed_s": t_run / n_seeds,
        "wall_per_seed_incl_compile_s": (t_run + t_compile) / n_seeds,
        "gradient_updates_per_seed": int(np.sum(metrics["n_updates"][0])),
        "device": str(jax.devices()[0]),
        **summary(metrics["reward_mean"]),
    }
    print(f"  fp_jax V={n_seeds:5d}: compile {t_compile:6.1f}s run {t_run:8.1f}s = {res['wall_per_seed_s']:8.2f} s/seed; "
          f"reward ep1 {res['first_median']:.3f} -> ep{episodes} {res['last_median']:.3f}; "
          f"{res['gradient_updates_per_seed']} updates", flush=True)
    return res


# --- Stable-Baselines3 -----------------------------------------------------------------------
def bench_sb3(env, params, episodes: int, seed: int) -> dict:
    import gymnasium
    import stable_baselines3 as sb3
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    from fp_jax.learn import ddpg, train
    from fp_jax.task.gym import PrintGymEnv

    tcfg, hyper = train.TrainConfig(n_episodes=episodes), ddpg.Hyper()
    net = tcfg.net
    min_size = max(tcfg.warmup, tcfg.batch_size)
    if float(getattr(hyper, "twin", 0.0)) > 0.5:
        raise ValueError("Hyper.twin = 1 (clipped double Q) has no SB3 DDPG counterpart here (use sb3.TD3)")
    actor_l2 = float(getattr(hyper, "actor_l2", 0.0))
    sigma_decay = float(getattr(hyper, "sigma_decay", 1.0))
    # SB3's OU is Euler-discretised: this sigma gives fp_jax's (exact OU) stationary std
    sigma0 = float(hyper.sigma) * np.sqrt((2.0 - float(hyper.theta)) / 2.0)

    class TwoRateDDPG(sb3.DDPG):
        """SB3 DDPG with fp_jax's separate actor / critic learning rates and no random warm-up."""

        def _update_learning_rate(self, optimizers):
            for opt, lr in ((self.actor.optimizer, hyper.actor_lr), (self.critic.optimizer, hyper.critic_lr)):
                for g in opt.param_groups:
                    g["lr"] = lr

        def _sample_action(self, learning_starts, action_noise=None, n_envs=1):
            return super()._sample_action(0, action_noise, n_envs)

    class UnstableLog(gymnasium.Wrapper):
        """Records, per finished episode, whether the strand simulation blew up."""

        def __init__(self, e):
            super().__init__(e)
            self.unstable = []

        def step(self, action):
            out = self.env.step(action)
            if out[2] or out[3]:
                self.unstable.append(bool(out[4]["diverged"]))
            return out

    t0 = time.perf_counter()
    log = UnstableLog(PrintGymEnv(env, backend="c", action_mode="correction", params=params))
    genv = Monitor(log)
    genv.reset(seed=seed)
    genv.step(np.zeros(3, np.float32))  # first calls jit-compile PrintEnv's reset / clip / observation
    t_env_first = time.perf_counter() - t0
    genv.reset(seed=seed)
    genv.episode_returns, genv.episode_lengths, log.unstable = [], [], []

    noise = OrnsteinUhlenbeckActionNoise(
        mean=np.zeros(3), sigma=sigma0 * np.ones(3), theta=float(hyper.theta), dt=float(hyper.noise_dt),
    )

    class SigmaDecay(BaseCallback):
        """OU sigma of episode e (0-based) = sigma0 * sigma_decay**e, as train.episode_hyper."""

        def __init__(self):
            super().__init__()
            self.episode = 0

        def _on_step(self):
            if np.any(self.locals["dones"]):
                self.episode += 1
                noise._sigma = sigma0 * sigma_decay**self.episode * np.ones(3)
            return True

    model = TwoRateDDPG(
        "MlpPolicy", genv, learning_rate=hyper.critic_lr, buffer_size=tcfg.buffer_capacity,
        learning_starts=min_size - 1,  # SB3 trains after step t when t > learning_starts
        batch_size=tcfg.batch_size, tau=hyper.tau, gamma=hyper.gamma, train_freq=(1, "step"),
        gradient_steps=hyper.updates_per_step, action_noise=noise, seed=seed, device="cpu",
        policy_kwargs={"net_arch": list(net.actor_hidden), "activation_fn": torch.nn.ReLU,
                       "optimizer_kwargs": {"betas": (net.adam_b1, net.adam_b2), "eps": net.adam_eps}},
    )
    if list(net.actor_hidden) != list(net.critic_hidden):
        raise ValueError("SB3's net_arch list is shared by actor and critic; fp_jax's sizes differ")
    pol = model.policy
    with torch.no_grad():
        for seq in (pol.actor.mu, *pol.critic.q_networks):
            last = [m for m in seq if isinstance(m, torch.nn.Linear)][-1]
            last.weight.uniform_(-net.final_init, net.final_init)
            last.bias.uniform_(-net.final_init, net.final_init)
    pol.actor_target.load_state_dict(pol.actor.state_dict())
    pol.critic_target.load_state_dict(pol.critic.state_dict())
    if actor_l2 > 0:
        # fp_jax's actor loss is -mean Q(s, mu) + actor_l2 mean |mu|^2 (pull to the feedforward).
        # SB3's TD3/DDPG train() uses critic.q1_forward only in the actor loss, so returning
        # Q - actor_l2 |a|^2 there adds exactly that term (the critic loss uses critic(...)).
        q1 = pol.critic.q1_forward

        def q1_with_l2(obs, actions):
            return q1(obs, actions) - actor_l2 * (actions * actions).sum(dim=1, keepdim=True)

        pol.critic.q1_forward = q1_with_l2
    steps = episodes * env.n_steps
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=SigmaDecay())
    t_run = time.perf_counter() - t0
    returns = np.asarray(genv.get_episode_rewards()) / env.n_steps
    res = {
        "backend": "sb3-ddpg-torch-cpu+c-mujoco", "seeds": 1, "seed": seed, "episodes": episodes,
        "run_s": t_run, "wall_per_seed_s": t_run, "env_first_calls_s": t_env_first,
        "gradient_updates_per_seed": int(model._n_updates), "torch_threads": torch.get_num_threads(),
        "unstable_episodes_per_seed": [int(np.sum(log.unstable))], "unstable_episodes": log.unstable,
        "versions": {"stable_baselines3": sb3.__version__, "torch": torch.__version__},
        "hyper": {"actor_lr": float(hyper.actor_lr), "critic_lr": float(hyper.critic_lr), "tau": float(hyper.tau),
                  "gamma": float(hyper.gamma), "sigma_fp_jax": float(hyper.sigma), "sigma_sb3_euler": sigma0,
                  "theta": float(hyper.theta), "actor_l2": actor_l2, "sigma_decay": sigma_decay},
        **summary(returns[None]),
    }
    print(f"  sb3 seed {seed}: run {t_run:8.1f}s (+{t_env_first:.1f}s env jit); reward ep1 {res['first_median']:.3f} "
          f"-> ep{episodes} {res['last_median']:.3f}; {res['gradient_updates_per_seed']} updates", flush=True)
    return res


def table(results: list[dict]) -> str:
    head = "| learner | seeds | wall/seed (s) | compile (s) | updates/seed | reward ep 1 | reward last | best ep"
    rows = [head + " | unstable episodes/seed |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        comp = f"{r['compile_s']:.0f}" if "compile_s" in r else "-"
        rows.append(f"| {r['backend']} | {r['seeds']} | {r['wall_per_seed_s']:.2f} | {comp} "
                    f"| {r['gradient_updates_per_seed']} | {r['first_median']:.3f} | {r['last_median']:.3f} "
                    f"| {r['best_median']:.3f} | {max(r['unstable_episodes_per_seed'])} (max) |")
    return "\n".join(rows)


def check_training_flags(cfg) -> None:
    """ValueError naming the first bad one of the training flags this benchmark and
    `benchmarks.compile_bench` share (--seeds, --episodes, --n-steps, --ve, --h-conv, --substep-loop)."""
    if not cfg.seeds or min(cfg.seeds) < 1:
        raise ValueError(f"--seeds must be counts >= 1, got {cfg.seeds}")
    if cfg.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {cfg.episodes}")
    if cfg.n_steps < 2:
        raise ValueError(f"--n-steps must be >= 2, got {cfg.n_steps}")
    if not (cfg.ve > 0 and cfg.h_conv > 0):
        raise ValueError("--ve and --h-conv must be > 0")
    if cfg.substep_loop not in ("while", "scan", "fixed"):
        raise ValueError(f"--substep-loop must be while, scan or fixed, got {cfg.substep_loop!r}")


@dataclasses.dataclass(frozen=True)
class TrainBenchConfig:
    """The training to time (the semicircle task) and where the results go."""

    episodes: int = 10
    n_steps: int = 10  # moves per episode
    ve: float = 0.01  # extrusion speed, m/s
    h_conv: float = 250.0  # W/(m^2 K)
    seeds: tuple[int, ...] = (1,)  # vmapped seed counts V for fp_jax
    sb3_seeds: int = 1  # SB3 runs (seeds 0..k-1), one after another
    substep_loop: str = "while"  # PrintEnv.substep_loop of the fp_jax env ("fixed": every move at the budget)
    skip_fp_jax: bool = False
    skip_sb3: bool = False
    out: str | None = None  # run directory (default runs/bench_train)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        check_training_flags(self)
        if self.sb3_seeds < 0:
            raise ValueError(f"--sb3-seeds must be >= 0, got {self.sb3_seeds}")
        return self


def main(argv=None):
    args = parse(TrainBenchConfig(), argv, __doc__.splitlines()[0])
    out = run_dir(args.out, "bench_train") / "train.json"
    info = machine()  # imports jax; no persistent compilation cache, compile time is measured
    print("machine:", info, flush=True)
    env, params = make_task(args.n_steps, args.ve, args.h_conv, args.substep_loop)
    info["task"] = {"n_segments": env.sim_config.n_segments, "substep_budget_per_move": env.sim_config.substeps,
                    "substep_loop": env.substep_loop, "settle_s": env.settle_s}
    results: list[dict] = []
    seeds = {"fp_jax": "jax.random.split(PRNGKey(0), V)", "sb3": list(range(args.sb3_seeds))}

    def save():
        out.write_text(json.dumps({"machine": info, "command": command("benchmarks.train_bench", argv),
                                   "seeds": seeds, "config": dataclasses.asdict(args), "results": results},
                                  indent=2))

    if not args.skip_fp_jax:
        for v in args.seeds:
            results.append(bench_fp_jax(env, params, args.episodes, v))
            save()
    if not args.skip_sb3:
        for s in range(args.sb3_seeds):
            results.append(bench_sb3(env, params, args.episodes, s))
            save()
    save()
    print(table(results))
    print("wrote", out)


if __name__ == "__main__":
    main()
