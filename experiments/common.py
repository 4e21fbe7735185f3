"""The paper's experiments on the simulated rig (Sec. IV, Algorithm 1): DDPG with state
references trained on `seeds` vmapped seeds in one jitted program, one progress line per episode
while it runs, then the noise-free learned policy against the noise-free feedforward print on
the settled shape. Writes to the run directory: metrics.json, reward_curve.png (Figs. 7/8),
episodes.png (Figs. 5/6 from rendered frames), print_episode_<k>.gif (seed 0's prints of the
first and last episode, settle included) and seed 0's policy (policy/).

`--method` picks the learner: ddpg (the paper's, above), ilc (iterative learning control of the
targets from the settled image's 2-D reading) or ddpg_ctx (the contextual DDPG learner of
`fp_jax.learn.ddpg_print`, from `--pretrained` DIR of experiments.pretrain); the last two print
`episodes` times in the evaluation's env (`experiments.evaluate.case_env`) and end with the same
noise-free comparison (metrics.json only)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import parse, require_positive, run_dir
from fp_jax.jax_setup import enable_compilation_cache
from fp_jax.learn import ddpg, train
from fp_jax.learn.progress import FIELDS, Progress
from fp_jax.task import rollout
from fp_jax.task.tasks import TASKS, get_task

METHODS = ("ddpg", "ilc", "ddpg_ctx")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Settings of one experiment (flags of the same names)."""

    task: str = "semicircle"  # a built-in task: straight_line, semicircle or s_curve
    curve_points: str | None = None  # a CSV file of (x, z) points in metres instead of a built-in curve
    seeds: int = 2  # trainings vmapped in one program
    seed: int = 0  # PRNG seed of the first training
    episodes: int = 10  # training episodes per seed (the paper: 10)
    n_steps: int = 10  # moves per print
    ve: float | None = None  # print (= extrusion) speed, m/s; default: the task's
    h_conv: float | None = None  # convection coefficient of the plant, W/(m^2 K); default: the task's
    correction_m: float = 0.003  # largest target correction per axis, m
    final_weight: float = 10.0  # weight of the settled last step's reward
    hyper: ddpg.Hyper = ddpg.Hyper()  # DDPG hyperparameters
    ilc_prints: int = 0  # > 0: first learn the feedforward targets by ILC from the camera
    ilc_gain: float = 0.5  # ILC learning gain (dimensionless, in (0, 2))
    ilc_max_offset_m: float = 0.01  # largest ILC target offset per axis, m
    video: bool = True  # write GIFs of seed 0's first and last print
    method: str = "ddpg"  # ddpg (the paper's), ilc (2-D reading) or ddpg_ctx (contextual, see --pretrained)
    pretrained: str | None = None  # ddpg_ctx: experiments.pretrain's run directory (else not pre-trained)
    out: str | None = None  # run directory (default runs/<task>)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        if self.curve_points is None and self.task not in TASKS:
            raise ValueError(f"--task must be one of {', '.join(TASKS)} (or give --curve-points FILE), got {self.task!r}")
        for name in ("seeds", "episodes", "n_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        require_positive(self, "ve", "h_conv", "correction_m")
        if not (np.isfinite(self.final_weight) and self.final_weight >= 0):
            raise ValueError(f"--final-weight must be finite and >= 0, got {self.final_weight}")
        if self.ilc_prints < 0 or not 0.0 < self.ilc_gain < 2.0 or not self.ilc_max_offset_m > 0:
            raise ValueError("need --ilc-prints >= 0, 0 < --ilc-gain < 2 and --ilc-max-offset-m > 0")
        ddpg.check_hyper(self.hyper, "--hyper.")
        if self.method not in METHODS:
            raise ValueError(f"--method must be one of {', '.join(METHODS)}, got {self.method!r}")
        return self


def build(cfg: ExperimentConfig):
    """(task, env, params) of a (checked) config: the registry's task with its overrides."""
    task = get_task(cfg.task, cfg.curve_points)
    ve = cfg.ve or task.ve_m_s
    env = task.env(n_steps=cfg.n_steps, ve=ve, correction_m=cfg.correction_m, final_weight=cfg.final_weight)
    plant = task.plant(extrusion_speed=ve, **({} if cfg.h_conv is None else {"h_conv": cfg.h_conv}))
    return task, env, env.make_params(plant)


def ilc_feedforward(cfg: ExperimentConfig, env, params, log=print):
    """`cfg.ilc_prints` prints of iterative learning control (fp_jax.learn.ilc, camera only);
    returns params whose feedforward targets carry the offsets of the best print (by camera-seen
    error) and a summary. DDPG then learns its corrections on top of these a_r,t (Eq. 9)."""
    from experiments.ilc import describe_print
    from fp_jax.learn import ilc

    m = jax.device_get(jax.jit(ilc.make_ilc(env, cfg.ilc_prints))(params, cfg.ilc_gain, cfg.ilc_max_offset_m, 1.0))
    for k in range(cfg.ilc_prints):
        log(describe_print(f"{env.curve.name} ILC", m, k))
    best = int(np.argmin(m["seen_error_mean_m"]))
    params = params.replace(feedforward=params.feedforward.at[:, :2].add(np.asarray(m["offsets_m"][best])))
    finite = lambda v: np.where(np.isfinite(v), v, np.nan).tolist()  # noqa: E731  (inf: a failed print)
    return params, {k: finite(np.asarray(v, float)) for k, v in m.items()} | {"best_print": best + 1}


def noise_free_episodes(env, episode_p, ts, hyper):
    """The noise-free prints of the train state `ts`'s policies (one per seed), run by the
    compiled training episode `episode_p(ts, hyper)` with no exploration (sigma 0) and no updates
    (the env's reset is deterministic, so each is `rollout.rollout` of the greedy policy). Returns
    (Eq. 12 (mean, final), settled deviation (mean, max) m, diverged), each (seeds,). The program
    donates `ts`: pass a copy of a state still needed."""
    quiet = hyper.replace(sigma=0.0, updates_per_step=0)
    m = episode_p(ts, quiet)[1]
    dev = jax.vmap(lambda i: rollout.info_deviation(env, i))(m["final_info"])
    return (m["corr_mean"], m["corr_final"]), dev, m["diverged"]


def noise_free_feedforward(env, episode_p, ts, hyper):
    """The noise-free feedforward print: `noise_free_episodes` of any train state with its
    correction scale at 0 (the same print for every seed; seed 0's is returned, as scalars)."""
    ff_ts = ts.replace(ddpg=ts.ddpg.replace(action_scale=jnp.zeros_like(ts.ddpg.action_scale)))
    return jax.tree_util.tree_map(lambda x: x[0], noise_free_episodes(env, episode_p, ff_ts, hyper))


def run_prints(cfg: ExperimentConfig) -> dict:
    """--method ilc / ddpg_ctx: `episodes` prints of the task's plant (`seeds` learners for
    ddpg_ctx) next to the feedforward print, in the evaluation's env; metrics.json."""
    from experiments.evaluate import EvalConfig, case_env
    from fp_jax.learn import ddpg_print, learners, pretrain, rounds
    from fp_jax.learn.methods import Case

    enable_compilation_cache()
    task = get_task(cfg.task, cfg.curve_points)
    task = task.replace(ve_m_s=cfg.ve or task.ve_m_s)
    env = case_env(task, EvalConfig(n_steps=cfg.n_steps))
    nominal = env.make_params(task.plant(**({} if cfg.h_conv is None else {"h_conv": cfg.h_conv})))
    out = run_dir(cfg.out, f"{cfg.method}_{task.name}")
    case = Case(env, nominal)
    if cfg.method == "ilc":
        lrn, seeds = learners.ilc_learner(case, gain=cfg.ilc_gain), 1
    else:
        state = pretrain.load(Path(cfg.pretrained) / task.name, env)[0] if cfg.pretrained else None
        lrn, seeds = ddpg_print.context_ddpg(case, state), cfg.seeds
    name = f"{task.name} {cfg.method}"
    print(f"[{name}] {cfg.episodes} prints x {seeds} seed(s), ve {1e3 * env.ve:g} mm/s, h {float(nominal.pla.h_conv):g}"
          f" W/m2K, corrections <= {1e3 * env.correction_m:g} mm on {jax.devices()[0].platform}"
          + (", NOT pre-trained" if cfg.method == "ddpg_ctx" and not cfg.pretrained else ""), flush=True)
    t0 = time.time()
    plas = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32)[None], nominal.pla)
    res = rounds.run_rounds(env, nominal, plas, {"feedforward": learners.feedforward(case), cfg.method: lrn},
                            {"feedforward": 1, cfg.method: seeds}, cfg.episodes, jax.random.PRNGKey(cfg.seed), tag=name)
    wall = time.time() - t0
    ff = {k: float(v[0, 0, 0, 0]) for k, v in res["feedforward"].items()}
    m = res[cfg.method]
    dev = 1e3 * np.where(m["diverged"][:, 0, :, 0], np.nan, m["dev_mean_m"][:, 0, :, 0])  # (episodes, seeds)
    summary = {"config": dataclasses.asdict(cfg) | {"task": task.name}, "device": str(jax.devices()[0]), "wall_s": wall,
               "feedforward_noise_free": {"dev_mean_mm": 1e3 * ff["dev_mean_m"], "dev_max_mm": 1e3 * ff["dev_max_m"],
                                          "reward_mean": ff["reward_mean"], "final_reward": ff["reward_final"]},
               "prints": {(k[:-2] + "_mm" if "dev_" in k else k): (v[:, 0, :, 0] * (1e3 if "dev_" in k else 1)).tolist()
                          for k, v in m.items()}}  # (episodes, seeds)
    (out / "metrics.json").write_text(json.dumps(summary, indent=2))
    for k in range(cfg.episodes):
        print(f"[{name}] print {k + 1:2d}: settled distance from the curve {np.nanmedian(dev[k]):.2f} mm (median over "
              f"seeds), Eq. 12 mean {np.median(m['reward_mean'][k, 0, :, 0]):.4f}")
    print(f"[{name}] noise-free, settled shape: feedforward {1e3 * ff['dev_mean_m']:.2f} mm from the curve (Eq. 12 mean "
          f"{ff['reward_mean']:.4f}, final {ff['reward_final']:.4f}); {cfg.method} after {cfg.episodes} prints "
          f"{np.nanmedian(dev[-1]):.2f} mm ({np.nanmedian(dev[-1]) / (1e3 * ff['dev_mean_m']) - 1:+.1%}), Eq. 12 mean "
          f"{np.median(m['reward_mean'][-1, 0, :, 0]):.4f}, final {np.median(m['reward_final'][-1, 0, :, 0]):.4f}")
    print(f"[{name}] wall {wall:.0f} s including compile on {jax.devices()[0].platform}; wrote {out}", flush=True)
    return summary


