"""DDPG with state references: init, losses, actor gradient, soft update, one update step."""

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax.learn import ddpg
from fp_jax.learn.replay import Transition

OBS, ACT = 6, 3
NET = ddpg.NetConfig(actor_hidden=(32, 32), critic_hidden=(32, 32))


@pytest.fixture(scope="module")
def state():
    init = jax.jit(lambda k: ddpg.init(k, OBS, ACT, ddpg.Hyper(), NET, action_scale=jnp.array([0.006, 0.006, 0.002])))
    return init(jax.random.PRNGKey(0))


def _batch(key, n=64, done=0.0):
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (n, OBS))
    act = jax.random.uniform(k2, (n, ACT), minval=-1, maxval=1)
    reward = jnp.sin(obs[:, 0]) + act[:, 0] ** 2 - 0.5 * act[:, 1]
    return Transition(obs=obs, action=act, reward=reward, next_obs=jax.random.normal(k3, (n, OBS)),
                      done=jnp.full((n,), done, jnp.float32))


def test_init_shapes_and_mu_starts_near_zero(state):
    obs = jax.random.normal(jax.random.PRNGKey(1), (1000, OBS))
    mu = jax.jit(ddpg.act_normalised)(state, obs)
    chex.assert_shape(mu, (1000, ACT))
    chex.assert_type(mu, jnp.float32)
    # final layer U[-3e-3, 3e-3]: episode 1 follows the feedforward actions
    assert float(jnp.max(jnp.abs(mu))) < 0.05 and float(jnp.mean(jnp.abs(mu))) < 0.015
    ff = jnp.array([0.01, 0.02, 0.005])
    a = jax.jit(ddpg.policy_action)(state, obs[0], ff)
    chex.assert_shape(a, (ACT,))
    np.testing.assert_allclose(a, ff + state.action_scale * mu[0], rtol=1e-6)
    assert float(jnp.max(jnp.abs(a - ff) / state.action_scale)) < 0.05
    chex.assert_trees_all_equal(state.target_actor_params, state.actor_params)
    q = state.critic.apply(state.critic_params, obs, mu)
    chex.assert_shape(q, (1000,))


def test_bad_init_raises():
    with pytest.raises(ValueError, match="positive ints"):
        ddpg.init(jax.random.PRNGKey(0), 0, ACT)
    with pytest.raises(ValueError, match="action_scale"):
        ddpg.init(jax.random.PRNGKey(0), OBS, ACT, action_scale=jnp.ones(2))


def test_soft_update_arithmetic_exact():
    target = {"a": jnp.ones((2, 2)), "b": {"c": jnp.array([4.0, -8.0])}}
    online = {"a": jnp.full((2, 2), 3.0), "b": {"c": jnp.array([0.0, 8.0])}}
    out = jax.jit(ddpg.soft_update)(target, online, 0.25)
    np.testing.assert_array_equal(out["a"], jnp.full((2, 2), 1.5))
    np.testing.assert_array_equal(out["b"]["c"], [3.0, -4.0])


def test_init_draws_what_the_modules_own_initialisers_draw():
    """ddpg.init draws all networks in one truncated-normal and one uniform call: the same
    distributions as flax's `module.init` (hidden kernels lecun-normal, zero biases, the last
    layer U[-final_init, final_init]), every layer and network its own draw."""
    net = ddpg.NetConfig(actor_hidden=(256, 192), critic_hidden=(256, 192))
    s = jax.jit(lambda k: ddpg.init(k, 40, ACT, None, net))(jax.random.PRNGKey(7))
    ref = s.critic.init(jax.random.PRNGKey(8), jnp.zeros(40), jnp.zeros(ACT))["params"]
    for tree in (s.actor_params, s.critic_params, s.critic2_params):
        p = tree["params"]
        assert sorted(p) == ["Dense_0", "Dense_1", "Dense_2"]
        for name in ("Dense_0", "Dense_1"):
            k = np.asarray(p[name]["kernel"])
            # lecun-normal: std 1 / sqrt(fan_in), truncated at 2 std; within sampling error of flax's own
            np.testing.assert_allclose(k.std(), 1.0 / np.sqrt(k.shape[0]), rtol=0.03)
            np.testing.assert_allclose(k.std(), np.asarray(ref[name]["kernel"]).std(), rtol=0.04)
            assert np.abs(k).max() <= 2.0 / np.sqrt(k.shape[0]) / 0.8796 + 1e-6 and abs(k.mean()) < 0.1 * k.std()
            assert not np.any(np.asarray(p[name]["bias"]))
        u = np.concatenate([np.ravel(p["Dense_2"]["kernel"]), np.ravel(p["Dense_2"]["bias"])])
        assert np.abs(u).max() <= net.final_init
        np.testing.assert_allclose(u.std(), net.final_init / np.sqrt(3.0), rtol=0.15)  # U[-w, w]: std w / sqrt(3)
    last = np.asarray(ref["Dense_2"]["kernel"])
    assert np.abs(last).max() <= net.final_init and last.std() > 0.85 * net.final_init / np.sqrt(3.0)  # flax's own: the same law
    c1, c2 = s.critic_params["params"]["Dense_0"]["kernel"], s.critic2_params["params"]["Dense_0"]["kernel"]
    assert float(jnp.abs(c1 - c2).max()) > 0.1 and not np.allclose(c1[:, 0], c1[:, 1])
    chex.assert_trees_all_equal(s.target_critic2_params, s.critic2_params)


