"""One scoring path and one rollout for the printing task, shared by the simulated env, the
experiments, ILC, the benchmarks and the hardware loop.

Scoring: what the learner sees and is rewarded with at step t comes from a state vector s_t
(1-based centre column per image row, 0 = empty). The camera path (`camera_observe`: OpenCV's
state of a frame) and the simulated path (`strand_observe`: the soft rasteriser's state of the
simulated strand) call the same `observation` and `score` (Eq. 12 of the state's centring curve
against H_t, `fp_jax.task.reward`), and `step_reward` weights the settled last step alike.

`clip_action(env, params, nozzle, t, action)`: the env's action limits, from the nozzle's
position, for the env and the rig alike.

`rollout(env, params, policy)`: one print as one `lax.scan`, the policy a function of the env
state (`feedforward_policy`, `plan_policy`, `offset_policy`, or a learner's, e.g.
`fp_jax.learn.train.greedy_policy`); `settled_deviation` is the printed strand's distance from
the desired curve (simulator ground truth, metres).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from fp_jax import sim
from fp_jax.perception import raster, trace
from fp_jax.perception.vision import visible_rows
from fp_jax.task import curves
from fp_jax.task.reward import rows_from_state, state_reward


@struct.dataclass
class Trajectory:
    """Per-step record of a rollout (leading axis: the env's n_steps)."""

    corr: jax.Array  # (L,) Eq. 12 of each step's image (unweighted; the paper's metric)
    reward: jax.Array  # (L,) the env's training reward (settled last step weighted)
    action: jax.Array  # (L, 3) applied action after the clip: x, z (m), v (m/s)
    clipped: jax.Array  # (L, 3) bool, which components the clip changed
    diverged: jax.Array  # (L,) bool, the simulation diverged or the strand tore
    state: jax.Array  # (L, H) the state vector after each move (the last one after the settle)


@struct.dataclass
class PrintRecord:
    """What one print leaves behind: what a camera-side method may use (states, actions, Eq. 12)
    and the simulator's ground truth that an evaluation scores it by (never for the method)."""

    states: jax.Array  # (L, H) state vectors after each move; states[-1] is the settled strand's
    actions: jax.Array  # (L, 3) applied actions
    corr: jax.Array  # (L,) Eq. 12 per step
    diverged: jax.Array  # () any step diverged
    trace_px: jax.Array  # (K, 2) the settled strand's 2-D reading (`settled_trace`), pixels
    trace_valid: jax.Array  # (K,) its valid points (a prefix)
    dev_mean_m: jax.Array  # () ground truth: mean distance of the settled strand from the curve, m
    dev_max_m: jax.Array  # () ground truth: its max, m
    nodes: jax.Array  # (N+1, 2) ground truth: the settled centre line, m
    mask: jax.Array  # (N,) its extruded segments


# --------------------------------------------------------------------------- scoring


def observation(params, state_vec, t) -> jax.Array:
    """The augmented state s_bar_t = (s_t, s_r,t) / image height (Sec. III), (2H,)."""
    s = jnp.asarray(state_vec, jnp.float32)
    return jnp.concatenate([s, params.ref_state[t]]) / params.camera.height


def score(params, centre_px, row_weight, t) -> jax.Array:
    """Eq. 12 at step t: the centring curve of a state (centre column (H,), 0-based pixels, and
    row weight (H,)) against the reference image H_t."""
    return state_reward(centre_px, row_weight, params.ref_image[t])


def seen_rows(params, centre_px, row_weight, tip_xz):
    """(centre, weight) with the rows the camera cannot see near the nozzle tip (x, z) m and
    the bed removed (`fp_jax.perception.vision.visible_rows`), as the camera path removes them."""
    half_width_px = params.pla.nozzle_radius * params.camera.px_per_m
    return centre_px, row_weight * visible_rows(params.camera, tip_xz, centre_px, half_width_px)


def step_reward(params, corr, last) -> jax.Array:
    """The training reward of a step from its Eq. 12 value: `params.final_weight` x corr for
    the last, settled step (where the sag shows), corr otherwise."""
    return jnp.where(last, params.final_weight * corr, corr)


def camera_observe(params, state_vec, t):
    """(observation, Eq. 12) of a camera state vector (the OpenCV path's, hardware loop)."""
    centre, weight = rows_from_state(state_vec)
    return observation(params, state_vec, t), score(params, centre, weight, t)


def strand_observe(params, strand: sim.FilamentState, t):
    """(observation, Eq. 12, centre-line nodes (N+1, 2) m, state (H,)) of a simulated strand,
    through the differentiable rasteriser, on the rows the camera path would see (`seen_rows`)."""
    nodes = sim.centre_line(params.sim, strand)
    img = raster.render(nodes, strand.radius, strand.active, params.camera)
    centre, weight = seen_rows(params, img.centre, img.row_weight, strand.nozzle)
    state = weight * (centre + 1.0)
    return observation(params, state, t), score(params, centre, weight, t), nodes, state


# --------------------------------------------------------------------------- actions


def feedforward_action(env, params, t) -> jax.Array:
    """a_r,t (Eq. 10) of move t (clamped to the last move)."""
    return params.feedforward[jnp.minimum(t, env.n_steps - 1)]


def clip_action(env, params, nozzle, t, action):
    """Clip an action [x, z (m), v (m/s)] from nozzle position `nozzle` (2,) m at move t to the
    env's workspace box, its longest step and [v_min_frac, v_max_frac] * ve. Returns (action,
    clipped flags (3,)). A non-finite action (a diverged policy) becomes the feedforward action
    and is flagged.

    The nozzle tip also stays one strand diameter above the bed surface (z >= bed + 2 r): lower,
    it would press the strand it lays into the bed (the contact and the strand's constraints
    then fight until the simulation diverges)."""
    ws = env.workspace
    a = jnp.asarray(action, jnp.float32)
    p0 = jnp.asarray(nozzle, jnp.float32)
    r = params.pla.nozzle_radius
    cfg_bed = params.sim.cfg.bed_z
    bed_surface = -r if cfg_bed is None else cfg_bed
    lo = jnp.stack([jnp.float32(ws.x_min_m), jnp.maximum(jnp.float32(ws.z_min_m), bed_surface + 2.0 * r)])
    hi = jnp.array([ws.x_max_m, ws.z_max_m], jnp.float32)
    p = jnp.clip(a[:2], lo, hi)
    d = p - p0
    dist = sim.safe_norm(d)
    lmax = env.step_length_max
    p = jnp.where(dist > lmax, p0 + d * (lmax / dist), p)
    v = jnp.clip(a[2], env.v_min_frac * env.ve, env.v_max_frac * env.ve)
    clipped = jnp.concatenate([p != a[:2], (v != a[2])[None]])
    bad = ~jnp.isfinite(a)
    out = jnp.where(bad, feedforward_action(env, params, t), jnp.concatenate([p, v[None]]))
    return out, clipped | bad


# --------------------------------------------------------------------------- policies


def feedforward_policy(env) -> Callable:
    """a_t = a_r,t: the conventional print."""
    return env.feedforward


def plan_policy(env, corrections) -> Callable:
    """An open-loop plan of normalised corrections c (n_steps, 3): a_t = a_r,t + scale * c_t."""
    corrections = jnp.asarray(corrections, jnp.float32)
    return lambda s: env.feedforward(s) + env.action_scale * corrections[s.t]


def offset_policy(env, offsets, speed_factor=1.0) -> Callable:
    """Feedforward targets moved by `offsets` (n_steps, 2) m, speed scaled by `speed_factor`."""
    offsets = jnp.asarray(offsets, jnp.float32)

    def policy(s):
        a = env.feedforward(s)
        return jnp.concatenate([a[:2] + offsets[s.t], a[2:] * speed_factor])

    return policy


# --------------------------------------------------------------------------- rollout


def rollout(env, params, policy: Callable, key: jax.Array | None = None):
    """One print of `env`'s task with `policy(env_state) -> action`: (final env state,
    `Trajectory`). Jittable and vmappable; the final state's info holds the settled strand."""
    key = jax.random.PRNGKey(0) if key is None else key

    def body(s, _):
        s2 = env.step(s, policy(s))
        i = s2.info
        return s2, Trajectory(corr=i["corr"], reward=jnp.asarray(s2.reward, jnp.float32), action=i["action"],
                              clipped=i["clipped"], diverged=i["diverged"], state=i.get("state", jnp.zeros(0)))

    return jax.lax.scan(body, env.reset(key, params), None, length=env.episode_length)


def settled_trace(params, state) -> trace.Trace:
    """The 2-D reading of the strand in an env State (`fp_jax.perception.trace`): the
    rasteriser's occupancy on the pixels the camera path keeps, traced from the bed point P_0
    outward (the camera-side reading of a fold, which the one-column-per-row state misses)."""
    img = raster.render(state.info["nodes"], state.info["radius"], state.info["mask"], params.camera)
    return trace.trace_strand(img.occupancy, params.camera, params.points[0], state.strand.nozzle)


def print_record(env, params, policy: Callable, key: jax.Array | None = None) -> PrintRecord:
    """One print with `policy` as a `PrintRecord` (jittable, vmappable)."""
    s, tr = rollout(env, params, policy, key)
    dev_mean, dev_max = settled_deviation(env, s)
    tr2 = settled_trace(params, s)
    return PrintRecord(states=tr.state, actions=tr.action, corr=tr.corr, diverged=jnp.any(tr.diverged),
                       trace_px=tr2.points_px, trace_valid=tr2.valid & ~jnp.any(tr.diverged),
                       dev_mean_m=dev_mean, dev_max_m=dev_max, nodes=s.info["nodes"], mask=s.info["mask"])


def settled_deviation(env, state):
    """(mean, max) distance in metres of the strand's centre-line nodes in `state` (an env
    State, e.g. a rollout's final one) from the desired curve (simulator ground truth)."""
    return info_deviation(env, state.info)


def info_deviation(env, info):
    """`settled_deviation` from an env State's `info` (its "nodes" and "mask")."""
    poly = curves.dense_polyline(env.curve)
    d = curves.distance_to_polyline(info["nodes"][1:], poly)
    m = info["mask"]
    return jnp.sum(jnp.where(m, d, 0.0)) / jnp.maximum(jnp.sum(m), 1), jnp.max(jnp.where(m, d, 0.0))
