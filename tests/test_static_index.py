"""`fp_jax.sim.chain.static_index`: gathers and segment sums by a host index equal the plain ones."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax.sim.chain import static_index as SI

# a strand-like row layout (blocks repeated 3 and 8 times, a clipped end, a lone row) and an
# irregular one with more runs than MAX_RUNS (the plain gather / scatter path)
_LAYOUT = np.concatenate([[0] * 6, np.repeat(np.arange(1, 9), 3), np.repeat(np.arange(0, 9), 3), [8] * 3,
                          np.repeat(np.arange(1, 9), 8), [8] * 8, [4]])
_IRREGULAR = np.random.default_rng(0).integers(0, 10, 3 * SI.MAX_RUNS)


def test_runs_describe_the_index():
    for idx in (_LAYOUT, _IRREGULAR, np.array([3])):
        rebuilt = np.concatenate([s0 + np.arange(rep * n) // rep for _, rep, n, s0 in SI.runs(idx)])
        np.testing.assert_array_equal(rebuilt, idx)
    assert len(SI.runs(_LAYOUT)) <= 8 and len(SI.runs(_IRREGULAR)) > SI.MAX_RUNS


@pytest.mark.parametrize("idx", [_LAYOUT, _IRREGULAR], ids=["runs", "irregular"])
def test_take_and_segment_sum_match_the_plain_ops(idx):
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(10, 2, 3)), jnp.float32)
    rows = jnp.asarray(rng.normal(size=(idx.size, 3)), jnp.float32)
    take = jax.jit(lambda a: SI.take(a, idx))
    seg = jax.jit(lambda r: SI.segment_sum(r, idx, 10))
    chex.assert_trees_all_close(take(x), x[idx], atol=0)
    chex.assert_trees_all_close(seg(rows), jax.ops.segment_sum(rows, idx, num_segments=10), atol=1e-5)
    # under vmap (a batch axis in front), as in vmapped prints
    xb = jnp.stack([x, 2 * x])
    chex.assert_trees_all_close(jax.vmap(take)(xb), xb[:, idx], atol=0)
    rb = jnp.stack([rows, -rows])
    chex.assert_trees_all_close(jax.vmap(seg)(rb), jax.vmap(lambda r: jax.ops.segment_sum(r, idx, 10))(rb), atol=1e-5)


def test_bad_static_indices_raise():
    with pytest.raises(IndexError, match="out of range"):
        SI.take(jnp.zeros((4, 3)), np.array([0, 4]))
    with pytest.raises(IndexError, match="out of range"):
        SI.segment_sum(jnp.zeros((2, 3)), np.array([0, 5]), 4)
    with pytest.raises(ValueError, match="2 rows"):
        SI.segment_sum(jnp.zeros((2, 3)), np.array([0, 1, 2]), 4)
    chex.assert_shape(SI.segment_sum(jnp.zeros((0, 3)), np.zeros(0, int), 4), (4, 3))
