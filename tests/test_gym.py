"""Gymnasium wrapper (fp_jax.task.gym): env_checker, backends "mjx" and "c" agree, action modes,
clipping, errors. Small task (3 moves, 11 segments) so the MJX step compiles once for the module."""

import chex
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fp_jax.task import curves
from fp_jax.task import env as env_lib
from fp_jax.task import gym as G

TASK = env_lib.PrintEnv(
    curve=curves.straight_line(end=(0.004, 0.012)), n_steps=3, settle_s=1.0, correction_m=5e-4, v_min_frac=0.9
)


@pytest.fixture(scope="module")
def params():
    return TASK.make_params()


@pytest.fixture(scope="module")
def episodes(params):
    """Feedforward episode (zero corrections) on both backends: per step (obs, reward, term, info)."""
    out = {}
    for backend in G.BACKENDS:
        g = G.PrintGymEnv(TASK, backend=backend, action_mode="correction", params=params)
        obs0, _ = g.reset(seed=0)
        steps = [g.step(np.zeros(3, np.float32)) for _ in range(TASK.n_steps)]
        out[backend] = (g, obs0, steps)
    return out


def test_env_checker_passes(episodes):
    for backend in G.BACKENDS:
        check_env(episodes[backend][0], skip_render_check=True)


def test_spaces_and_episode(episodes, params):
    g, obs0, steps = episodes["c"]
    chex.assert_shape(obs0, (TASK.obs_dim,))
    chex.assert_type(obs0, np.float32)
    assert g.observation_space.shape == (400,) and g.action_space.shape == (3,)
    np.testing.assert_array_equal(g.action_space.low, [-1, -1, -1])
    assert [term for _, _, term, _, _ in steps] == [False, False, True]
    assert not any(trunc for _, _, _, trunc, _ in steps)
    weight = float(getattr(params, "final_weight", 1.0))  # PrintEnv's weight of the settled step
    for i, (obs, r, _, _, info) in enumerate(steps):
        assert g.observation_space.contains(obs)
        assert 0.2 < info["corr"] <= 1.0
        np.testing.assert_allclose(r, info["corr"] * (weight if i == TASK.n_steps - 1 else 1.0), rtol=1e-6)
        assert not info["clipped"].any() and info["overflow"] == 0 and not info["dt_exceeded"]
    # the strand grew and the reference half of the observation is that of PrintEnv
    assert [info["n_active"] for *_, info in steps] == [2, 4, 6]
    np.testing.assert_allclose(steps[-1][0][200:], np.asarray(params.ref_state[3]) / 200, atol=1e-6)
    full = G.PrintGymEnv(TASK, backend="mjx", params=params)
    np.testing.assert_allclose(full.action_space.low, [-0.05, 0.0, 0.009], rtol=1e-6)
    np.testing.assert_allclose(full.action_space.high, [0.05, 0.08, 0.015], rtol=1e-6)


def test_backends_agree(episodes):
    """C MuJoCo vs MJX physics under the same rasteriser/reward. Measured (2-core CPU):
    obs within 0.01 px, Eq. 12 values within 5e-5, nodes within 2.3 um (0.01 px)."""
    _, o_c, s_c = episodes["c"]
    _, o_m, s_m = episodes["mjx"]
    np.testing.assert_array_equal(o_c, o_m)
    for (oc, rc, *_, ic), (om, rm, *_, im) in zip(s_c, s_m):
        assert np.max(np.abs(oc - om)) * 200 < 0.1  # pixels
        assert abs(ic["corr"] - im["corr"]) < 1e-3
        assert abs(rc - rm) < 1e-3 * max(1.0, abs(rm))
        assert np.max(np.abs(ic["nodes"] - im["nodes"])) < 1e-4  # metres (see test_mujoco_c)
        assert ic["n_active"] == im["n_active"]
        assert not ic["diverged"] and not im["diverged"]
        np.testing.assert_allclose(ic["action"], im["action"], atol=1e-7)


def test_c_backend_runs_the_envs_schedule(params):
    """Backend "c" runs what PrintEnv runs: each move at its own substep count (the counts
    `sim.move_substeps` gives for the applied moves) and the settle in `settle_substeps`."""
    import jax.numpy as jnp

    from fp_jax import sim

    g = G.PrintGymEnv(TASK, backend="c", action_mode="correction", params=params)
    g.reset(seed=0)
    start = g.c_strand.substeps_done  # (counted since construction)
    steps = [g.step(np.zeros(3, np.float32)) for _ in range(TASK.n_steps)]
    noz = np.concatenate([np.asarray(params.points[:1]), np.stack([info["action"][:2] for *_, info in steps[:-1]])])
    counts = [int(sim.move_substeps(params.sim, jnp.asarray(p, jnp.float32), jnp.asarray(info["action"], jnp.float32)))
              for p, (*_, info) in zip(noz, steps)]
    assert TASK.substep_loop == "while" and max(counts) < TASK.sim_config.substeps  # the budget is not what runs
    assert g.c_strand.substeps_done - start == sum(counts) + TASK.settle_substeps
    assert not steps[-1][-1]["dt_exceeded"]


def test_full_action_equals_feedforward_correction(episodes, params):
    """action_mode "full" with a = a_r,t reproduces the zero-correction episode exactly."""
    _, _, s_c = episodes["c"]
    g = G.PrintGymEnv(TASK, backend="c", params=params)
    g.reset()
    for obs_ref, r_ref, *_ in s_c:
        obs, r, *_ = g.step(g.feedforward())
        np.testing.assert_array_equal(obs, obs_ref)
        assert r == r_ref


def test_clipping_reported(params):
    g = G.PrintGymEnv(TASK, backend="c", params=params)
    g.reset()
    a = np.array([0.05, 0.08, 0.015], np.float32)  # far corner: beyond the step length limit
    _, _, _, _, info = g.step(a)
    assert info["clipped"][:2].all() and not info["clipped"][2]
    step = np.linalg.norm(info["action"][:2] - np.asarray(params.points[0]))
    assert step <= TASK.step_length_max * (1 + 1e-5)


def test_errors(params):
    with pytest.raises(ValueError, match="backend"):
        G.PrintGymEnv(TASK, backend="gpu", params=params)
    with pytest.raises(ValueError, match="action_mode"):
        G.PrintGymEnv(TASK, action_mode="delta", params=params)
    g = G.PrintGymEnv(TASK, backend="c", action_mode="correction", params=params)
    with pytest.raises(RuntimeError, match="reset"):
        g.step(np.zeros(3))
    g.reset()
    with pytest.raises(ValueError, match="shape"):
        g.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        g.step(np.array([0.0, np.nan, 0.0]))
    for _ in range(TASK.n_steps):
        g.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="ended"):
        g.step(np.zeros(3))


def test_diverged_strand_counts_as_failed(params):
    """C backend: when MuJoCo resets a blown-up state (forced here with absurd joint velocities),
    the step reports `diverged`, observation 0 and reward 0, as PrintEnv does for a NaN strand."""
    g = G.PrintGymEnv(TASK, backend="c", action_mode="correction", params=params)
    g.reset()
    _, r0, _, _, info0 = g.step(np.zeros(3))
    assert not info0["diverged"] and r0 > 0.2
    g.c_strand.data.qvel[:] = 1e30
    obs, r, term, _, info = g.step(np.zeros(3))
    assert info["diverged"] and g.c_strand.unstable
    assert r == 0.0 and info["corr"] == 0.0 and not obs.any() and not term
    assert g.observation_space.contains(obs)
    g.reset()
    assert not g.c_strand.unstable