def run(cfg: ExperimentConfig) -> dict:
    cfg.check()
    if cfg.method != "ddpg":
        return run_prints(cfg)
    enable_compilation_cache()
    task, env, params = build(cfg)
    out = run_dir(cfg.out, task.name)
    name = task.name
    ilc_summary = None
    if cfg.ilc_prints > 0:
        params, ilc_summary = ilc_feedforward(cfg, env, params)
    # hyper.updates_per_step (traced) runs up to the static maximum; 0 updates is a valid setting
    tcfg = train.TrainConfig(n_episodes=cfg.episodes, max_updates_per_step=max(1, int(cfg.hyper.updates_per_step)))
    progress = Progress(cfg.episodes, cfg.seeds, name)
    init_fn, episode_fn = train.make_train_parts(tcfg, env)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)

    sc = env.sim_config
    print(f"[{name}] {cfg.seeds} seeds x {cfg.episodes} episodes x {env.n_steps} moves, ve {1e3 * env.ve:g} mm/s, "
          f"h {float(params.pla.h_conv):g} W/m2K, N={sc.n_segments} segments, {sc.substeps} substeps/move on "
          f"{jax.devices()[0].platform}; compiling...", flush=True)
    t0 = time.time()
    # one program per part, episodes in a host loop: progress lines without a host callback in the
    # programs, so the persistent compilation cache serves them on the next run
    init_p = jax.jit(jax.vmap(lambda k: init_fn(k, cfg.hyper, params))).lower(keys).compile()
    ts_shape = init_p.out_info  # the train state's shapes, without tracing init again
    # hyper is an argument (rejax-style leaves), so the noise-free prints below run in this same
    # program with sigma = 0 and no updates: one compiled print for training and evaluation
    episode_p = jax.jit(jax.vmap(lambda ts, hyper: episode_fn(ts, hyper, params), in_axes=(0, None)),
                        donate_argnums=0).lower(ts_shape, cfg.hyper).compile()
    t_compile = time.time() - t0
    print(f"[{name}] compiled in {t_compile:.0f} s; training", flush=True)
    progress.start()
    ts, per_episode = init_p(keys), []
    # the training runs on one core: the feedforward print (independent of it), the GIFs' replay
    # program and the first episode's GIF run beside it, in a thread
    pool = concurrent.futures.ThreadPoolExecutor(1)
    # (a copy made here, before the first episode donates ts)
    ff_eval = pool.submit(noise_free_feedforward, env, episode_p, jax.tree_util.tree_map(jnp.copy, ts), cfg.hyper)
    replay, gifs = None, []
    if cfg.video:
        from fp_jax.report import video

        replay = pool.submit(video.replay_program, env, params)
    for e in range(cfg.episodes):
        ts, m = episode_p(ts, cfg.hyper)
        per_episode.append(m)
        if e == 0 and cfg.video:
            gifs.append(pool.submit(episode_gif, out, env, params, m["actions"][0], 1, replay))
        progress(np.full(cfg.seeds, e + 1), *(m[f] for f in FIELDS))
    metrics = jax.tree_util.tree_map(lambda *x: jnp.stack(x, 1), *per_episode)  # (seeds, episodes, ...)
    g_corr, g_dev, g_div = noise_free_episodes(env, episode_p, jax.tree_util.tree_map(jnp.copy, ts), cfg.hyper)
    ff_corr, ff_dev, ff_div = ff_eval.result()
    policies = ts.ddpg
    metrics, g_corr, g_dev, g_div, ff_corr, ff_dev, ff_div = jax.device_get(
        (metrics, g_corr, g_dev, g_div, ff_corr, ff_dev, ff_div))
    wall = time.time() - t0
    rewards = np.asarray(metrics["corr_mean"])  # (seeds, episodes): the paper's average episode reward
    finals = np.asarray(metrics["corr_final"])
    gain = float(np.median(rewards[:, -1] / rewards[:, 0]) - 1.0)
    g_mean, g_final = np.asarray(g_corr[0]), np.asarray(g_corr[1])
    g_dev_mm = 1e3 * np.asarray(g_dev[0])
    ff_mean, ff_final, ff_dev_mm = float(ff_corr[0]), float(ff_corr[1]), 1e3 * float(ff_dev[0])
    info = metrics["final_info"]
    summary = {
        "config": dataclasses.asdict(cfg) | {"task": name},
        "machine": {"device": str(jax.devices()[0]), "compile_s": t_compile, "wall_s_including_compile": wall},
        "episode_reward_mean": rewards.tolist(),
        "episode_final_reward": finals.tolist(),
        "median_training_gain_last_vs_first": gain,
        "feedforward_noise_free": {"reward_mean": ff_mean, "final_reward": ff_final, "dev_mean_mm": ff_dev_mm,
                                   "dev_max_mm": 1e3 * float(ff_dev[1]), "diverged": bool(ff_div)},
        "learned_policy_noise_free": {"reward_mean": g_mean.tolist(), "final_reward": g_final.tolist(),
                                      "dev_mean_mm": g_dev_mm.tolist(), "dev_max_mm": (1e3 * np.asarray(g_dev[1])).tolist(),
                                      "diverged": np.asarray(g_div).tolist()},
        "median_dev_change_learned_vs_feedforward": float(np.median(g_dev_mm) / ff_dev_mm - 1.0),
        "median_reward_gain_learned_vs_feedforward": float(np.median(g_mean) / ff_mean - 1.0),
        "ilc": ilc_summary,
        "diverged_fraction": float(np.mean(np.asarray(metrics["diverged"]))),
        "clipped_fraction": float(np.mean(np.asarray(info["clipped"]))),
        "overflow_max": int(np.max(info["overflow"])),
        "dt_exceeded_any": bool(np.any(info["dt_exceeded"])),
        "max_gap_m": float(np.max(info["max_gap"])),
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=2))
    if cfg.video and cfg.episodes > 1:  # the last episode's GIF, beside the figures
        gifs.append(pool.submit(episode_gif, out, env, params, metrics["actions"][0, -1], cfg.episodes, replay))
    write_figures(out, cfg, env, params, metrics, rewards)
    for g in gifs:
        g.result()  # (raises what a GIF job raised)
    pool.shutdown()
    from fp_jax.hardware import loop

    shutil.rmtree(out / "policy", ignore_errors=True)
    loop.save_policy((out / "policy").resolve(), jax.tree_util.tree_map(lambda x: x[0], policies), {"experiment": name})
    print(f"[{name}] training curve, episode {cfg.episodes} vs 1: {1 + gain:.3f}x average episode reward (median over "
          f"seeds; training episodes, with exploration noise)")
    print(f"[{name}] noise-free, settled shape: {'ILC-learnt ' if ilc_summary else ''}feedforward {ff_dev_mm:.2f} mm "
          f"from the curve (Eq. 12 mean {ff_mean:.4f}, final {ff_final:.4f}); learned policy {np.median(g_dev_mm):.2f} mm "
          f"(median over seeds; {summary['median_dev_change_learned_vs_feedforward']:+.1%}), Eq. 12 mean "
          f"{np.median(g_mean):.4f} ({summary['median_reward_gain_learned_vs_feedforward']:+.1%}), final "
          f"{np.median(g_final):.4f}; diverged training prints {summary['diverged_fraction']:.0%}")
    print(f"[{name}] wall {time.time() - t0:.0f} s including {t_compile:.0f} s compile, {wall - t_compile:.0f} s training "
          f"and the noise-free prints, then the figures and GIFs, on {jax.devices()[0].platform}; wrote {out}", flush=True)
    return summary


