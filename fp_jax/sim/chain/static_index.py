"""Gathers and segment sums along axis 0 with an index known on the host (numpy), as slices,
repeats, reshape-sums and pads: the strand's row layouts are a few runs of consecutive bodies,
and XLA's CPU backend runs a gather or a scatter as an element loop of its own (under `vmap` a
batched one), where slices and pads fuse with their neighbours.

A run is a stretch of the index whose value steps by one every `rep` entries
(s0, s0, .., s0 + 1, ..): `runs` finds them; an index with more than `MAX_RUNS` runs falls back to
the plain gather / `jax.ops.segment_sum`."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

MAX_RUNS = 24
"""Above this many runs an index is used as a plain gather / segment_sum."""


@functools.lru_cache(maxsize=256)
def _runs_cached(idx: tuple) -> tuple:
    idx = np.asarray(idx, np.int64)
    out, q, n = [], 0, idx.size
    while q < n:
        rep = 1
        while q + rep < n and idx[q + rep] == idx[q]:
            rep += 1
        length = 1
        while q + (length + 1) * rep <= n and np.all(idx[q + length * rep : q + (length + 1) * rep] == idx[q] + length):
            length += 1
        out.append((q, rep, length, int(idx[q])))
        q += length * rep
    return tuple(out)


def runs(idx) -> tuple:
    """((q0, rep, length, s0), ...): entries q0 .. q0 + rep * length - 1 of `idx` (1-D, static)
    are s0 + (q - q0) // rep."""
    return _runs_cached(tuple(int(v) for v in np.asarray(idx).reshape(-1)))


def take(x, idx):
    """x[idx] along axis 0 for a static (host) integer index."""
    idx = np.asarray(idx).reshape(-1)
    if idx.size == 0:
        return x[:0]
    if idx.min() < 0 or idx.max() >= x.shape[0]:
        raise IndexError(f"static index out of range [0, {x.shape[0]}): {idx.min()} .. {idx.max()}")
    rr = runs(idx)
    if len(rr) > MAX_RUNS:
        return x[idx]
    parts = [jnp.repeat(x[s0 : s0 + length], rep, axis=0) if rep > 1 else x[s0 : s0 + length]
             for _, rep, length, s0 in rr]
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts, 0)


def segment_sum(x, seg, num: int):
    """`jax.ops.segment_sum(x, seg, num)` for a static (host) segment index of x's rows."""
    seg = np.asarray(seg).reshape(-1)
    if seg.size != x.shape[0]:
        raise ValueError(f"segment index has {seg.size} entries for {x.shape[0]} rows")
    if seg.size == 0:
        return jnp.zeros((num,) + x.shape[1:], x.dtype)
    if seg.min() < 0 or seg.max() >= num:
        raise IndexError(f"static segment index out of range [0, {num}): {seg.min()} .. {seg.max()}")
    rr = runs(seg)
    if len(rr) > MAX_RUNS:
        return jax.ops.segment_sum(x, seg, num_segments=num)
    out = None
    for q0, rep, length, s0 in rr:
        y = x[q0 : q0 + rep * length]
        if rep > 1:
            y = y.reshape((length, rep) + x.shape[1:]).sum(1)
        y = jnp.pad(y, [(s0, num - s0 - length)] + [(0, 0)] * (x.ndim - 1))
        out = y if out is None else out + y
    return out
