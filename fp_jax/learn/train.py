"""A generic, end-to-end jitted DDPG-with-state-reference training loop (PureJaxRL make_train style).

The env is a static, hashable object with pure methods:
    env.obs_dim, env.act_dim, env.episode_length        static ints
    env.reset(key, params) -> State                     State carries params
    env.step(state, action) -> State                    full action (act_dim,), clipped inside
    env.feedforward(state) -> (act_dim,)                a_r,t for the state's current step
    env.action_scale -> (act_dim,)                      full = a_r,t + action_scale * normalised
    State fields used here: obs (obs_dim,), reward (), done (), t (), info (dict of arrays with
    at least corr (), action (act_dim,), clipped (act_dim,), diverged (); see fp_jax.task.rollout)
An episode runs exactly env.episode_length steps (the env's `done` only stops bootstrapping).

Structure: `train_step` = act (Eq. 9) + env.step + buffer insert + k DDPG updates; an episode is
a `lax.scan` of train_steps after env.reset and an OU reset; a training is a `lax.scan` over
episodes. `train(key, hyper, env_params)` is jittable and vmappable over all three arguments.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from fp_jax.learn import ddpg, noise, replay
from fp_jax.learn.ddpg import DDPGState, Hyper, NetConfig, policy_action, update  # noqa: F401 (re-export)
from fp_jax.learn.progress import Progress, emit
from fp_jax.learn.replay import ReplayBuffer, Transition
from fp_jax.task.rollout import rollout


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static settings (shapes and loop lengths).

    max_updates_per_step: static upper bound on DDPG updates per env step; the traced
      `Hyper.updates_per_step` (clipped to it) masks the rest, so it can be swept.
    warmup: no updates until the buffer holds max(warmup, batch_size) transitions.
      batch 16 / warmup 16: learning starts during episode 2 of ~10 steps (32 waited to ep. 4).
    eval_greedy: after each training episode, also run one noise-free episode with no learning
      and report its rewards (`eval_*` metrics); costs one extra env rollout per episode.
    record_final_info: keep env_state.info at the last step of every episode (for figures).
    """

    n_episodes: int = 10
    max_updates_per_step: int = 16
    batch_size: int = 16
    buffer_capacity: int = 1024
    warmup: int = 16
    net: NetConfig = NetConfig()
    eval_greedy: bool = False
    record_final_info: bool = True

    def __post_init__(self):
        for name in ("n_episodes", "max_updates_per_step", "batch_size", "buffer_capacity"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TrainConfig.{name} must be a positive int, got {v!r}")
        if not (isinstance(self.warmup, int) and self.warmup >= 0):
            raise ValueError(f"TrainConfig.warmup must be a non-negative int, got {self.warmup!r}")


@struct.dataclass
class TrainState:
    """Everything a training carries between steps (Brax-style)."""

    ddpg: DDPGState
    buffer: ReplayBuffer
    noise: noise.OUState
    env_state: object
    key: jax.Array
    episode: jax.Array  # episodes completed, int32


def make_learn(config: TrainConfig):
    """Returns `learn(ddpg_state, buffer, key, hyper) -> (ddpg_state, metrics)`: up to
    config.max_updates_per_step updates (hyper.updates_per_step of them) on batches sampled
    from `buffer`, none while the buffer holds fewer than max(warmup, batch) transitions.
    The hardware loop can call this between physical prints. Metrics are means over the
    updates done (0 when none) plus `n_updates`."""
    min_size = max(config.warmup, config.batch_size)

    def learn(ddpg_state: DDPGState, buffer: ReplayBuffer, key: jax.Array, hyper: Hyper):
        ready = buffer.size >= min_size
        k_max = jnp.minimum(jnp.asarray(hyper.updates_per_step, jnp.int32), config.max_updates_per_step)

        def body(carry, xs):
            state, acc = carry
            i, k = xs
            batch = replay.sample(buffer, k, config.batch_size)
            do = ready & (i < k_max)
            new_state, m = jax.lax.cond(
                do,
                lambda s: update(s, batch, hyper),
                lambda s: (s, {k: jnp.float32(0) for k in ("critic_loss", "actor_loss", "q_mean", "skipped")}),
                state,
            )
            m = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), m)
            good = do & (m.pop("skipped") < 0.5)  # a skipped (non-finite) update adds nothing
            acc = jax.tree_util.tree_map(lambda a, v: a + jnp.where(good, v, 0.0), acc, m | {"n_good": 1.0})
            return (new_state, acc), None

        zero = {k: jnp.float32(0) for k in ("critic_loss", "actor_loss", "q_mean", "n_good")}
        xs = (jnp.arange(config.max_updates_per_step), jax.random.split(key, config.max_updates_per_step))
        (ddpg_state, acc), _ = jax.lax.scan(body, (ddpg_state, zero), xs)
        n = jnp.where(ready, k_max, 0)
        n_good = acc.pop("n_good")
        metrics = jax.tree_util.tree_map(lambda a: a / jnp.maximum(n_good, 1.0), acc)
        metrics["n_updates"] = n
        metrics["n_skipped"] = n - n_good.astype(n.dtype)
        return ddpg_state, metrics

    return learn


