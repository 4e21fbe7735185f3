"""A print as a schedule of physics substeps (moves, dwells, then the settle) run by one
`lax.scan` over a single traced substep, and the control-step API built on it (`step`, `dwell`,
`settle`, `print_path`).

The nozzle grips the newest end of the strand while it moves and extrudes. After the last move
it stops extruding; it may keep holding the tip for `release_s` seconds (0: it lets go at once,
up to the whole settle) before it lets go and the strand settles on its own. A dwell (at chosen
moves) keeps the nozzle still and holding without extruding."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fp_jax.sim.material import PLA
from fp_jax.sim.model import Filament
from fp_jax.sim.strand import FilamentState, _substep, safe_norm


@struct.dataclass
class Schedule:
    """K physics substeps to run: nozzle position at the end of each (points (K, 2), m), its
    length (dt (K,), s), and whether the nozzle extrudes and holds the newest end (bool (K,)).
    A whole print (moves, then the settle) is one schedule, so it runs as one `lax.scan` over a
    single traced substep: one compiled physics body per program, forward and backward."""

    points: jax.Array
    dt: jax.Array
    extruding: jax.Array
    hold: jax.Array


def move_schedule(sim: Filament, p0, command) -> Schedule:
    """The substeps of one control step from nozzle position p0 (m): a straight line to
    command[:2] (m) at speed command[2] (m/s, floored at 1e-6), lasting |dp| / v seconds split
    into `sim.cfg.substeps` equal substeps, extruding and holding."""
    command = jnp.asarray(command, jnp.float32)
    target, v = command[:2], jnp.maximum(command[2], 1e-6)
    ks = sim.cfg.substeps
    dt = safe_norm(target - p0) / v / ks
    fr = jnp.arange(1, ks + 1, dtype=jnp.float32) / ks
    on = jnp.ones(ks, bool)
    return Schedule(p0[None] + fr[:, None] * (target - p0)[None], jnp.full(ks, dt), on, on)


# a move whose duration is within this fraction of a multiple of dt_max takes that multiple's count
# (float32 rounding of the duration); shared with the C twin's `CFilament.move`
OWN_COUNT_ROUND_DOWN = 5e-5


def move_substeps(sim: Filament, p0, command) -> jax.Array:
    """Substeps one control step needs at its own duration |dp| / v: ceil(duration / dt_max),
    at least 1 and at most the static budget `sim.cfg.substeps` (int32; a longer move keeps the
    budget and reports `dt_exceeded`). A duration within 5e-5 of a multiple of dt_max rounds down
    (float32 rounding; the substep stays inside run_schedule's 1e-4 tolerance)."""
    command = jnp.asarray(command, jnp.float32)
    duration = safe_norm(command[:2] - jnp.asarray(p0, jnp.float32)) / jnp.maximum(command[2], 1e-6)
    k = jnp.ceil(duration / sim.cfg.dt_max * (1.0 - OWN_COUNT_ROUND_DOWN))
    return jnp.clip(k, 1, sim.cfg.substeps).astype(jnp.int32)


def own_move_schedule(sim: Filament, p0, command):
    """One control step at its own substep count k = `move_substeps`: (a schedule of the static
    budget `sim.cfg.substeps` rows whose first k split the move into equal substeps, the rest at
    the target with dt 0, and k). Run it with `run_schedule(..., count=k)`: only k substeps run,
    the same as `move_schedule` of a SimConfig with substeps = k."""
    command = jnp.asarray(command, jnp.float32)
    p0 = jnp.asarray(p0, jnp.float32)
    target, v = command[:2], jnp.maximum(command[2], 1e-6)
    k = move_substeps(sim, p0, command)
    kf = k.astype(jnp.float32)
    i = jnp.arange(1, sim.cfg.substeps + 1, dtype=jnp.float32)
    fr = jnp.where(i < kf, i / kf, 1.0)
    dt = jnp.where(i <= kf, safe_norm(target - p0) / v / kf, 0.0)
    on = jnp.ones(sim.cfg.substeps, bool)
    return Schedule(p0[None] + fr[:, None] * (target - p0)[None], dt, on, on), k


def _substeps(sim: Filament, duration, substeps: int | None) -> int:
    if substeps is not None:
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        return int(substeps)
    return max(1, int(np.ceil(float(duration) / sim.cfg.dt_max)))


def settle_schedule(sim: Filament, nozzle, duration: float, substeps: int | None = None,
                    release_s=0.0) -> Schedule:
    """End of print: extrusion stops and the nozzle (at `nozzle`, m) stays, holding the tip for
    the first `release_s` seconds (may be traced; 0: lets go at once, >= duration: holds
    throughout), for `duration` s (a static float unless `substeps` is given) in `substeps`
    equal substeps (default ceil(duration / dt_max))."""
    ks = _substeps(sim, duration, substeps)
    dt = jnp.full(ks, jnp.asarray(duration, jnp.float32) / ks)
    ends = jnp.arange(1, ks + 1, dtype=jnp.float32) * dt
    hold = ends <= jnp.asarray(release_s, jnp.float32) + 1e-6 * dt
    return Schedule(jnp.broadcast_to(jnp.asarray(nozzle, jnp.float32), (ks, 2)), dt, jnp.zeros(ks, bool), hold)


def dwell_schedule(sim: Filament, nozzle, duration, substeps: int | None = None) -> Schedule:
    """A dwell: the nozzle (at `nozzle`, m) stays still, holding the tip, not extruding, for
    `duration` s (may be traced when `substeps` is given) in equal substeps."""
    ks = _substeps(sim, duration, substeps)
    dt = jnp.full(ks, jnp.asarray(duration, jnp.float32) / ks)
    return Schedule(jnp.broadcast_to(jnp.asarray(nozzle, jnp.float32), (ks, 2)), dt, jnp.zeros(ks, bool),
                    jnp.ones(ks, bool))


def concat(*parts: Schedule) -> Schedule:
    """Schedules one after the other."""
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x, 0), *parts)


