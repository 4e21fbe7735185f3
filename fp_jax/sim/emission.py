"""Extrusion, emission and release of one substep of the strand (`fp_jax.sim.strand`).

The bead is the material extruded since the last emitted segment: mass `mass_pending`, length the
nozzle travel `path_since_emit`, mean temperature `pending_temperature` (lumped: it cools like a
segment and mixes with the melt flowing in at t_extrude, which is the exact mass-weighted mean of
its parcels' Newton cooling) and mean extrusion time `pending_time`. While the nozzle grips the
strand the bead is the end of the newest body, up to the nozzle tip: the body (whose frame sits at
its segment's start) grows at its end, its material stays where it was laid.

Every segment length l of nozzle travel the bead becomes a segment:
- gripped: a segment of exactly l is cut off the newest body's end, along that body's axis,
  moving with the body's material there; no stress at birth. The travel past l (at most one
  substep's) stays in the bead, so the segments and their count do not depend on dt;
- not gripped (the first segment, or after a release): placed from the strand's end (or the bed
  point) towards the nozzle, at rest, and gripped from then on.
When the nozzle lets go, the bead joins the newest segment (mass, length, mixed temperature).
"""

from __future__ import annotations

import jax.numpy as jnp

from fp_jax.sim.material import PLA
from fp_jax.sim.model import Filament


def _mix(m_a, x_a, m_b, x_b):
    """Mass-weighted mean of x_a (mass m_a) and x_b (mass m_b); x_b where both masses are 0."""
    total = m_a + m_b
    return jnp.where(total > 0, (m_a * x_a + m_b * x_b) / jnp.where(total > 0, total, 1.0), x_b)