def test_update_moves_targets_by_tau(state):
    hyper = ddpg.Hyper(tau=0.25)
    new, m = jax.jit(ddpg.update)(state, _batch(jax.random.PRNGKey(2)), hyper)
    assert set(m) == {"critic_loss", "actor_loss", "q_mean", "skipped"} and int(new.step) == 1
    assert float(m["skipped"]) == 0.0  # a finite update is applied (non-finite ones: tests/test_faults.py)
    for tgt_new, tgt_old, online in [
        (new.target_critic_params, state.target_critic_params, new.critic_params),
        (new.target_actor_params, state.target_actor_params, new.actor_params),
    ]:
        expect = jax.tree_util.tree_map(lambda t, o: 0.25 * o + 0.75 * t, tgt_old, online)
        chex.assert_trees_all_close(tgt_new, expect, rtol=1e-6, atol=1e-9)
    # parameters actually changed
    assert not np.allclose(new.critic_params["params"]["Dense_0"]["kernel"], state.critic_params["params"]["Dense_0"]["kernel"])


def test_critic_loss_goes_to_zero_on_fixed_target(state):
    batch = _batch(jax.random.PRNGKey(3), done=1.0)  # done: y = r, a fixed target
    hyper = ddpg.Hyper(critic_lr=3e-3, actor_lr=0.0)

    @jax.jit
    def fit(s):
        def body(s, _):
            s, m = ddpg.update(s, batch, hyper)
            return s, m["critic_loss"]

        return jax.lax.scan(body, s, None, length=1500)

    s, losses = fit(state)
    first = float(losses[0])
    final, _ = ddpg.critic_loss(s.critic_params, s, batch, hyper)
    assert first > 0.3  # reward variance of the batch
    assert float(final) < 1e-3 * first
    # with gamma = 0 the target is r even when not done: same fixed point
    h0 = ddpg.Hyper(gamma=0.0)
    l_done, _ = ddpg.critic_loss(s.critic_params, s, batch, h0)
    l_live, _ = ddpg.critic_loss(s.critic_params, s, batch.replace(done=jnp.zeros_like(batch.done)), h0)
    np.testing.assert_allclose(l_done, l_live, rtol=1e-6)


class QuadraticCritic(nn.Module):
    """Q(s, c) = -|c - c_star|^2, a known critic with no parameters."""

    c_star: tuple

    def __call__(self, obs, action):
        return -jnp.sum((action - jnp.asarray(self.c_star)) ** 2, axis=-1)


C_STAR = (0.5, -0.3, 0.2)


def test_actor_gradient_direction_on_quadratic_critic(state):
    s = state.replace(critic=QuadraticCritic(C_STAR), critic_params={}, target_critic_params={},
                      critic_opt=ddpg.adam(NET).init({}))
    obs = _batch(jax.random.PRNGKey(4)).obs
    grads = jax.jit(jax.grad(ddpg.actor_loss), static_argnums=())(s.actor_params, s, obs)

    # chain rule of Eq. 8: grad J = mean_i grad_c Q(s_i, c)|_{c = mu(s_i)} . grad_theta mu(s_i)
    mu, vjp = jax.vjp(lambda p: s.actor.apply(p, obs), s.actor_params)
    dq_dc = -2.0 * (mu - jnp.asarray(C_STAR))
    (manual,) = vjp(dq_dc / obs.shape[0])
    chex.assert_trees_all_close(grads, jax.tree_util.tree_map(lambda g: -g, manual), rtol=1e-5, atol=1e-9)

    # a small step against the loss gradient moves mu towards c_star for every state
    eps = 1e-2 / max(float(jnp.max(jnp.abs(g))) for g in jax.tree_util.tree_leaves(grads))
    stepped = jax.tree_util.tree_map(lambda p, g: p - eps * g, s.actor_params, grads)
    d_before = jnp.sum((mu - jnp.asarray(C_STAR)) ** 2, axis=-1)
    d_after = jnp.sum((s.actor.apply(stepped, obs) - jnp.asarray(C_STAR)) ** 2, axis=-1)
    assert bool(jnp.all(d_after < d_before))

    # and repeated DDPG updates drive mu(s) to argmax_c Q = c_star
    batch = _batch(jax.random.PRNGKey(5))
    hyper = ddpg.Hyper(actor_lr=1e-2, actor_l2=0.0)  # plain DDPG: no pull towards c = 0
    fit = jax.jit(lambda s: jax.lax.scan(lambda s, _: (ddpg.update(s, batch, hyper)[0], None), s, None, length=300)[0])
    s2 = fit(s)
    np.testing.assert_allclose(ddpg.act_normalised(s2, batch.obs), jnp.broadcast_to(jnp.asarray(C_STAR), (64, 3)), atol=0.03)


