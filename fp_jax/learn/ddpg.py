"""DDPG with state references (Sec. III, Algorithm 1): actor, critic, losses, one update.

The behaviour policy is a_t = a_r,t + scale * (mu(s_bar_t) + N_t) (Eq. 9) with a_r,t the
feedforward action and `scale` the env's correction range (metres, m/s). The actor outputs a
normalised correction c = mu(s_bar) in [-1, 1]^act_dim (tanh).

Critic parameterisation: Q(s_bar, c) takes the normalised correction c (actor output + noise),
not the full action a. Because a_r,t is a function of the reference part s_r,t of s_bar, the map
c -> a = a_r,t(s_bar) + scale * c is a fixed bijection for each s_bar, so Q_full(s_bar, a) and
Q(s_bar, c) carry the same information and the policy gradient of Algorithm 1,
grad_a Q_full(s_bar, a)|_{a = a_r + mu} * grad mu, equals grad_c Q(s_bar, c)|_{c = mu} * grad mu
up to the constant factor 1/scale per action dimension. The critic then never has to learn the
large, state-dependent feedforward part of the action.

Hyperparameters that a sweep may vary are float leaves of `Hyper` (vmappable); learning rates
enter by scaling Adam's direction, so they may be traced.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from fp_jax.learn.replay import Transition


@struct.dataclass
class Hyper:
    """Sweepable hyperparameters (all pytree leaves; `jax.vmap` over a grid of them works;
    `check_hyper` validates concrete values).

    The DDPG paper (Lillicrap et al. 2016) uses actor lr 1e-4, critic lr 1e-3, gamma 0.99,
    tau 0.001, OU theta 0.15 sigma 0.2, one update per env step and ~1e6 steps. Here the budget
    is ~10 episodes of ~10 steps, so the defaults squeeze more learning out of each (expensive,
    physical) step: 16 updates per step; tau 0.01, so targets follow the critic within ~100
    updates instead of averaging over the untrained critic of the whole run; critic lr 3e-3 to
    fit within a few hundred updates; gamma 0.9 (a horizon of about one episode); sigma in units
    of the correction range. Beyond the paper: `actor_l2` pulls mu towards the feedforward
    (mu = 0), `sigma_decay` shrinks the exploration per episode, `twin` switches on TD3's
    clipped double Q (0 = plain DDPG). Measured effects are in benchmarks/README.md.
    """

    actor_lr: float = 3e-4
    critic_lr: float = 3e-3
    tau: float = 0.01
    gamma: float = 0.9
    sigma: float = 0.2
    theta: float = 0.15
    noise_dt: float = 1.0
    updates_per_step: int = 16  # used up to TrainConfig.max_updates_per_step (static)
    # Beyond the paper (actor_l2 = 0, twin = 0, sigma_decay = 1 is plain DDPG):
    actor_l2: float = 1.0  # actor loss += actor_l2 * mean |mu(s)|^2: keeps mu near the feedforward
    twin: float = 0.0  # 1 = TD3's clipped double Q: targets use min(Q1', Q2'), both critics fit
    sigma_decay: float = 0.7  # OU sigma of episode e (0-based) is sigma * sigma_decay**e


_HYPER_RANGES = {
    # field: (low, high, low inclusive, high inclusive)
    "actor_lr": (0.0, 1.0, False, True),
    "critic_lr": (0.0, 1.0, False, True),
    "tau": (0.0, 1.0, False, True),
    "gamma": (0.0, 1.0, True, False),
    "sigma": (0.0, 10.0, True, True),
    "theta": (0.0, 10.0, True, True),
    "noise_dt": (0.0, 100.0, False, True),
    "updates_per_step": (0, 4096, True, True),
    "actor_l2": (0.0, 1e6, True, True),
    "twin": (0.0, 1.0, True, True),
    "sigma_decay": (0.0, 1.0, False, True),
}


def check_hyper(hyper: Hyper, prefix: str = "Hyper.") -> Hyper:
    """Host-side check of concrete `Hyper` values (scalars or arrays of a grid): ValueError
    naming the field (as `prefix` + name; a "--..." prefix names the CLI flag) and its allowed
    range for a non-finite or out-of-range value (gamma must be < 1 for the TD target to be
    bounded, learning rates > 0, sigma >= 0, ...)."""
    for name, (lo, hi, lo_in, hi_in) in _HYPER_RANGES.items():
        v = np.asarray(getattr(hyper, name), np.float64)
        ok = np.isfinite(v) & ((v >= lo) if lo_in else (v > lo)) & ((v <= hi) if hi_in else (v < hi))
        if not np.all(ok):
            bad = float(v[~ok].reshape(-1)[0])
            rng = f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"
            flag = name.replace("_", "-") if prefix.startswith("--") and prefix.endswith(".") else name
            raise ValueError(f"{prefix}{flag} = {bad:g} is outside {rng}")
    return hyper


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """Network shapes (static). The DDPG paper uses 400-300 units; a few hundred transitions
    only support a small net, so 64-64. final_init: half-width of the U[-w, w] init of the last
    layers (DDPG paper: 3e-3), which makes mu(s) ~ 0 at the start (episode 1 ~ feedforward)."""

    actor_hidden: tuple[int, ...] = (64, 64)
    critic_hidden: tuple[int, ...] = (64, 64)
    final_init: float = 3e-3
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8


def _uniform(scale: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -scale, scale)

    return init


_LECUN_TRUNC = 0.87962566103423978  # std of a standard normal truncated to [-2, 2] (flax's variance_scaling)


def _draw_params(key, trees: list, final_init: float) -> list:
    """Initial parameters of MLPs of `nn.Dense` layers with the modules' own initialisers
    (hidden kernels lecun-normal: truncated normal on [-2, 2] scaled to std 1 / sqrt(fan_in);
    hidden biases 0; the last layer's kernel and bias U[-final_init, final_init]), for the
    parameter trees `trees` (`jax.eval_shape` of each module's init), drawn in one truncated
    normal and one uniform call for all of them: every separate jax.random call adds its own
    threefry kernel to the program, and one per layer made the init program the slowest part
    of a small program's compile."""
    layers = [[(n, t["params"][n]) for n in sorted(t["params"], key=lambda n: int(n.rsplit("_", 1)[1]))]
              for t in trees]
    hidden = [p["kernel"].shape for ls in layers for _, p in ls[:-1]]
    last = [p[f].shape for ls in layers for f in ("kernel", "bias") for p in (ls[-1][1],)]

    def pieces(flat, shapes):  # consecutive slices of `flat`, one per shape
        cuts = np.cumsum([math.prod(sh) for sh in shapes])[:-1]
        return iter([x.reshape(sh) for x, sh in zip(jnp.split(flat, cuts), shapes)])

    k_n, k_u = jax.random.split(key)
    normal = pieces(jax.random.truncated_normal(k_n, -2.0, 2.0, (sum(map(math.prod, hidden)),)), hidden)
    uniform = pieces(jax.random.uniform(k_u, (sum(map(math.prod, last)),), jnp.float32, -final_init, final_init), last)
    out = []
    for ls in layers:
        params = {n: {"kernel": next(normal) / (math.sqrt(p["kernel"].shape[0]) * _LECUN_TRUNC),
                      "bias": jnp.zeros(p["bias"].shape, jnp.float32)} for n, p in ls[:-1]}
        params[ls[-1][0]] = {"kernel": next(uniform), "bias": next(uniform)}
        out.append({"params": params})
    return out


class Actor(nn.Module):
    """mu(s_bar) -> normalised correction in [-1, 1]^act_dim."""

    act_dim: int
    hidden: Sequence[int]
    final_init: float

    @nn.compact
    def __call__(self, obs):
        h = obs
        for width in self.hidden:
            h = nn.relu(nn.Dense(width)(h))
        out = nn.Dense(
            self.act_dim, kernel_init=_uniform(self.final_init), bias_init=_uniform(self.final_init)
        )(h)
        return jnp.tanh(out)


class Critic(nn.Module):
    """Q(s_bar, c) -> scalar, c the normalised correction."""

    hidden: Sequence[int]
    final_init: float

    @nn.compact
    def __call__(self, obs, action):
        h = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            h = nn.relu(nn.Dense(width)(h))
        q = nn.Dense(1, kernel_init=_uniform(self.final_init), bias_init=_uniform(self.final_init))(h)
        return q[..., 0]


@struct.dataclass
class DDPGState:
    """Parameters, target parameters and Adam states. `action_scale` (act_dim,) maps the
    normalised correction to action units (metres, m/s). Networks and Adam moments' settings are
    static fields."""

    actor_params: dict
    critic_params: dict
    target_actor_params: dict
    target_critic_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    critic2_params: dict  # the second critic of `Hyper.twin` (trained always, used when twin=1)
    target_critic2_params: dict
    critic2_opt: optax.OptState
    action_scale: jax.Array
    step: jax.Array
    actor: Actor = struct.field(pytree_node=False)
    critic: Critic = struct.field(pytree_node=False)
    net: NetConfig = struct.field(pytree_node=False)


def adam(net: NetConfig) -> optax.GradientTransformation:
    """Adam's direction only (the possibly traced learning rate is applied in `apply_adam`), on
    each network's parameters raveled into one vector (`optax.flatten`): the same elementwise
    update, in a few fused kernels instead of several per layer (the update program compiles in
    about half the time on a CPU)."""
    leafwise = optax.scale_by_adam(b1=net.adam_b1, b2=net.adam_b2, eps=net.adam_eps)
    flat = optax.flatten(leafwise)

    def pick(tree):  # a network without parameters has nothing to ravel
        return flat if jax.tree_util.tree_leaves(tree) else leafwise

    return optax.GradientTransformation(lambda params: pick(params).init(params),
                                        lambda g, state, params=None: pick(g).update(g, state, params))


def init(
    key: jax.Array,
    obs_dim: int,
    act_dim: int,
    hyper: Hyper | None = None,
    net: NetConfig = NetConfig(),
    action_scale=None,
) -> DDPGState:
    """Fresh actor/critic (targets = copies), Adam states. `hyper` is accepted for a uniform
    signature; nothing in the initial state depends on it."""
    del hyper
    if not (isinstance(obs_dim, int) and obs_dim >= 1 and isinstance(act_dim, int) and act_dim >= 1):
        raise ValueError(f"ddpg.init: obs_dim and act_dim must be positive ints, got {obs_dim}, {act_dim}")
    if action_scale is None:
        action_scale = jnp.ones((act_dim,), jnp.float32)
    action_scale = jnp.asarray(action_scale, jnp.float32)
    if action_scale.shape != (act_dim,):
        raise ValueError(f"ddpg.init: action_scale must have shape ({act_dim},), got {action_scale.shape}")
    actor = Actor(act_dim=act_dim, hidden=tuple(net.actor_hidden), final_init=net.final_init)
    critic = Critic(hidden=tuple(net.critic_hidden), final_init=net.final_init)
    obs = jnp.zeros((obs_dim,), jnp.float32)
    act = jnp.zeros((act_dim,), jnp.float32)
    shapes = [jax.eval_shape(actor.init, key, obs), jax.eval_shape(critic.init, key, obs, act)]
    actor_params, critic_params, critic2_params = _draw_params(key, shapes + shapes[1:], net.final_init)
    opt = adam(net)
    return DDPGState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        actor_opt=opt.init(actor_params),
        critic_opt=opt.init(critic_params),
        critic2_params=critic2_params,
        target_critic2_params=critic2_params,
        critic2_opt=opt.init(critic2_params),
        action_scale=action_scale,
        step=jnp.int32(0),
        actor=actor,
        critic=critic,
        net=net,
    )


def act_normalised(state: DDPGState, obs: jax.Array) -> jax.Array:
    """Deterministic normalised correction mu(s_bar) in [-1, 1]^act_dim."""
    return state.actor.apply(state.actor_params, obs)


def policy_action(state: DDPGState, obs: jax.Array, feedforward: jax.Array) -> jax.Array:
    """Deterministic full action a = a_r,t + scale * mu(s_bar) (Eq. 9 without noise), in action
    units (metres, m/s). This is what the hardware loop calls with camera observations."""
    return feedforward + state.action_scale * act_normalised(state, obs)


def td_target(state: DDPGState, batch: Transition, hyper: Hyper):
    """y = r + gamma (1 - done) Q'(s', mu'(s')) (Eq. 6/7) with target networks; with
    hyper.twin = 1 Q' is min(Q1', Q2') (TD3's clipped double Q against overestimation)."""
    next_c = state.actor.apply(state.target_actor_params, batch.next_obs)
    q1 = state.critic.apply(state.target_critic_params, batch.next_obs, next_c)
    q2 = state.critic.apply(state.target_critic2_params, batch.next_obs, next_c)
    q_next = jnp.where(hyper.twin > 0.5, jnp.minimum(q1, q2), q1)
    done = batch.done.astype(q_next.dtype)
    return jax.lax.stop_gradient(batch.reward + hyper.gamma * (1.0 - done) * q_next)


def critic_loss(critic_params, state: DDPGState, batch: Transition, hyper: Hyper, y=None):
    """Mean squared TD error of one critic against `td_target`; returns (loss, mean Q)."""
    y = td_target(state, batch, hyper) if y is None else y
    q = state.critic.apply(critic_params, batch.obs, batch.action)
    return jnp.mean((q - y) ** 2), jnp.mean(q)


def actor_loss(actor_params, state: DDPGState, obs: jax.Array, actor_l2=0.0):
    """-mean Q(s_bar, mu(s_bar)) (its gradient is minus the policy gradient of Algorithm 1)
    + actor_l2 * mean |mu|^2, a pull towards the feedforward action (mu = 0)."""
    c = state.actor.apply(actor_params, obs)
    q = state.critic.apply(state.critic_params, obs, c)
    return -jnp.mean(q) + actor_l2 * jnp.mean(jnp.sum(c * c, axis=-1))


def soft_update(target, online, tau):
    """theta' <- tau theta + (1 - tau) theta', leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def apply_adam(opt, grads, opt_state, params, lr):
    """params - lr * the Adam direction of grads; returns (params, opt_state)."""
    direction, opt_state = opt.update(grads, opt_state, params)
    params = jax.tree_util.tree_map(lambda p, d: p - lr * d, params, direction)
    return params, opt_state


def update(state: DDPGState, batch: Transition, hyper: Hyper):
    """One critic step, then one actor step against the updated critic, then the soft target
    update (Algorithm 1's inner loop body). Returns (state, metrics).

    An update whose losses or new parameters are not finite (a NaN / inf in the batch or a
    diverging step) is skipped: the state comes back unchanged and metrics["skipped"] is 1."""
    new, metrics = _update(state, batch, hyper)
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves((new, metrics))
                            if jnp.issubdtype(x.dtype, jnp.inexact)]))
    state = jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, state)
    return state, dict(metrics, skipped=(~ok).astype(jnp.float32))


def _update(state: DDPGState, batch: Transition, hyper: Hyper):
    opt = adam(state.net)
    y = td_target(state, batch, hyper)
    (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic_params, state, batch, hyper, y
    )
    critic_params, critic_opt = apply_adam(opt, c_grads, state.critic_opt, state.critic_params, hyper.critic_lr)
    _, c2_grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic2_params, state, batch, hyper, y)
    critic2_params, critic2_opt = apply_adam(opt, c2_grads, state.critic2_opt, state.critic2_params, hyper.critic_lr)
    state = state.replace(
        critic_params=critic_params, critic_opt=critic_opt, critic2_params=critic2_params, critic2_opt=critic2_opt
    )

    a_loss, a_grads = jax.value_and_grad(actor_loss)(state.actor_params, state, batch.obs, hyper.actor_l2)
    actor_params, actor_opt = apply_adam(opt, a_grads, state.actor_opt, state.actor_params, hyper.actor_lr)

    state = state.replace(
        actor_params=actor_params,
        actor_opt=actor_opt,
        target_actor_params=soft_update(state.target_actor_params, actor_params, hyper.tau),
        target_critic_params=soft_update(state.target_critic_params, critic_params, hyper.tau),
        target_critic2_params=soft_update(state.target_critic2_params, critic2_params, hyper.tau),
        step=state.step + 1,
    )
    metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": q_mean}
    return state, metrics
