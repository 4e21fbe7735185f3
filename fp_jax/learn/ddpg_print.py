"""DDPG with state references learning between prints, as a `fp_jax.learn.learners.Learner`: the
paper's learner (`paper_ddpg`) and the contextual one with the levers the measurements call for
(`context_ddpg`).

Both use the paper's actor-critic (`fp_jax.learn.ddpg`), Eq. 9's behaviour policy a = a_r,t +
scale (mu(s_bar_t) + N_t) and its replay; the transitions of a print (s_bar_t, c_t, r_t,
s_bar_{t+1}) are rebuilt from the camera-side `PrintRecord` (its states, applied actions and
Eq. 12 values) and learnt from after the print, `updates_per_print` updates (as many as
Algorithm 1's per-step updates of one episode; a physical print cannot pause for them either).

The contextual learner adds (`PrintDDPG` fields):
- context: the actor and critic also see, per move, the last print's correction and where its
  material settled relative to the target (the 2-D reading, `fp_jax.learn.ilc.traced_errors`),
  so a policy can tell plants apart and correct the next print (`context_of`);
- shape_reward: each move's reward is 1 - |e_t| / shape_scale_m (floored at -2; -2 for a failed
  print) with e_t that move's settled error from the 2-D reading: a reward that keeps falling
  beyond 3 mm where Eq. 12 saturates, and that credits each move for where its own material went
  (Eq. 12 stays the reported metric);
- residual: the policy is the ILC step of its context, c_prev - gain e_prev (the last print's
  correction moved against where its material settled, `ilc_step`), plus the actor's output mu,
  clipped: a residual policy (Silver et al. 2018, "Residual Policy Learning"; Johannink et al.
  2019), so at mu = 0 it prints what ILC would, and DDPG learns (in simulation, across training
  plants, `fp_jax.learn.pretrain`, then on the plant) what to add; the critic scores the total
  correction and actor_l2 pulls mu to 0;
- bc_weight: optionally, a pull of the policy towards the ILC step (without the residual form);
- a correction range wide enough for corrections that grow along the print (the env's).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from fp_jax.learn import ddpg, ilc, noise, replay
from fp_jax.learn.learners import CTX, Learner, PolicyParams, actor_obs, obs_dim, widen
from fp_jax.learn.methods import Case
from fp_jax.learn.replay import Transition
from fp_jax.task import rollout


@dataclasses.dataclass(frozen=True)
class PrintDDPG:
    """Settings of a DDPG learner that learns between prints (static; `hyper` as in ddpg.Hyper).

    correction_m: its correction range per axis (m), at most the env's; the speed range is the
    env's. updates_per_print: DDPG updates after each print (Algorithm 1: per-step updates x
    steps). residual: the policy is `ilc_step` (gain ilc_gain) + residual_scale mu. actor_warmup:
    the actor learns only once the buffer holds this many transitions (the critic first; an actor
    that follows a critic fitted on a few hundred transitions wrecks the prints: measured).
    bc_weight: a pull of the policy towards `ilc_step`."""

    hyper: ddpg.Hyper = ddpg.Hyper()
    net: ddpg.NetConfig = ddpg.NetConfig()
    context: bool = False
    shape_reward: bool = False
    correction_m: float = 0.003
    updates_per_print: int = 160
    batch_size: int = 16
    warmup: int = 16
    buffer_capacity: int = 256
    residual: bool = False
    residual_scale: float = 0.5
    actor_warmup: int = 0
    bc_weight: float = 0.0
    ilc_gain: float = 0.5
    shape_scale_m: float = 0.005
    reading: str = "trace"

    def __post_init__(self):
        if not (self.correction_m > 0 and self.shape_scale_m > 0 and self.bc_weight >= 0 and self.actor_warmup >= 0
                and 0 < self.residual_scale <= 2):
            raise ValueError(f"PrintDDPG needs correction_m > 0, shape_scale_m > 0, bc_weight >= 0, actor_warmup >= 0 "
                             f"and 0 < residual_scale <= 2: {self}")
        for name in ("updates_per_print", "batch_size", "buffer_capacity"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"PrintDDPG.{name} must be a positive int, got {getattr(self, name)!r}")
        if self.reading not in ilc.READINGS:
            raise ValueError(f"PrintDDPG.reading must be one of {ilc.READINGS}, got {self.reading!r}")


def learner_scale(env, cfg: PrintDDPG) -> jax.Array:
    """(3,) action units per normalised correction: cfg's range in x, z, the env's in speed."""
    if cfg.correction_m > env.correction_m + 1e-12:
        raise ValueError(f"PrintDDPG.correction_m {cfg.correction_m} exceeds the env's range {env.correction_m}")
    return jnp.array([cfg.correction_m, cfg.correction_m, env.action_scale[2]], jnp.float32)


def shape_rewards(errors, diverged, scale_m: float) -> jax.Array:
    """(n,) per-move settled-shape reward 1 - |e_t| / scale_m, floored at -2; -2 everywhere for a
    failed print or an image without a reading (NaN errors)."""
    r = jnp.maximum(1.0 - jnp.linalg.norm(errors, axis=-1) / scale_m, -2.0)
    return jnp.where(jnp.asarray(diverged) | ~jnp.isfinite(r), -2.0, r)


def context_of(env, nominal, rec, scale, errors) -> jax.Array:
    """(n, CTX) context for the next print: this print's applied corrections (normalised by
    `scale`), its settled errors (n, 2) m in units of the correction range, clipped to +-3, and a
    0 failure flag; for a failed print (diverged, torn, or no reading) zeros and the flag 1."""
    c = jnp.clip((rec.actions - nominal.feedforward) / scale, -1.0, 1.0)
    e = jnp.clip(errors / scale[:2], -3.0, 3.0)
    ctx = jnp.concatenate([c, e, jnp.zeros((env.n_steps, 1))], -1)
    ok = ~rec.diverged & jnp.all(jnp.isfinite(ctx))
    return jnp.where(ok, ctx, jnp.zeros_like(ctx).at[:, -1].set(1.0))


def transitions(env, nominal, state0, rec, pp: PolicyParams, rewards) -> Transition:
    """The print's L transitions (leading axis L) in the actor's observation space: obs_t from
    the state before move t (`state0` (H,), the empty bed's, before move 1), the normalised
    correction actually applied, `rewards` (L,), done on the last."""
    L = env.n_steps
    states = jnp.concatenate([state0[None], rec.states], 0)  # (L+1, H)
    ts = jnp.arange(L + 1)
    env_obs = jax.vmap(lambda s, t: rollout.observation(nominal, s, t))(states, ts)
    obs = jax.vmap(lambda o, t: actor_obs(env, o, pp.context, pp.use_context, t))(env_obs, ts)
    obs = jnp.where(jnp.isfinite(obs), obs, 0.0)
    c = jnp.clip((rec.actions - nominal.feedforward) / pp.scale, -1.0, 1.0)
    c = jnp.where(jnp.isfinite(c), c, 0.0)
    done = (jnp.arange(L) == L - 1).astype(jnp.float32)
    return Transition(obs=obs[:-1], action=c, reward=jnp.asarray(rewards, jnp.float32), next_obs=obs[1:], done=done)


def add_many(buffer: replay.ReplayBuffer, items: Transition) -> replay.ReplayBuffer:
    """Write a batch of transitions (leading axis m <= capacity) at the ring index."""
    m = jax.tree_util.tree_leaves(items)[0].shape[0]
    idx = (buffer.insert_index + jnp.arange(m)) % buffer.capacity
    data = jax.tree_util.tree_map(lambda d, x: d.at[idx].set(jnp.asarray(x, d.dtype)), buffer.data, items)
    return replay.ReplayBuffer(data=data, insert_index=(buffer.insert_index + m) % buffer.capacity,
                               count=buffer.count + m)


def ilc_step_of_context(ctx, gain) -> jax.Array:
    """The ILC step of context rows (..., CTX): the last correction with its x, z moved against the
    settled error, speed kept, clip(c - gain e, -1, 1); zeros (feedforward) after a failed print."""
    xz = ctx[..., :2] - gain * ctx[..., 3:5]
    return jnp.clip(jnp.concatenate([xz, ctx[..., 2:3]], -1), -1.0, 1.0)


def ilc_step(env, obs, gain) -> jax.Array:
    """`ilc_step_of_context` of the current move's context in an actor observation (..., obs_dim)."""
    base = env.obs_dim + env.n_steps * CTX
    return ilc_step_of_context(obs[..., base:base + CTX], gain)


def actor_weight(cfg: "PrintDDPG") -> float:
    """The weight of mu in the printed correction (`PolicyParams.use_actor`)."""
    return cfg.residual_scale if cfg.residual else 1.0


def policy_c(env, state: ddpg.DDPGState, actor_params, obs, cfg: "PrintDDPG") -> jax.Array:
    """The learner's normalised correction of an observation: mu(obs), or with cfg.residual
    clip(ilc_step(obs) + residual_scale mu(obs), -1, 1)."""
    mu = state.actor.apply(actor_params, obs)
    return jnp.clip(ilc_step(env, obs, cfg.ilc_gain) + cfg.residual_scale * mu, -1.0, 1.0) if cfg.residual else mu


def update_step(env, state: ddpg.DDPGState, batch: Transition, cfg: PrintDDPG, train_actor=True):
    """One DDPG update (as `fp_jax.learn.ddpg.update`: the critics on the TD target of the target
    policy, then the actor against the updated critic, then the targets) of the learner's policy
    (`policy_c`), whose actor loss adds actor_l2 |mu|^2 and bc_weight |policy - ilc_step|^2.
    With twin = 1 the target takes the lower of the two target critics. A non-finite update is
    skipped (the state comes back unchanged); with train_actor False only the critics learn."""
    hyper, opt = cfg.hyper, ddpg.adam(state.net)
    next_c = policy_c(env, state, state.target_actor_params, batch.next_obs, cfg)
    q1 = state.critic.apply(state.target_critic_params, batch.next_obs, next_c)
    q2 = state.critic.apply(state.target_critic2_params, batch.next_obs, next_c)
    q_next = jnp.where(hyper.twin > 0.5, jnp.minimum(q1, q2), q1)
    y = jax.lax.stop_gradient(batch.reward + hyper.gamma * (1.0 - batch.done) * q_next)
    (_, q_mean), g1 = jax.value_and_grad(ddpg.critic_loss, has_aux=True)(state.critic_params, state, batch, hyper, y)
    critic, c_opt = ddpg.apply_adam(opt, g1, state.critic_opt, state.critic_params, hyper.critic_lr)
    _, g2 = jax.value_and_grad(ddpg.critic_loss, has_aux=True)(state.critic2_params, state, batch, hyper, y)
    critic2, c2_opt = ddpg.apply_adam(opt, g2, state.critic2_opt, state.critic2_params, hyper.critic_lr)
    s1 = state.replace(critic_params=critic, critic_opt=c_opt, critic2_params=critic2, critic2_opt=c2_opt)
    base = jax.lax.stop_gradient(ilc_step(env, batch.obs, cfg.ilc_gain))

    def actor_loss(p):
        mu = s1.actor.apply(p, batch.obs)
        c = policy_c(env, s1, p, batch.obs, cfg)
        q = s1.critic.apply(s1.critic_params, batch.obs, c)
        return (-jnp.mean(q) + hyper.actor_l2 * jnp.mean(jnp.sum(mu * mu, -1))
                + cfg.bc_weight * jnp.mean(jnp.sum((c - base) ** 2, -1)))

    a_loss, ga = jax.value_and_grad(actor_loss)(s1.actor_params)
    actor, a_opt = ddpg.apply_adam(opt, ga, s1.actor_opt, s1.actor_params, hyper.actor_lr)
    actor, a_opt = jax.tree_util.tree_map(lambda a, b: jnp.where(train_actor, a, b), (actor, a_opt),
                                          (s1.actor_params, s1.actor_opt))
    new = s1.replace(actor_params=actor, actor_opt=a_opt,
                     target_actor_params=ddpg.soft_update(s1.target_actor_params, actor, hyper.tau),
                     target_critic_params=ddpg.soft_update(s1.target_critic_params, critic, hyper.tau),
                     target_critic2_params=ddpg.soft_update(s1.target_critic2_params, critic2, hyper.tau),
                     step=s1.step + 1)
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(new)
                            if jnp.issubdtype(x.dtype, jnp.inexact)])) & jnp.isfinite(a_loss)
    return jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, state), q_mean


