"""Per-move substep counts: a move runs ceil(duration / dt_max) substeps of its own, within the
static budget `SimConfig.substeps`, and the result is the same strand as a `sim.step` of a
SimConfig whose substeps are that count; the "while" (forward) and "scan" (differentiable) loops
agree; the env's step-wise results do not depend on the loop, and under `vmap` the settle runs
only at the last move."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax import sim as F
from fp_jax.task.tasks import TASKS

N = 8
L_SEG = 1.5e-3  # m
BUDGET = 40  # substeps a move may take
DT_MAX = 2.5e-3  # s
VE = 0.01  # m/s
CFG = F.SimConfig(n_segments=N, segment_length=L_SEG, substeps=BUDGET, dt_max=DT_MAX)
PLA = F.PLA(extrusion_speed=VE)
# two leaning moves of 0.08 s each (32 substeps at dt_max, within the budget of 40): 1.2 mm at
# 1.5 ve, then 0.9 mm at 1.125 ve, which emits a segment on the way
K_OWN = 32
MOVES = np.array([[0.72e-3, 0.96e-3, 1.5 * VE], [1.26e-3, 1.68e-3, 1.125 * VE]], np.float32)


@pytest.fixture(scope="module")
def sim():
    return F.build(CFG, PLA)


@pytest.fixture(scope="module")
def move_while(sim):
    """A move at its own count ("while"), one program for the tests that run one."""
    return jax.jit(lambda s, c: F.move(sim, PLA, s, c, "while"))


def _start(sim):
    return F.init(sim, PLA, jnp.zeros(2))


def test_move_substeps_is_the_own_count_within_the_budget(sim):
    count = jax.jit(lambda p0, c: F.move_substeps(sim, p0, c))
    p0 = jnp.zeros(2, jnp.float32)
    for length_m, v, want in [(1e-3, VE, 40), (0.5e-3, VE, 20), (0.51e-3, VE, 21), (0.3e-3, 2 * VE, 6),
                              (0.0, VE, 1), (5e-3, VE, BUDGET)]:
        c = jnp.array([0.0, length_m, v], jnp.float32)
        k = count(p0, c)
        chex.assert_type(k, jnp.int32)
        assert int(k) == want, (length_m, v, int(k), want)


def _tip_height(fil, run):
    """c -> (sum of the centre line's z (m) after run(c), the strand)."""
    def f(c):
        st = run(c)
        return jnp.sum(F.centre_line(fil, st)[:, 1]), st
    return f


def test_own_count_move_equals_a_step_at_that_count(sim, move_while):
    """sim.move (the "while" and the differentiable "scan" loop) == sim.step of a SimConfig whose
    budget is the move's own count, in value and (for "scan") in reverse-mode derivative: the
    budget's rows past the count are exact no-ops."""
    ref = F.build(dataclasses.replace(CFG, substeps=K_OWN), PLA)
    vg = jax.value_and_grad
    vg_scan = jax.jit(lambda s, c: vg(_tip_height(sim, lambda c: F.move(sim, PLA, s, c, "scan")), has_aux=True)(c))
    vg_ref = jax.jit(lambda s, c: vg(_tip_height(ref, lambda c: F.step(ref, PLA, s, c)), has_aux=True)(c))
    # committed on the device like the outputs it is called with next (else the second call compiles again)
    s1 = move_while(jax.device_put(_start(sim), jax.devices()[0]), MOVES[0])
    assert [int(F.move_substeps(sim, p, c)) for p, c in [(jnp.zeros(2), MOVES[0]), (s1.nozzle, MOVES[1])]] == [K_OWN] * 2
    s2 = move_while(s1, MOVES[1])
    (_, s_scan), g_scan = vg_scan(s1, MOVES[1])
    (_, s_ref), g_ref = vg_ref(s1, MOVES[1])
    for s in (s2, s_scan):
        chex.assert_trees_all_close(F.centre_line(sim, s), F.centre_line(sim, s_ref), atol=1e-7)
        chex.assert_trees_all_close(s.temperature, s_ref.temperature, rtol=1e-6)
        chex.assert_trees_all_close(s.time, s_ref.time, rtol=1e-6)
        assert int(s.n_active) == int(s_ref.n_active) == 1 and int(s1.n_active) == 0
        assert not bool(s.dt_exceeded)
    np.testing.assert_allclose(float(s2.time), 2 * 0.08, rtol=1e-5)  # the moves' own durations
    assert np.all(np.isfinite(np.asarray(g_scan))) and float(jnp.abs(g_ref).max()) > 0
    # float32 reverse mode: each component within 2e-3 of itself or 1e-5 of the largest one (a small
    # component, 1.9e-3 beside 8.0, differed by 7e-7 of the largest on one CPU: rounding, not a no-op row)
    scale = float(jnp.abs(g_ref).max())
    chex.assert_trees_all_close(g_scan, g_ref, rtol=2e-3, atol=1e-5 * scale)


def test_move_longer_than_the_budget_reports_dt_exceeded(sim, move_while):
    s = move_while(jax.device_put(_start(sim), jax.devices()[0]), jnp.array([0.0, 1.2e-3, VE / 2], jnp.float32))
    assert bool(s.dt_exceeded)  # 0.24 s needs 96 substeps at dt_max; the budget is 40


def test_run_schedule_errors(sim):
    sched, k = F.own_move_schedule(sim, jnp.zeros(2), MOVES[0])
    with pytest.raises(ValueError, match="loop"):
        F.run_schedule(sim, PLA, _start(sim), sched, count=k, loop="fori")
    with pytest.raises(ValueError, match="observe"):
        F.run_schedule(sim, PLA, _start(sim), sched, lambda s: s.time, count=k, loop="while")
    with pytest.raises(ValueError, match="substep_loop"):
        TASKS["straight_line"].env(substep_loop="fixed-ish")


@pytest.fixture(scope="module")
def env_runs():
    """A 3-move straight-line print with a short settle, each move at its own count ("while"),
    unbatched and batched (vmap over two copies), and at the budget ("fixed"). The task's line
    at 0.4 of its length (same lean, 14 segments instead of 32: smaller, faster programs)."""
    from fp_jax.task import curves, rollout

    task = dataclasses.replace(TASKS["straight_line"], curve=curves.straight_line((0.006, 0.016)))
    out = {}
    for loop in ("while", "fixed"):
        env = task.env(n_steps=3, settle_s=0.05, substep_loop=loop)
        params = env.make_params()

        def run(params, env=env):
            state, traj = rollout.rollout(env, params, rollout.feedforward_policy(env))
            return state.strand, traj.reward

        out[loop] = (env, params, jax.jit(run)(params))
        if loop == "while":
            both = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), params)
            out["vmap"] = jax.jit(jax.vmap(run))(both)
    return out