def emit_and_release(sim: Filament, pla: PLA, state, p_new, dt, extruding, hold):
    """Extrude into the bead, emit a segment when due, merge the bead on release. Returns (state,
    new (N,) bool: the segment emitted now, holding: the nozzle grips the newest end after this
    substep). The grip point `hold_point` is the nozzle tip p_new (m)."""
    from fp_jax.sim.strand import _newton, _poses, _wrap, body_lengths, safe_norm, segment_lengths

    cfg = sim.cfg
    n, l = cfg.n_segments, cfg.segment_length
    idx = jnp.arange(n)
    rho = pla.density
    gripped = state.holding & (state.n_active > 0)

    # --- the bead: cools, then takes in the melt extruded during dt
    travel = safe_norm(p_new - state.nozzle)
    dm = jnp.where(extruding, rho * pla.nozzle_area * pla.extrusion_speed * dt, 0.0)
    l_eps = 1e-6 * l  # keeps the radius of an empty bead finite (= the nozzle's)
    r_bead = jnp.sqrt((state.mass_pending + rho * pla.nozzle_area * l_eps)
                      / (rho * jnp.pi * (state.path_since_emit + l_eps)))
    t_cool = _newton(pla, state.pending_temperature, r_bead, dt)
    t_bead = _mix(state.mass_pending, t_cool, dm, pla.t_extrude)
    time_bead = _mix(state.mass_pending, state.pending_time, dm, state.time + 0.5 * dt)
    path = state.path_since_emit + jnp.where(extruding, travel, 0.0)
    pending = state.mass_pending + dm
    due = extruding & (path >= l)
    emit = due & (state.n_active < n)

    # --- the new segment k: cut off the gripped tip's end, or placed towards the nozzle
    x, z, a = _poses(state)
    origin = jnp.stack([x, z], -1)  # each body's frame: its segment's start
    tip = jnp.maximum(state.n_active - 1, 0)
    k = jnp.minimum(state.n_active, n - 1)
    u_tip = jnp.stack([jnp.cos(a[tip]), jnp.sin(a[tip])])
    own = segment_lengths(state)[tip]
    cut_point = origin[tip] + u_tip * own
    p0 = jnp.where(state.n_active > 0, origin[tip] + u_tip * body_lengths(state)[tip], state.start)
    chord = p_new - p0
    dist = safe_norm(chord)
    u_free = jnp.where(dist > 1e-9, chord / jnp.maximum(dist, 1e-9), jnp.array([0.0, 1.0]))
    ang_free = jnp.arctan2(u_free[1], u_free[0])
    ang_free = jnp.where(state.n_active > 0, a[tip] + _wrap(ang_free - a[tip]), ang_free)
    split = emit & gripped
    # the overshoot past l is the last fraction `frac` of this substep's melt: it stays in the bead
    # (at t_extrude) so that a cut segment is exactly l long whatever the substep; the segment is
    # the old bead plus the first 1 - frac of the melt
    frac = jnp.where(split, jnp.clip((path - l) / jnp.maximum(travel, 1e-12), 0.0, 1.0), 0.0)
    m_carry = dm * frac
    time_carry = state.time + dt * (1.0 - 0.5 * frac)
    m_seg = pending - m_carry
    t_seg = _mix(state.mass_pending, t_cool, dm - m_carry, pla.t_extrude)
    time_seg = _mix(state.mass_pending, state.pending_time, dm - m_carry, state.time + 0.5 * dt * (1.0 - frac))
    new_len = jnp.where(split, l, jnp.maximum(dist, 0.5 * l))
    new_pose = jnp.where(split, jnp.concatenate([cut_point, a[tip][None]]),
                         jnp.concatenate([p0, ang_free[None]]))
    qv = state.data.qvel.reshape(n, 3)
    omega = qv[tip, 2]
    lever = cut_point - origin[tip]  # the tip's material velocity there: v + theta_dot (-dz, dx)
    v_cut = jnp.concatenate([qv[tip, :2] + omega * jnp.stack([-lever[1], lever[0]]), omega[None]])
    new = emit & (idx == k)
    q = jnp.where(new[:, None], new_pose[None], state.data.qpos.reshape(n, 3))
    qv = jnp.where(new[:, None], jnp.where(split, v_cut, jnp.zeros(3))[None], qv)
    state = state.replace(
        data=state.data.replace(qpos=q.reshape(-1), qvel=qv.reshape(-1)),
        active=state.active | new,
        mass=jnp.where(new, m_seg, state.mass),
        length0=jnp.where(new, new_len, state.length0),
        strain=jnp.where(new, 0.0, state.strain),
        radius=jnp.where(new, jnp.sqrt(jnp.maximum(m_seg, 1e-15) / (rho * jnp.pi * new_len)), state.radius),
        temperature=jnp.where(new, t_seg, state.temperature),
        birth_time=jnp.where(new, time_seg, state.birth_time),
        tension=jnp.where(new, jnp.where(split, state.tension[tip], 0.0), state.tension),
        n_active=state.n_active + emit.astype(jnp.int32),
        overflow=state.overflow + (due & ~emit).astype(jnp.int32),
    )
    path = jnp.where(split | (due & ~emit), path - l, jnp.where(emit, 0.0, path))
    pending = jnp.where(emit, m_carry, pending)
    t_bead = jnp.where(emit, pla.t_extrude, t_bead)
    time_bead = jnp.where(split, time_carry, jnp.where(emit, state.time + dt, time_bead))

    # --- release: the bead joins the newest segment
    holding = hold & (state.holding | emit) & (state.n_active > 0)
    release = gripped & ~holding
    merge = release & (idx == state.n_active - 1)
    length_m = segment_lengths(state) + path
    mass_m = state.mass + pending
    state = state.replace(
        mass=jnp.where(merge, mass_m, state.mass),
        length0=jnp.where(merge, length_m, state.length0),
        strain=jnp.where(merge, 0.0, state.strain),
        radius=jnp.where(merge, jnp.sqrt(jnp.maximum(mass_m, 1e-15) / (rho * jnp.pi * length_m)), state.radius),
        temperature=jnp.where(merge, _mix(state.mass, state.temperature, pending, t_bead), state.temperature),
        birth_time=jnp.where(merge, _mix(state.mass, state.birth_time, pending, time_bead), state.birth_time),
    )
    state = state.replace(
        path_since_emit=jnp.where(release, 0.0, path),
        mass_pending=jnp.where(release, 0.0, pending),
        pending_temperature=jnp.where(release, pla.t_extrude, t_bead),
        pending_time=time_bead,
        extruded_mass=state.extruded_mass + dm,
        hold_point=p_new.astype(jnp.float32),
    )
    return state, new, holding