def learn(env, state: ddpg.DDPGState, buffer, key, cfg: PrintDDPG, n_updates: int):
    """`n_updates` updates on batches from `buffer` (none before it holds max(warmup, batch)).
    A loop whose trip count is 0 before then: vmapped over learners it runs as many updates as
    the readiest one needs (none while every buffer is short), where a scan would compute them all."""
    ready = buffer.size >= max(cfg.warmup, cfg.batch_size)
    actor_ready = buffer.count >= cfg.actor_warmup
    keys = jax.random.split(key, n_updates)
    n = jnp.where(ready, n_updates, 0)

    def body(c):
        i, s = c
        batch = replay.sample(buffer, keys[i], cfg.batch_size)
        return i + 1, update_step(env, s, batch, cfg, actor_ready)[0]

    return jax.lax.while_loop(lambda c: c[0] < n, body, (jnp.int32(0), state))[1]


def ou_sequence(key, n, hyper: ddpg.Hyper, episode) -> jax.Array:
    """(n, 3) OU exploration noise of one print, sigma decayed per episode as `train.episode_hyper`."""
    sigma = hyper.sigma * jnp.power(hyper.sigma_decay, jnp.asarray(episode, jnp.float32))

    def step(ou, k):
        ou = noise.step(ou, k, hyper.theta, sigma, hyper.noise_dt)
        return ou, ou.x

    return jax.lax.scan(step, noise.init((3,)), jax.random.split(key, n))[1]