def path_schedule(sim: Filament, p0, commands, settle_s: float = 0.0, settle_substeps: int | None = None,
                  release_s=0.0, dwell_s=None, dwell_substeps: int = 0) -> Schedule:
    """The substeps of a sequence of commands (n, 3) from nozzle position p0 (m), each move
    starting where the previous one ends, each followed by a dwell of dwell_s[i] s (optional (n,)
    seconds, may be traced, in `dwell_substeps` substeps each; 0 s is no dwell), then `settle_s`
    seconds of settle (a static float) in `settle_substeps` substeps (default ceil(settle_s /
    dt_max)) with the tip held for its first `release_s` seconds."""
    commands = jnp.asarray(commands, jnp.float32)
    if commands.ndim != 2 or commands.shape[1] != 3:
        raise ValueError(f"commands must be (n, 3) rows of target x, z (m) and speed (m/s), got {commands.shape}")
    if (dwell_s is None) != (dwell_substeps == 0):
        raise ValueError("dwell_s (n,) seconds and dwell_substeps >= 1 go together")
    p0 = jnp.asarray(p0, jnp.float32)
    parts = []
    if commands.shape[0]:
        starts = jnp.concatenate([p0[None], commands[:-1, :2]], 0)
        moves = jax.vmap(lambda a, c: move_schedule(sim, a, c))(starts, commands)
        if dwell_s is not None:
            dwell_s = jnp.broadcast_to(jnp.asarray(dwell_s, jnp.float32), commands.shape[:1])
            dwells = jax.vmap(lambda c, t: dwell_schedule(sim, c[:2], t, dwell_substeps))(commands, dwell_s)
            moves = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b], 1), moves, dwells)
        parts.append(jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), moves))
    if settle_s > 0:
        end = commands[-1, :2] if commands.shape[0] else p0
        parts.append(settle_schedule(sim, end, settle_s, settle_substeps, release_s))
    if not parts:
        return Schedule(jnp.zeros((0, 2)), jnp.zeros(0), jnp.zeros(0, bool), jnp.zeros(0, bool))
    return concat(*parts)


LOOPS = ("scan", "while")


def run_schedule(sim: Filament, pla: PLA, state: FilamentState, schedule: Schedule, observe=None,
                 count=None, loop: str = "scan", dt_max: float | None = None, active=None):
    """Run the substeps of `schedule` with one `lax.scan`. Sets `dt_exceeded` when any substep
    is longer than dt_max (s; default `sim.cfg.dt_max`). Returns the state, and `observe(state)`
    after every substep (stacked on a leading axis of length K) when `observe` is given (else None).

    `count` (int, may be traced): run only the first `count` substeps (the rest leave the state
    as it is), with `loop` (static) "scan": a scan over all K rows whose rows past `count` are a
    `lax.cond` no-op (reverse-differentiable; unbatched they cost nothing, under `vmap` every row
    is computed), or "while": a `lax.while_loop` of `count` substeps (forward and forward-mode
    only; under `vmap` it runs to the batch's largest count, no observe). `active` (bool (K,), may be
    traced; scan only, not with `count`): run just the rows where it is True (the rest are no-ops)."""
    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {LOOPS}, got {loop!r}")
    too_long = jnp.any(schedule.dt > (sim.cfg.dt_max if dt_max is None else dt_max) * 1.0001)

    def sub(s, x):
        return _substep(sim, pla, s, x.points, x.dt, x.extruding, x.hold)

    if active is not None:
        if count is not None or loop != "scan":
            raise ValueError('run_schedule: `active` goes with loop="scan" and no count')
        count = jnp.int32(schedule.dt.shape[0])
    if count is None:
        def body(s, x):
            s = sub(s, x)
            return s, None if observe is None else observe(s)

        state, trace = jax.lax.scan(body, state, schedule)
    elif loop == "scan":
        def body(s, ix):
            i, x = ix
            on = i < count if active is None else active[i]
            s = jax.lax.cond(on, sub, lambda s, x: s, s, x)
            return s, None if observe is None else observe(s)

        state, trace = jax.lax.scan(body, state, (jnp.arange(schedule.dt.shape[0]), schedule))
    else:
        if observe is not None:
            raise ValueError('run_schedule: loop="while" has no per-substep observe (use loop="scan")')
        k = jnp.minimum(jnp.asarray(count, jnp.int32), schedule.dt.shape[0])

        def body(c):
            i, s = c
            return i + 1, sub(s, jax.tree_util.tree_map(lambda a: a[i], schedule))

        state, trace = jax.lax.while_loop(lambda c: c[0] < k, body, (jnp.int32(0), state))[1], None
    return state.replace(dt_exceeded=state.dt_exceeded | too_long), trace