def test_update_vmaps_over_hyper_grid(state):
    hypers = ddpg.Hyper(actor_lr=jnp.array([1e-4, 1e-3]), critic_lr=jnp.array([1e-3, 3e-3]),
                        tau=jnp.array([0.01, 0.05]), gamma=jnp.array([0.9, 0.99]),
                        sigma=jnp.array([0.2, 0.2]), theta=jnp.array([0.15, 0.15]),
                        noise_dt=jnp.ones(2), updates_per_step=jnp.array([8, 16]),
                        actor_l2=jnp.array([0.0, 0.5]), twin=jnp.array([0.0, 1.0]), sigma_decay=jnp.ones(2))
    new, m = jax.jit(jax.vmap(ddpg.update, in_axes=(None, None, 0)))(state, _batch(jax.random.PRNGKey(6)), hypers)
    chex.assert_shape(m["critic_loss"], (2,))
    k = new.actor_params["params"]["Dense_2"]["kernel"]
    chex.assert_shape(k, (2, 32, ACT))
    assert not np.allclose(k[0], k[1])
    assert bool(jnp.all(jnp.isfinite(m["actor_loss"])))


def test_actor_l2_shrinks_the_optimum_towards_feedforward(state):
    # argmax_c -|c - c*|^2 - l |c|^2 = c* / (1 + l): the pull keeps mu nearer the feedforward (c = 0)
    s = state.replace(critic=QuadraticCritic(C_STAR))
    batch = _batch(jax.random.PRNGKey(5))
    hyper = ddpg.Hyper(actor_lr=1e-2, actor_l2=1.0)
    fit = jax.jit(lambda s: jax.lax.scan(lambda s, _: (ddpg.update(s, batch, hyper)[0], None), s, None, length=300)[0])
    c = ddpg.act_normalised(fit(s), batch.obs)
    np.testing.assert_allclose(c, jnp.broadcast_to(jnp.asarray(C_STAR) / 2.0, (64, 3)), atol=0.03)


def test_twin_target_is_the_clipped_double_q(state):
    # a second target critic that is below the first on some inputs and above it on others
    p2 = jax.tree_util.tree_map(lambda p: p, state.target_critic_params)
    p2["params"]["Dense_2"]["bias"] = p2["params"]["Dense_2"]["bias"] - 0.1
    k = p2["params"]["Dense_2"]["kernel"]
    p2["params"]["Dense_2"]["kernel"] = k + 0.3 * jax.random.normal(jax.random.PRNGKey(9), k.shape)
    s = state.replace(target_critic2_params=p2)
    batch = _batch(jax.random.PRNGKey(8))
    y1 = jax.jit(ddpg.td_target)(s, batch, ddpg.Hyper(twin=0.0))
    y2 = jax.jit(ddpg.td_target)(s, batch, ddpg.Hyper(twin=1.0))
    c = s.actor.apply(s.target_actor_params, batch.next_obs)
    q1 = s.critic.apply(s.target_critic_params, batch.next_obs, c)
    q2 = s.critic.apply(s.target_critic2_params, batch.next_obs, c)
    chex.assert_shape([y1, y2], (64,))
    np.testing.assert_allclose(y1, batch.reward + 0.9 * q1, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y2, batch.reward + 0.9 * jnp.minimum(q1, q2), rtol=1e-5, atol=1e-6)
    assert bool(jnp.any(y2 < y1 - 1e-4)) and bool(jnp.any(q2 > q1))  # min picks each critic somewhere