def explore(ddpg_state: DDPGState, ou: noise.OUState, key: jax.Array, obs: jax.Array,
            feedforward: jax.Array, hyper: Hyper):
    """Behaviour policy of Eq. 9: a = a_r,t + scale * clip(mu(s_bar) + N_t, -1, 1).

    Returns (action in action units (m, m, m/s), normalised correction c, new OU state). The
    stored/critic action is c, the correction actually commanded, kept in the actor's range
    [-1, 1] (the env or the rig's safety layer may still clip the full action to its limits).
    Shared by `train_step` and the hardware loop, so both explore identically."""
    ou = noise.step(ou, key, hyper.theta, hyper.sigma, hyper.noise_dt)
    c = jnp.clip(ddpg.act_normalised(ddpg_state, obs) + ou.x, -1.0, 1.0)
    return feedforward + ddpg_state.action_scale * c, c, ou


def episode_hyper(hyper: Hyper, episode) -> Hyper:
    """Hyperparameters in force during (0-based) `episode`: the OU sigma decays as
    sigma * sigma_decay**episode (exploration shrinks as the policy improves)."""
    return hyper.replace(sigma=hyper.sigma * jnp.power(hyper.sigma_decay, jnp.asarray(episode, jnp.float32)))


def make_train_step(config: TrainConfig, env, hyper: Hyper):
    """Returns `train_step(train_state, key) -> (train_state, metrics)` for one env step."""
    learn = make_learn(config)

    def train_step(ts: TrainState, key: jax.Array):
        k_noise, k_learn = jax.random.split(key)
        s = ts.env_state
        ff = env.feedforward(s)
        action, c, ou = explore(ts.ddpg, ts.noise, k_noise, s.obs, ff, episode_hyper(hyper, ts.episode))
        s_next = env.step(s, action)
        tr = Transition(
            obs=s.obs,
            action=c,
            reward=jnp.asarray(s_next.reward, jnp.float32),
            next_obs=s_next.obs,
            done=jnp.asarray(s_next.done, jnp.float32),
        )
        buffer, stored = replay.add_finite(ts.buffer, tr)  # a non-finite transition is dropped
        d, m = learn(ts.ddpg, buffer, k_learn, hyper)
        ts = ts.replace(ddpg=d, buffer=buffer, noise=ou, env_state=s_next)
        corr = jnp.asarray(s_next.info["corr"], jnp.float32)
        diverged = jnp.asarray(s_next.info["diverged"], bool)
        metrics = dict(m, reward=tr.reward, corr=corr, diverged=diverged, action=action, feedforward=ff, correction=c,
                       applied=s_next.info["action"], dropped=~stored)
        return ts, metrics

    return train_step


def greedy_policy(env, ddpg_state: DDPGState):
    """The noise-free learned policy a = a_r,t + scale * mu(s_bar) as a function of the env
    state, for `fp_jax.task.rollout.rollout`. With a freshly initialised actor (mu ~ 0) it
    prints the feedforward moves."""
    return lambda s: policy_action(ddpg_state, s.obs, env.feedforward(s))


