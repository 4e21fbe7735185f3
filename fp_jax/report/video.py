"""A print as a video: the strand substep by substep (moves, then the settle), rendered by the
synthetic camera and written as an animated GIF next to a run's figures.

`trace_print` replays a print's actions through the env's own clip (`rollout.clip_action`) and the simulator's move and
settle schedules (the same substeps `PrintEnv.step` runs, so the last frame is the printed
strand) and keeps the strand geometry every substep; `write_gif` samples it at `fps` in
simulated time and renders each frame. Host code (numpy, MuJoCo rendering, Pillow).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax import sim
from fp_jax.perception.render import RenderConfig, SyntheticCamera
from fp_jax.task import rollout


def _geometry(fil, s: sim.FilamentState):
    return sim.centre_line(fil, s), s.radius, s.active, s.nozzle


@partial(jax.jit, static_argnums=(0,))
def _replay(env, params, actions):
    """The whole print as the env runs it, as one scan (one compiled substep): each move clipped
    as `PrintEnv.step` clips it (`rollout.clip_action`) at its own substep count (or at the
    budget when env.substep_loop is "fixed"), its dwell (if any), then the settle with the tip
    held `params.release_s` s. Returns (geometry after every row, dt (K,) s, whether the row ran)."""
    fil = params.sim
    strand = sim.init(fil, params.pla, params.points[0])

    def rows(part):
        sched, count, _ = part
        return sched, jnp.arange(sched.dt.shape[0]) < count

    def move(nozzle, t_action):
        a, _ = rollout.clip_action(env, params, nozzle, t_action[0], t_action[1])
        parts = [rows(p) for p in env.move_parts(params, nozzle, a, t_action[0])]
        sched = sim.concat(*[s for s, _ in parts])
        return parts[0][0].points[-1], (sched, jnp.concatenate([on for _, on in parts]))

    actions = jnp.asarray(actions, jnp.float32)
    end, (moves, on) = jax.lax.scan(move, strand.nozzle, (jnp.arange(env.n_steps), actions))
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    settle, settle_on = rows(env.settle_part(params, end))
    sched = sim.concat(jax.tree_util.tree_map(flat, moves), settle)
    active = jnp.concatenate([flat(on), settle_on])
    _, geo = sim.run_schedule(fil, params.pla, strand, sched, lambda s: _geometry(fil, s), active=active,
                              dt_max=max(env.dt_max, env.settle_dt_max))
    return geo, sched.dt, active


def replay_program(env, params):
    """The replay of `trace_print` compiled ahead of time for (env, params), as `replay=` for
    `trace_print` / `write_gif`: compiling it in a thread while a training runs on one core
    keeps its compile off the critical path."""
    return _replay.lower(env, params, jax.ShapeDtypeStruct((env.n_steps, 3), jnp.float32)).compile()


def trace_print(env, params, actions, replay=None):
    """Replay `actions` (n_steps, 3) (as commanded; clipped here as the env clips them):
    returns (times (K,) s, nodes (K, N+1, 2) m, radius (K, N) m, mask (K, N), nozzle (K, 2) m)
    for all K substeps of the moves, dwells and the settle. `replay`: `replay_program(env, params)`."""
    a = jnp.asarray(actions, jnp.float32)
    geo, dt, active = jax.device_get(_replay(env, params, a) if replay is None else replay(params, a))
    keep = np.asarray(active)
    times = np.cumsum(np.asarray(dt)[keep])
    nodes, radius, mask, nozzle = (np.asarray(g)[keep] for g in geo)
    return times, nodes, radius, mask, nozzle


def write_gif(path: Path, env, params, actions, fps: float = 10.0, render: RenderConfig = RenderConfig(),
              label: str = "", replay=None) -> int:
    """Render the print of `actions` at `fps` frames per simulated second (the nozzle stays in
    view until the print's end, then the settle) to an animated GIF; returns the frame count.
    `replay`: as for `trace_print`."""
    from PIL import Image, ImageDraw

    times, nodes, radius, mask, nozzle = trace_print(env, params, actions, replay)
    if not np.all(np.isfinite(nodes)):
        raise ValueError("the print diverged (non-finite strand); no video written")
    t_frames = np.arange(0.0, times[-1] + 1e-9, 1.0 / fps)
    idx = np.minimum(np.searchsorted(times, t_frames), len(times) - 1)
    cam = SyntheticCamera(render)
    frames = []
    try:
        for k in idx:
            f = cam.crop(cam.render(nodes[k], radius[k], mask[k], nozzle[k]))
            img = Image.fromarray(np.ascontiguousarray(f))
            ImageDraw.Draw(img).text((4, 2), f"{label} t={times[k]:4.1f} s", fill=(20, 20, 20))
            frames.append(img)
    finally:
        cam.close()
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return len(frames)
