"""A print of the task in the strand model, for identification and planning: the same physics as
the env's (`fp_jax.sim.run_schedule` on the env's `Filament`), with its substeps placed so that
the result is a smooth function of the moves and of the plant.

Why not the env's schedule: the env splits every move into equal substeps, and the strand emits
a segment at the first substep end where the nozzle has travelled one segment length l since the
last emission. Where that happens moves with every target and speed, so the emission times and
the joints jump by up to a substep as a plan changes, and a print is a fine staircase in the
plan: its derivative is that of the steps, not of the trend (on the leaning line, the
reverse-mode derivative of the settled shape was 50x its central difference). Here substep ends
lie on a fixed grid in arc length along the nozzle path, of spacing

    ds = l / m,  m = ceil(l / (v_min dt_max)),

shifted by half a substep up to the first emission:

    s_j = (j - 1/2) ds  for j = 1 .. m + 1,   s_j = (j - 1) ds  after it,

merged with the move ends (the path's vertices, so no substep cuts a corner and the nozzle's
travel adds up to the arc length exactly). The first segment (placed from the bed point) is
emitted at s = l + ds/2; each later one is cut at exactly l, the travel past it staying in the
bead, so every later threshold lies half a substep before a grid point, whatever the plan, and
each emission happens m grid substeps after the previous one (a move end that falls within half
a substep past a threshold emits there instead; the segment is l long all the same). The
timings are smooth in the plan. The substep count is static: `Model.path_max_m` bounds the path,
and grid points beyond the path's end are zero-length substeps (dt = 0, no travel, no
extrusion: no-ops). The settle follows as in the env: its substeps at the env's settle dt (a
collapsing strand's settled shape moves by millimetres with the settle's dt), after zero-length
substeps that round the settle up to whole chunks.

The print is run as a scan over chunks of `chunk` substeps, each under `jax.checkpoint`, so
reverse mode stores one strand state per chunk and recomputes a chunk at a time.

Units: metres, seconds, m/s.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fp_jax import sim
from fp_jax.perception import raster
from fp_jax.task import rollout


@dataclasses.dataclass(frozen=True)
class Model:
    """Static sizes of a model print of one task (hashable).

    ds_m: grid spacing in arc length (m), l / m; substeps_per_segment: m; n_grid: grid
    points (path substeps besides the n_steps move ends); settle_substeps: substeps of the settle
    of settle_s seconds (the env's count); chunk: substeps per checkpointed chunk (n_grid +
    n_steps and settle_rows are multiples of it); release_s: how long the nozzle holds the tip
    into the settle where the params do not say (`EnvParams.release_s` does)."""

    n_steps: int
    ds_m: float
    substeps_per_segment: int
    n_grid: int
    settle_s: float
    settle_substeps: int
    chunk: int
    release_s: float = 0.0

    @property
    def path_max_m(self) -> float:
        """The longest nozzle path (m) the grid covers (its last point)."""
        return (self.n_grid - 1) * self.ds_m

    @property
    def n_path(self) -> int:
        return self.n_grid + self.n_steps

    @property
    def settle_rows(self) -> int:
        """Rows of the settle in the schedule: settle_substeps rounded up to whole chunks (the
        first rows zero-length)."""
        return self.chunk * -(-self.settle_substeps // self.chunk)


def make_model(env, path_max_m: float, chunk: int = 64) -> Model:
    """The `Model` of `env`'s task for nozzle paths up to `path_max_m` metres (host side).
    ds keeps every substep at or below the env's dt_max at the slowest speed it allows."""
    if not (math.isfinite(path_max_m) and path_max_m > 0):
        raise ValueError(f"path_max_m must be a finite length > 0 m, got {path_max_m}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 substep, got {chunk}")
    seg = env.segment_length
    m = int(math.ceil(seg / (env.v_min_frac * env.ve * env.dt_max) * (1.0 - 1e-9)))
    ds = seg / m
    n_path = int(math.ceil(path_max_m / ds)) + 1 + env.n_steps
    n_path = chunk * int(math.ceil(n_path / chunk))
    # the settle in the env's substeps (the released strand only droops and cools)
    ks = int(env.settle_substeps)
    return Model(n_steps=env.n_steps, ds_m=ds, substeps_per_segment=m, n_grid=n_path - env.n_steps,
                 settle_s=float(env.settle_s), settle_substeps=ks, chunk=chunk,
                 release_s=float(getattr(env, "release_s", 0.0)))


def path_length(start, actions) -> jax.Array:
    """Length (m) of the nozzle path from `start` (2,) through the targets of `actions` (n, 3)."""
    pts = jnp.concatenate([jnp.asarray(start, jnp.float32)[None], jnp.asarray(actions, jnp.float32)[:, :2]], 0)
    return jnp.sum(sim.safe_norm(pts[1:] - pts[:-1]))