def make_train_parts(config: TrainConfig, env, progress: Progress | None = None):
    """The two halves of `make_train`'s training: `init(key, hyper, env_params) -> TrainState`
    and `episode(ts, hyper, env_params) -> (ts, metrics of one episode)` (both jittable and
    vmappable; `progress` as for `make_train`). A host loop of jitted episodes can report
    progress between calls instead, with no host callback in the program, so that the
    persistent compilation cache keeps it (JAX does not cache programs with host callbacks)."""
    L = env.episode_length
    if not (isinstance(L, int) and L >= 1):
        raise ValueError(f"env.episode_length must be a positive int, got {L!r}")

    def init(key: jax.Array, hyper: Hyper, env_params) -> TrainState:
        k_init, k_env, k_run = jax.random.split(key, 3)
        env_state = env.reset(k_env, env_params)
        # Shapes are static: check the env against its declared dims once, at trace time.
        if jnp.shape(env_state.obs) != (env.obs_dim,):
            raise ValueError(f"env.reset(...).obs has shape {jnp.shape(env_state.obs)}, env.obs_dim={env.obs_dim}")
        if jnp.shape(env.feedforward(env_state)) != (env.act_dim,):
            raise ValueError(
                f"env.feedforward(state) has shape {jnp.shape(env.feedforward(env_state))}, env.act_dim={env.act_dim}"
            )
        d = ddpg.init(k_init, env.obs_dim, env.act_dim, hyper, config.net, env.action_scale)
        example = Transition.zeros(env.obs_dim, env.act_dim)
        return TrainState(
            ddpg=d,
            buffer=replay.init(config.buffer_capacity, example),
            noise=noise.init((env.act_dim,)),
            env_state=env_state,
            key=k_run,
            episode=jnp.int32(0),
        )

    def episode(ts: TrainState, hyper: Hyper, env_params):
        train_step = make_train_step(config, env, hyper)
        key, k_reset, k_steps, k_eval = jax.random.split(ts.key, 4)
        ts = ts.replace(
            env_state=env.reset(k_reset, env_params),
            noise=noise.init((env.act_dim,)),
            key=key,
        )
        ts, m = jax.lax.scan(train_step, ts, jax.random.split(k_steps, L))
        n_upd = jnp.sum(m["n_updates"])
        w = m["n_updates"].astype(jnp.float32)

        def per_update_mean(v):
            return jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1.0)

        out = {
            "reward_mean": jnp.mean(m["reward"]),
            "reward_sum": jnp.sum(m["reward"]),
            "rewards": m["reward"],
            "corr_mean": jnp.mean(m["corr"]),
            "corr_final": m["corr"][-1],
            "actions": m["action"],
            "applied_actions": m["applied"],
            "feedforward": m["feedforward"],
            "corrections": m["correction"],
            "critic_loss": per_update_mean(m["critic_loss"]),
            "actor_loss": per_update_mean(m["actor_loss"]),
            "q_mean": per_update_mean(m["q_mean"]),
            "n_updates": n_upd,
            "n_skipped": jnp.sum(m["n_skipped"]),  # non-finite updates skipped
            "n_dropped": jnp.sum(m["dropped"]),  # non-finite transitions kept out of the buffer
            "diverged": jnp.any(m["diverged"]),
        }
        if config.record_final_info:
            out["final_info"] = ts.env_state.info
        ts = ts.replace(episode=ts.episode + 1 + emit(progress, ts.episode + 1, out))
        if config.eval_greedy:
            _, tr = rollout(env, env_params, greedy_policy(env, ts.ddpg), k_eval)
            out.update(eval_reward_mean=jnp.mean(tr.reward), eval_rewards=tr.reward, eval_actions=tr.action)
        return ts, out

    return init, episode


def make_train(config: TrainConfig, env, progress: Progress | None = None):
    """Returns `train(key, hyper, env_params) -> (TrainState, metrics)`, jittable end to end and
    vmappable over key, hyper and env_params.

    Metrics (leading axis n_episodes): reward_mean, reward_sum, rewards (L,) (the training
    reward), corr_mean / corr_final (the env's unweighted Eq. 12 `info["corr"]`, averaged over
    the episode / at its last step), actions (commanded, Eq. 9), applied_actions (after the
    env's clip) and feedforward (L, act_dim) in action units, corrections (L, act_dim) normalised, critic_loss,
    actor_loss, q_mean (means over the episode's updates), n_updates; with eval_greedy also
    eval_reward_mean, eval_rewards, eval_actions; with record_final_info also final_info.
    `progress` (a `fp_jax.learn.progress.Progress`) gets one report per episode while it runs.
    """
    init, episode = make_train_parts(config, env, progress)

    def train(key: jax.Array, hyper: Hyper, env_params):
        return jax.lax.scan(lambda ts, _: episode(ts, hyper, env_params), init(key, hyper, env_params), None,
                            length=config.n_episodes)

    return train
