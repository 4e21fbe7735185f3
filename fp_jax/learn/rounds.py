"""Many learners on many hidden plants at once: every round, every (learner, plant, seed, slot)
prints once, all in one vmapped print program per env, and then every learner updates from its
own prints (`fp_jax.learn.learners.Learner`).

The learners only ever see their own `PrintRecord`s' camera-side fields (the update functions are
the learners'); the evaluation reads the ground truth of the same records. A learner with a
`greedy` policy also has that policy printed every round (the noise-free learned policy after k
prints, for the evaluation only: its prints are not given to the learner).

Three programs per env, whatever the number of learners: the batched print, the gather of all
policies and the scatter of all updates.
"""

from __future__ import annotations

import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax.jax_setup import OPTIMIZED
from fp_jax.learn.learners import Learner, policy_fn
from fp_jax.task import rollout

METRICS = ("dev_mean_m", "dev_max_m", "reward_mean", "reward_final", "diverged")


def record_metrics(rec) -> dict:
    """The evaluation's numbers of a (batched) PrintRecord: settled deviation (ground truth), Eq.
    12's average and settled final-step value (0 for a diverged print, as the env scores it)."""
    return {"dev_mean_m": rec.dev_mean_m, "dev_max_m": rec.dev_max_m, "reward_mean": jnp.mean(rec.corr, -1),
            "reward_final": rec.corr[..., -1], "diverged": rec.diverged}


def _finite_median(x) -> float:
    """Median of the finite values of x (NaN where none: every print failed)."""
    x = np.asarray(x, np.float64)
    return float(np.median(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def _slots(lrn: Learner) -> int:
    return lrn.width + (1 if lrn.greedy is not None else 0)


def make_round(env, learners: dict[str, Learner], seeds: dict[str, int]):
    """(init, gather, printer, scatter) jitted programs for `learners` (name -> Learner) with
    `seeds[name]` independent copies per plant; `printer(nominal, plas, pp)` prints the task's
    params `nominal` with each plant's material and process parameters `plas` (a `sim.PLA` with a
    leading plant axis)."""
    names = list(learners)
    fn = policy_fn(env)

    def init(keys):  # keys (P, 2) -> carries
        out = {}
        for i, name in enumerate(names):
            ks = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, i), seeds[name]))(keys)
            out[name] = jax.vmap(jax.vmap(learners[name].init))(ks)
        return out

    def gather(carries):  # -> PolicyParams (P, M, ...)
        parts = []
        for name in names:
            lrn = learners[name]
            pp = jax.vmap(jax.vmap(lrn.next_print))(carries[name])  # (P, S, W, ...)
            if lrn.greedy is not None:
                g = jax.vmap(jax.vmap(lrn.greedy))(carries[name])
                pp = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[:, :, None]], 2), pp, g)
            parts.append(jax.tree_util.tree_map(lambda x: x.reshape((x.shape[0], -1) + x.shape[3:]), pp))
        return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, 1), *parts)

    def printer(nominal, plas, pp):
        def one(pla, q):
            return rollout.print_record(env, nominal.replace(pla=pla), lambda s: fn(q, s))

        return jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, 0))(plas, pp)

    def split(recs):  # (P, M, ...) -> name -> (P, S, slots, ...)
        out, i = {}, 0
        for name in names:
            m = seeds[name] * _slots(learners[name])
            out[name] = jax.tree_util.tree_map(
                lambda x: x[:, i:i + m].reshape((x.shape[0], seeds[name], _slots(learners[name])) + x.shape[2:]), recs)
            i += m
        return out

    def scatter(carries, recs, key):
        parts = split(recs)
        new, metrics = {}, {}
        for i, name in enumerate(names):
            lrn = learners[name]
            r = parts[name]
            own = jax.tree_util.tree_map(lambda x: x[:, :, :lrn.width], r)
            P, S = seeds_shape = jax.tree_util.tree_leaves(own)[0].shape[:2]
            ks = jax.random.split(jax.random.fold_in(key, i), P * S).reshape(seeds_shape + (-1,))
            new[name] = jax.vmap(jax.vmap(lrn.update))(carries[name], own, ks)
            metrics[name] = record_metrics(r)
        return new, metrics

    # the prints are the run-heavy program: XLA's default backend level even in a process that
    # lowers it (the test suite: 18 s a round at level 0 against 2-3 s at 3 on a 2-core CPU)
    return jax.jit(init), jax.jit(gather), jax.jit(printer, compiler_options=OPTIMIZED), jax.jit(scatter)


def run_rounds(env, nominal, plas, learners: dict[str, Learner], seeds: dict[str, int], n_prints: int,
               key: jax.Array, log: Callable[[str], None] = print, tag: str = "") -> dict:
    """n_prints rounds on the hidden plants: the task's params `nominal` with the plants'
    `plas` (`sim.PLA` with a leading plant axis P; e.g. `fp_jax.sim.plants.to_pla` of each).

    Returns name -> {metric: (n_prints, P, S, W) host arrays} (`METRICS`; deviations in metres),
    with "greedy_<metric>" (n_prints, P, S) for learners with a greedy policy: entry k is the
    noise-free policy after k + 1 prints (one extra round prints it after the last), and "wall_s"
    (per round)."""
    for name in learners:
        if seeds.get(name, 0) < 1:
            raise ValueError(f"learner {name!r} needs seeds >= 1, got {seeds.get(name)}")
    P = jax.tree_util.tree_leaves(plas)[0].shape[0]
    init, gather, printer, scatter = make_round(env, learners, seeds)
    # committed like the updates' outputs, so the gather compiles once (an uncommitted input
    # is another cache entry)
    carries = jax.device_put(init(jax.random.split(key, P)), jax.devices()[0])
    hist = {name: [] for name in learners}
    walls = []
    extra = int(any(lrn.greedy is not None for lrn in learners.values()))
    for k in range(n_prints + extra):
        t0 = time.time()
        pp = gather(carries)
        recs = printer(nominal, plas, pp)
        carries, m = scatter(carries, recs, jax.random.fold_in(key, 1000 + k))
        m = jax.device_get(m)
        walls.append(time.time() - t0)
        for name in learners:
            hist[name].append(m[name])
        best = {n: _finite_median(np.where(m[n]["diverged"][:, :, 0], np.nan, m[n]["dev_mean_m"][:, :, 0])) * 1e3
                for n in learners}
        log(f"[{tag}] print {k + 1}/{n_prints + extra} ({walls[-1]:.0f} s): median settled deviation (mm) "
            + ", ".join(f"{n} {v:.2f}" for n, v in best.items()))
    out = {}
    for name, lrn in learners.items():
        stack = {key_: np.stack([h[key_] for h in hist[name]]) for key_ in METRICS}  # (K, P, S, slots)
        res = {key_: v[:n_prints, ..., :lrn.width] for key_, v in stack.items()}
        if lrn.greedy is not None:
            res |= {f"greedy_{key_}": v[1:n_prints + 1, ..., lrn.width] for key_, v in stack.items()}
        out[name] = res
    out["wall_s"] = walls
    return out