def path_schedule(model: Model, start, actions) -> tuple[sim.Schedule, jax.Array]:
    """The event-aligned substeps of the moves (module docstring) from `start` (2,) m through
    `actions` (n, 3) [x, z, v]: (schedule of n_path substeps, index (n,) of the substep that
    ends at each move's target). Paths longer than `model.path_max_m` are cut there (the caller
    checks `path_length`)."""
    a = jnp.asarray(actions, jnp.float32)
    if a.shape != (model.n_steps, 3):
        raise ValueError(f"actions must be ({model.n_steps}, 3) rows of x, z (m), v (m/s), got {a.shape}")
    pts = jnp.concatenate([jnp.asarray(start, jnp.float32)[None], a[:, :2]], 0)
    seg = sim.safe_norm(pts[1:] - pts[:-1])
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])  # (n+1,) arc length at each vertex
    total = jnp.minimum(cum[-1], model.path_max_m)
    j = jnp.arange(1, model.n_grid + 1)
    grid = ((j - 1).astype(jnp.float32) + jnp.where(j <= model.substeps_per_segment + 1, 0.5, 0.0)) * model.ds_m
    s = jnp.sort(jnp.concatenate([jnp.minimum(grid, total), jnp.minimum(cum[1:], total)]))
    s_prev = jnp.concatenate([jnp.zeros(1), s[:-1]])
    n = model.n_steps
    seg_of = lambda x: jnp.clip(jnp.searchsorted(cum, x, side="right") - 1, 0, n - 1)  # noqa: E731
    i = seg_of(s)
    frac = (s - cum[i]) / jnp.maximum(seg[i], 1e-12)
    points = pts[i] + frac[:, None] * (pts[i + 1] - pts[i])
    dt = (s - s_prev) / jnp.maximum(a[seg_of(0.5 * (s + s_prev)), 2], 1e-6)
    on = jnp.ones(s.shape[0], bool)
    ends = jnp.clip(jnp.searchsorted(s, jnp.minimum(cum[1:], total), side="left"), 0, s.shape[0] - 1)
    return sim.Schedule(points, dt, on, on), ends


@struct.dataclass
class Frames:
    """The strand after each move (leading axis n_steps; the last entry after the settle)."""

    nodes: jax.Array  # (L, N+1, 2) m, centre line
    radius: jax.Array  # (L, N) m
    mask: jax.Array  # (L, N) bool, extruded segments
    tip: jax.Array  # (L, 2) m, nozzle tip


def _run_chunks(model: Model, fil, pla, state, schedule: sim.Schedule, observe=None):
    """`sim.run_schedule` over `schedule` in checkpointed chunks of `model.chunk` substeps."""
    c = model.chunk
    chunks = jax.tree_util.tree_map(lambda x: x.reshape((-1, c) + x.shape[1:]), schedule)

    @jax.checkpoint
    def body(s, part):
        return sim.run_schedule(fil, pla, s, part, observe)

    state, trace = jax.lax.scan(body, state, chunks)
    if trace is not None:
        trace = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), trace)
    return state, trace


def simulate(model: Model, params, pla: sim.PLA, actions, frames: bool = False, settle: bool = True):
    """A model print of `actions` (n, 3) on plant `pla` with the env's strand (`params.sim`),
    from the task's start point, moves then (with `settle`) the settle: (final FilamentState,
    `Frames` or None). With `frames`, the strand after every move is kept, as the camera sees it
    after moves 1 .. n-1 and after the settle (n entries; without `settle`, the n-1 in-print
    ones). Jittable, vmappable, differentiable in `actions` and `pla`."""
    fil = params.sim
    start = params.points[0]
    actions = jnp.asarray(actions, jnp.float32)
    state = sim.init(fil, pla, start)
    sched, ends = path_schedule(model, start, actions)
    observe = None
    if frames:
        observe = lambda st: (sim.centre_line(fil, st), st.radius, st.active)  # noqa: E731
    if settle:  # one scan over moves and settle: one compiled substep body
        end = actions[-1, :2]
        pad = model.settle_rows - model.settle_substeps  # a dwell of 0 s in these rows: whole chunks
        rest = [sim.dwell_schedule(fil, end, 0.0, pad)] if pad else []
        sched = sim.concat(sched, *rest, sim.settle_schedule(fil, end, model.settle_s, model.settle_substeps,
                                                             release_s=getattr(params, "release_s", model.release_s)))
    state, trace = _run_chunks(model, fil, pla, state, sched, observe)
    if not frames:
        return state, None
    nodes, radius, mask = jax.tree_util.tree_map(lambda x: x[ends[:-1]], trace)
    out = Frames(nodes=nodes, radius=radius, mask=mask, tip=actions[:-1, :2])
    if settle:
        last = Frames(nodes=sim.centre_line(fil, state)[None], radius=state.radius[None], mask=state.active[None],
                      tip=actions[-1:, :2])
        out = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b], 0), out, last)
    return state, out


def camera_state(params, nodes, radius, mask, tip):
    """(state (H,), centre (H,) 0-based px, row weight (H,)) of a strand as the env's camera path
    sees it (`fp_jax.task.rollout.strand_observe`: the soft rasteriser on the visible rows)."""
    img = raster.render(nodes, radius, mask, params.camera)
    centre, weight = rollout.seen_rows(params, img.centre, img.row_weight, tip)
    return weight * (centre + 1.0), centre, weight


def frame_states(params, frames: Frames):
    """(L, H) camera states of `Frames` (as `PrintRecord.states`), with centres and weights."""
    return jax.vmap(lambda n, r, m, t: camera_state(params, n, r, m, t))(frames.nodes, frames.radius, frames.mask,
                                                                          frames.tip)


def settled_shape(params, state):
    """(nodes (N+1, 2) m, mask (N,)) of a simulated strand."""
    return sim.centre_line(params.sim, state), state.active


def check_path(model: Model, start, actions) -> float:
    """Host-side: the path length (m) of `actions`; ValueError when the model's grid is too short."""
    length = float(path_length(start, actions))
    if not np.isfinite(length) or length > model.path_max_m:
        raise ValueError(f"the nozzle path is {length * 1e3:.1f} mm, longer than the model's grid "
                         f"({model.path_max_m * 1e3:.1f} mm): make the model with a larger path_max_m")
    return length