def run_parts(sim: Filament, pla: PLA, state: FilamentState, parts) -> FilamentState:
    """Several schedules back to back in ONE `lax.while_loop`, so the substep is compiled once
    for all of them: `parts` is a sequence of (schedule, count, dt_max) with `count` (int, may be
    traced) the rows of that schedule to run (clipped to its length) and dt_max (s, None: the
    model's) its `dt_exceeded` limit. The same substeps as `run_schedule(..., count, "while")` of
    each part in turn (forward and forward-mode only; under `vmap` it runs to the batch's largest
    total)."""
    if not parts:
        return state
    counts = jnp.stack([jnp.minimum(jnp.asarray(c, jnp.int32), s.dt.shape[0]) for s, c, _ in parts])
    ends = jnp.cumsum(counts)
    starts = ends - counts
    too_long = jnp.any(jnp.stack([jnp.any(s.dt > (sim.cfg.dt_max if m is None else m) * 1.0001)
                                  for s, _, m in parts]))

    def row(i):
        x = None
        for p, (sched, _, _) in enumerate(parts):
            j = jnp.clip(i - starts[p], 0, sched.dt.shape[0] - 1)
            xp = jax.tree_util.tree_map(lambda a: a[j], sched)
            x = xp if x is None else jax.tree_util.tree_map(lambda a, b: jnp.where(i >= starts[p], b, a), x, xp)
        return x

    def body(c):
        i, s = c
        x = row(i)
        return i + 1, _substep(sim, pla, s, x.points, x.dt, x.extruding, x.hold)

    state = jax.lax.while_loop(lambda c: c[0] < ends[-1], body, (jnp.int32(0), state))[1]
    return state.replace(dt_exceeded=state.dt_exceeded | too_long)


def step(sim: Filament, pla: PLA, state: FilamentState, command) -> FilamentState:
    """One control step: the nozzle moves in a straight line to command[:2] (m) at speed
    command[2] (m/s) while extruding at pla.extrusion_speed; the step lasts |dp| / v seconds
    split into `substeps` equal substeps. Commands must already be inside the workspace and
    speed limits (the env clips and reports clipping); v is floored at 1e-6 m/s here.
    """
    return run_schedule(sim, pla, state, move_schedule(sim, state.nozzle, command))[0]


def move(sim: Filament, pla: PLA, state: FilamentState, command, loop: str = "while") -> FilamentState:
    """`step` at the move's own substep count (`move_substeps`: the fewest substeps <= dt_max,
    within the budget `sim.cfg.substeps`), so a short or fast move pays only for its own
    duration. `loop` (static): "while" (forward only) or "scan" (reverse-differentiable); see
    `run_schedule`."""
    sched, k = own_move_schedule(sim, state.nozzle, command)
    return run_schedule(sim, pla, state, sched, count=k, loop=loop)[0]


def dwell(sim: Filament, pla: PLA, state: FilamentState, duration: float, substeps: int | None = None):
    """The nozzle stays still for `duration` s holding the tip, without extruding."""
    return run_schedule(sim, pla, state, dwell_schedule(sim, state.nozzle, duration, substeps))[0]


def settle(sim: Filament, pla: PLA, state: FilamentState, duration: float, substeps: int | None = None,
           release_s=0.0):
    """End of print: extrusion stops, the nozzle holds the tip for `release_s` s, then lets go;
    the strand cools for `duration` s in all (a static float). Substeps default to
    ceil(duration / dt_max)."""
    return run_schedule(sim, pla, state, settle_schedule(sim, state.nozzle, duration, substeps, release_s))[0]


def print_path(sim: Filament, pla: PLA, state: FilamentState, commands, settle_s: float = 0.0,
               settle_substeps: int | None = None, release_s=0.0):
    """Run a whole sequence of commands (n, 3), then settle `settle_s` s (static) in
    `settle_substeps` substeps with the tip held for `release_s` s, as one schedule (one scan
    over all substeps; each move starts at the previous command's target). Returns the state."""
    sched = path_schedule(sim, state.nozzle, commands, settle_s, settle_substeps, release_s)
    return run_schedule(sim, pla, state, sched)[0]