@struct.dataclass
class DDPGCarry:
    ddpg: ddpg.DDPGState
    buffer: replay.ReplayBuffer
    episode: jax.Array  # prints done
    context: jax.Array  # (n, CTX) for the next print
    key: jax.Array


def fresh_state(env, cfg: PrintDDPG, key) -> ddpg.DDPGState:
    return ddpg.init(key, obs_dim(env), env.act_dim, cfg.hyper, cfg.net, learner_scale(env, cfg))


def initial_state_vector(env, nominal) -> jax.Array:
    """(H,) the camera state before move 1 (the bead on the bed), from the nominal plant."""
    return jax.jit(env.reset)(jax.random.PRNGKey(0), nominal).info["state"]


def make_learner(case: Case, cfg: PrintDDPG, name: str, pretrained: ddpg.DDPGState | None = None) -> Learner:
    """A DDPG learner between prints (`PrintDDPG`), started from `pretrained` (e.g.
    `fp_jax.learn.pretrain.load`) or freshly initialised."""
    env, nominal = case.env, case.nominal
    scale = learner_scale(env, cfg)
    state0 = initial_state_vector(env, nominal)
    n = env.n_steps
    zero_ctx = jnp.zeros((n, CTX), jnp.float32)
    camera, P = nominal.camera, nominal.points

    def init(key):
        k1, k2 = jax.random.split(key)
        d = fresh_state(env, cfg, k1) if pretrained is None else pretrained
        buf = replay.init(cfg.buffer_capacity, Transition.zeros(obs_dim(env), env.act_dim))
        return DDPGCarry(d, buf, jnp.int32(0), zero_ctx, k2)

    def params(c: DDPGCarry, noise_seq):
        plan = ilc_step_of_context(c.context, cfg.ilc_gain) if cfg.residual else jnp.zeros((n, 3))
        return PolicyParams(actor=c.ddpg.actor_params, use_actor=jnp.float32(actor_weight(cfg)),
                            use_context=jnp.float32(1.0 if cfg.context else 0.0), plan=plan,
                            noise=noise_seq, scale=scale, context=c.context)

    def next_print(c: DDPGCarry):
        return widen(params(c, ou_sequence(jax.random.fold_in(c.key, c.episode), n, cfg.hyper, c.episode)))

    def update(c: DDPGCarry, recs, key):
        rec = jax.tree_util.tree_map(lambda x: x[0], recs)
        pp = jax.tree_util.tree_map(lambda x: x[0], next_print(c))
        e = ilc.record_errors(rec, camera, P, cfg.reading)
        if cfg.shape_reward:
            r = shape_rewards(e, rec.diverged, cfg.shape_scale_m)
        else:
            r = rollout.step_reward(nominal, rec.corr, jnp.arange(n) == n - 1)  # 0 on diverged steps (the env's)
        buf = add_many(c.buffer, transitions(env, nominal, state0, rec, pp, r))
        d = learn(env, c.ddpg, buf, key, cfg, cfg.updates_per_print)
        ctx = context_of(env, nominal, rec, scale, e) if cfg.context else zero_ctx
        return DDPGCarry(d, buf, c.episode + 1, ctx, c.key)

    # without exploration noise every print is the noise-free policy's: no separate greedy print
    greedy = None if cfg.hyper.sigma == 0 else (lambda c: params(c, jnp.zeros((n, 3), jnp.float32)))
    return Learner(name, init=init, next_print=next_print, update=update, greedy=greedy)


