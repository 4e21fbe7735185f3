"""The printing env: shapes, clipping visible in info, bad actions, feedforward episode."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax.task import curves, env as env_lib


@pytest.fixture(scope="module")
def small():
    e = env_lib.PrintEnv(
        curve=curves.straight_line(end=(0.004, 0.012)), n_steps=3, settle_s=1.0, correction_m=5e-4, v_min_frac=0.9
    )
    return e, e.make_params()


@pytest.fixture(scope="module")
def rollout(small):
    e, params = small

    @jax.jit
    def run(params, corrections):
        s = e.reset(jax.random.PRNGKey(0), params)

        def body(s, c):
            s2 = e.step(s, e.feedforward(s) + c)
            return s2, (s2.obs, s2.reward, s2.done, s2.info["clipped"], s2.info["corr"], s2.info["diverged"])

        return jax.lax.scan(body, s, corrections)

    return run


def test_shapes_and_feedforward_episode(small, rollout):
    e, params = small
    s, (obs, rew, done, clipped, corr, diverged) = rollout(params, jnp.zeros((3, 3)))
    chex.assert_shape(obs, (3, e.obs_dim))
    chex.assert_type(obs, jnp.float32)
    chex.assert_shape(rew, (3,))
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(rew)).all()
    assert list(np.asarray(done)) == [False, False, True]
    assert not np.asarray(clipped).any()
    corr = np.asarray(corr)
    assert (corr > 0.2).all() and (corr <= 1.0).all() and not np.asarray(diverged).any()
    # in-print steps are rewarded with Eq. 12 itself, the settled last step final_weight times it
    np.testing.assert_allclose(np.asarray(rew), corr * np.array([1.0, 1.0, e.final_weight]), rtol=1e-6)
    assert int(s.strand.overflow) == 0 and not bool(s.strand.dt_exceeded)
    assert float(s.strand.max_gap) < 0.01 * e.segment_length
    # the strand reached the top of the curve and the observation's reference half is set
    assert float(np.asarray(s.info["nodes"])[int(s.strand.n_active), 1]) > 0.009
    assert (np.asarray(obs)[-1, 200:] > 0).sum() > 20


def test_clipping_is_reported_and_nan_is_refused(small, rollout):
    e, params = small
    big = jnp.array([[0.5, 0.0, 0.0], [0.0, 0.0, 1.0], [jnp.nan, 0.0, 0.0]])
    s, (obs, rew, done, clipped, corr, diverged) = rollout(params, big)
    c = np.asarray(clipped)
    assert c[0, 0] and c[1, 2] and c[2, 0]
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(rew)).all()


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="v_max"):
        env_lib.PrintEnv(curve=curves.straight_line(), ve=0.04, v_max_frac=1.5)
    with pytest.raises(ValueError, match="n_steps"):
        env_lib.PrintEnv(curve=curves.straight_line(), n_steps=1)


def test_diverged_strand_is_flagged_not_leaked(small, rollout):
    # a NaN material parameter makes the simulated strand non-finite: the env must say so and
    # hand the learner finite observations and a zero (failed-print) reward, never NaN
    e, params = small
    bad = params.replace(pla=params.pla.replace(h_conv=jnp.float32(jnp.nan)))
    s, (obs, rew, done, clipped, corr, diverged) = rollout(bad, jnp.zeros((3, 3)))
    assert np.asarray(diverged).all()
    assert np.isfinite(np.asarray(obs)).all() and np.array_equal(np.asarray(rew), np.zeros(3))