def test_env_step_batched_equals_unbatched(env_runs):
    env, params, (strand, reward) = env_runs["while"]
    vm_strand, vm_reward = env_runs["vmap"]
    for i in range(2):
        # float32 rounding differs under vmap (measured: 1e-6 on the reward, 2e-9 m on the nodes here;
        # 5e-6 and 1 um on the task's full-length line)
        chex.assert_trees_all_close(jax.tree_util.tree_map(lambda x: x[i], vm_reward), reward, atol=1e-4)
        one = jax.tree_util.tree_map(lambda x: x[i], vm_strand)
        chex.assert_trees_all_close(F.centre_line(params.sim, one), F.centre_line(params.sim, strand), atol=5e-6)
    # simulated time: the three feedforward moves (their length / speed) plus one settle, batched too
    p = np.asarray(params.points, np.float64)
    moves_s = np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)) / env.ve
    np.testing.assert_allclose(float(strand.time), moves_s + env.settle_s, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(vm_strand.time), moves_s + env.settle_s, rtol=1e-4)
    assert not bool(strand.dt_exceeded) and int(strand.overflow) == 0


def test_own_counts_change_the_print_less_than_dt_halving(env_runs):
    """Each move at its own count (dt at most dt_max) vs the budget of the slowest move (a finer
    dt): the settled shape moves by far less than 2 % of the strand's extent (measured: 0.19 %,
    and 1.9e-4 on the reward)."""
    _, params, (strand, reward) = env_runs["while"]
    _, _, (strand_fixed, reward_fixed) = env_runs["fixed"]
    a, b = F.centre_line(params.sim, strand), F.centre_line(params.sim, strand_fixed)
    extent = float(jnp.max(jnp.linalg.norm(b - b[:1], axis=-1)))
    assert float(jnp.max(jnp.abs(a - b))) < 0.02 * extent
    np.testing.assert_allclose(np.asarray(reward), np.asarray(reward_fixed), atol=0.02)
