"""End-to-end jitted training on the toy env: determinism per seed, vmapped sweeps, learning."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax.jax_setup import OPTIMIZED
from fp_jax.learn import ddpg, train as T
from fp_jax.testing.toy_env import ToyEnv, make_params

ENV = ToyEnv()
N_EP, L = 10, ENV.episode_length
CFG = T.TrainConfig(n_episodes=N_EP, buffer_capacity=128, eval_greedy=True)
HYPER = T.Hyper()


@pytest.fixture(scope="module")
def grid_fn():
    """jit(vmap over 3 seeds x vmap over 2 points that vary hyperparameters and env params)."""
    hypers = jax.tree_util.tree_map(lambda a, b: jnp.array([a, b]), HYPER, HYPER.replace(updates_per_step=4, sigma=0.2))
    params = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), make_params(), make_params(sag=0.002))
    train = T.make_train(CFG, ENV)
    # 6 trainings of 10 episodes with updates: run-heavy, so at XLA's default level (tests/conftest.py)
    f = jax.jit(jax.vmap(jax.vmap(train, in_axes=(0, None, None)), in_axes=(None, 0, 0)), compiler_options=OPTIMIZED)
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    return f, (keys, hypers, params)


@pytest.fixture(scope="module")
def grid_run(grid_fn):
    f, args = grid_fn
    return jax.block_until_ready(f(*args))


def test_same_seed_repeats_bit_for_bit_and_seeds_differ(grid_fn, grid_run):
    f, args = grid_fn
    _, m1 = grid_run
    _, m2 = f(*args)
    for a, b in zip(jax.tree_util.tree_leaves(m1), jax.tree_util.tree_leaves(m2)):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(m1["rewards"][0, 0], m1["rewards"][0, 1])
    assert not np.array_equal(m1["corrections"][0, 0], m1["corrections"][0, 1])


def test_vmapped_grid_shapes_and_independent_seeds(grid_run):
    ts, m = grid_run
    chex.assert_shape([m["reward_mean"], m["reward_sum"], m["critic_loss"], m["eval_reward_mean"]], (2, 3, N_EP))
    chex.assert_shape([m["rewards"], m["eval_rewards"]], (2, 3, N_EP, L))
    chex.assert_shape([m["actions"], m["feedforward"], m["corrections"], m["eval_actions"]], (2, 3, N_EP, L, 3))
    chex.assert_shape(m["final_info"]["deposited"], (2, 3, N_EP, 2))
    chex.assert_type(m["rewards"], jnp.float32)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(m) if jnp.issubdtype(x.dtype, jnp.floating))
    np.testing.assert_array_equal(ts.episode, np.full((2, 3), N_EP))
    np.testing.assert_allclose(m["reward_sum"], m["rewards"].sum(-1), rtol=1e-5)
    # per-seed randomness is independent (PureJaxRL's shared-key bug would make these equal)
    r = np.asarray(m["rewards"])
    for g in range(2):
        assert not np.array_equal(r[g, 0], r[g, 1]) and not np.array_equal(r[g, 1], r[g, 2])
    # the feedforward actions of each grid point come from its own env params
    np.testing.assert_allclose(m["feedforward"][0, 0, 0], make_params().ff, rtol=1e-6)
    assert float(np.abs(m["corrections"]).max()) <= 1.0


def test_warmup_and_traced_updates_per_step(grid_run):
    _, m = grid_run
    # batch = warmup = 16: updates start at global step 16 (episode 2, its steps 6..10)
    per_step_counts = np.array([0, 5] + [10] * (N_EP - 2))
    np.testing.assert_array_equal(m["n_updates"][0], np.broadcast_to(16 * per_step_counts, (3, N_EP)))
    np.testing.assert_array_equal(m["n_updates"][1], np.broadcast_to(4 * per_step_counts, (3, N_EP)))
    np.testing.assert_array_equal(m["critic_loss"][:, :, 0], 0.0)  # no update, no loss
    assert bool(np.all(m["critic_loss"][:, :, 2:] > 0))


def test_episode_one_follows_feedforward(grid_run):
    _, m = grid_run
    scale = np.asarray(ENV.action_scale)
    # greedy rollout after episode 1 (no update has happened yet): mu ~ 0, a = a_r,t
    dev = np.abs(np.asarray(m["eval_actions"][:, :, 0] - m["feedforward"][:, :, 0])) / scale
    assert dev.max() < 0.05
    # the behaviour actions of episode 1 differ from feedforward only by the OU noise (+ mu ~ 0)
    dev1 = np.abs(np.asarray(m["actions"][:, :, 0] - m["feedforward"][:, :, 0])) / scale
    assert 0.01 < dev1.mean() < 0.5


def test_short_training_improves_reward_on_toy_env(grid_run):
    _, m = grid_run
    ev = np.asarray(m["eval_reward_mean"][0])  # default hyperparameters, 3 seeds
    tr = np.asarray(m["reward_mean"][0])
    assert np.median(ev[:, 0]) < 0.45  # feedforward alone misses by the sag
    assert np.median(ev[:, -1]) > np.median(ev[:, 0]) + 0.3
    assert np.median(tr[:, -3:].mean(1) - tr[:, 0]) > 0.15


def test_policy_action_after_training_is_feedforward_plus_scaled_mu(grid_run):
    ts, _ = grid_run
    d = jax.tree_util.tree_map(lambda x: x[0, 0], ts.ddpg)  # default hyper, first seed
    env_state = ENV.reset(jax.random.PRNGKey(0), make_params())
    ff = ENV.feedforward(env_state)
    a = jax.jit(T.policy_action)(d, env_state.obs, ff)
    chex.assert_shape(a, (3,))
    np.testing.assert_allclose(a, ff + ENV.action_scale * ddpg.act_normalised(d, env_state.obs), rtol=1e-6)
    assert not np.allclose(a, ff, rtol=0, atol=1e-5)  # the trained policy corrects the feedforward


def test_bad_config_raises():
    with pytest.raises(ValueError, match="batch_size"):
        T.TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="warmup"):
        T.TrainConfig(warmup=-1)


def test_env_with_wrong_obs_dim_raises():
    import dataclasses

    bad = dataclasses.replace(ENV, obs_dim=7)
    with pytest.raises(ValueError, match="obs_dim"):
        jax.eval_shape(T.make_train(CFG, bad), jax.random.PRNGKey(0), HYPER, make_params())