def paper_ddpg(case: Case, hyper: ddpg.Hyper = ddpg.Hyper(), correction_m: float = 0.003) -> Learner:
    """The paper's DDPG with state references: obs (s_t, s_r,t), Eq. 12 rewards (the settled last
    step weighted by the env's final_weight), a fresh actor and critic, OU exploration; its
    correction range `correction_m` (the experiments' default), at most the env's."""
    return make_learner(case, PrintDDPG(hyper=hyper, correction_m=min(correction_m, case.env.correction_m)), "ddpg")


CONTEXT_DEFAULT = PrintDDPG(
    hyper=ddpg.Hyper(sigma=0.0, actor_l2=1.0, gamma=0.7, actor_lr=1e-4, critic_lr=1e-3, twin=1.0),
    context=True, shape_reward=True, residual=True, correction_m=0.01, actor_warmup=1000)
"""The contextual learner's settings on a held-out plant: no exploration noise (the context moves
from print to print), a wide correction range, the residual form, gamma 0.7 (a move's correction
also moves where the later moves' material settles), TD3's clipped double Q; its actor stays the
pre-trained one (10 prints are 100 transitions, below actor_warmup: too few for a stable actor
update), the critic goes on learning."""


def context_config(env, base: PrintDDPG = CONTEXT_DEFAULT) -> PrintDDPG:
    """`base` with the env's whole correction range (the contextual learner's corrections grow
    along the print as far as the env allows)."""
    return dataclasses.replace(base, correction_m=env.correction_m)


def context_ddpg(case: Case, pretrained: ddpg.DDPGState | None = None, cfg: PrintDDPG | None = None,
                 name: str = "ddpg_ctx") -> Learner:
    """The contextual DDPG learner (module docstring), from a pre-trained policy if given;
    `cfg` defaults to `context_config(case.env)`."""
    cfg = context_config(case.env) if cfg is None else cfg
    if not (cfg.context and cfg.shape_reward):
        raise ValueError("context_ddpg needs a PrintDDPG with context and shape_reward on")
    return make_learner(case, cfg, name, pretrained)