def episode_gif(out: Path, env, params, actions, episode: int, replay=None):
    """print_episode_<episode>.gif of seed 0's `actions` (n_steps, 3); `replay`: a
    `video.replay_program` of (env, params) or a future of one, else compiled here."""
    from fp_jax.report import video

    if isinstance(replay, concurrent.futures.Future):
        replay = replay.result()
    return video.write_gif(out / f"print_episode_{episode}.gif", env, params, np.asarray(actions),
                           label=f"{env.curve.name} ep {episode}", replay=replay)


def write_figures(out: Path, cfg: ExperimentConfig, env, params, metrics, rewards):
    """reward_curve.png and episodes.png (seed 0, episodes 1, 2, 5, 10); the GIFs are
    `episode_gif`'s."""
    from fp_jax.report import figures

    figures.reward_curve(out / "reward_curve.png", rewards, f"{env.curve.name}: training episodes")
    info = metrics["final_info"]
    rows = []
    for e in sorted({e for e in (1, 2, 5, 10, cfg.episodes) if e <= cfg.episodes}):
        act = np.asarray(info["action"][0, e - 1])
        rows.append({"label": f"episode {e}", "nodes": np.asarray(info["nodes"][0, e - 1]),
                     "radius": np.asarray(info["radius"][0, e - 1]), "mask": np.asarray(info["mask"][0, e - 1]),
                     "tip": act[:2], "actions": np.asarray(metrics["applied_actions"][0, e - 1])})
    figures.episode_rows(out / "episodes.png", env, params, rows)


def main(task: str, description: str | None = None, argv=None):
    return run(parse(ExperimentConfig(task=task), argv, description or __doc__.splitlines()[0]))
