"""The hardware printing loop (Algorithm 1 on a rig): calibrate the camera, then per episode and
step frame -> OpenCV state -> augmented state -> the jitted behaviour policy of simulation ->
clipped, checked command -> arm; store the transition and run the same jitted DDPG update as
`train.make_train`. Checkpoints after every episode; `resume` continues bit-exactly.

The rig is any object with `arm`, `extruder` and `camera` attributes implementing the protocols
of `fp_jax.hardware.protocols` (`Rig` bundles a G-code rig and an OpenCV camera; `SimRig` is the
simulated one). Optional: `limits` (`safety.Workspace`, default `Workspace()`), `clear_bed()` (then
the bed is cleared automatically between episodes instead of asking the operator) and
`wait(seconds)` (cooling time; default `time.sleep`).

Same numbers as simulation: the agent's functions are those of `fp_jax.learn.train` (`explore`, the
Eq. 9 behaviour policy with `episode_hyper`'s noise schedule, and `make_learn`, the k DDPG
updates of `train_step`); the observation, the Eq. 12 score of the OpenCV state and the
weighting of the settled last step are `fp_jax.task.rollout`'s (the env's own scoring path),
references and reference images come from `env.make_params(camera=<calibrated camera>)`, and
the random keys are split exactly as in `train.make_train` (so a run on the simulated rig with
the training plant follows the simulated training up to the difference between OpenCV's state
and the soft rasteriser's, a fraction of a pixel).

Action handling (documented behaviour):
- a non-finite policy action (NaN/inf: the policy diverged) is refused: `UnsafeCommand`, nothing
  is sent, the run stops (with the usual stop / checkpoint / message);
- a finite action is clipped learner-side *before* it is sent, by the env's own
  `rollout.clip_action` (workspace box, longest step, [v_min_frac, v_max_frac] * ve: exactly
  what the policy met in simulation) and then by `safety.clip_action` to the rig's limits; the
  per-step `clipped` flags are logged. The stored action is the normalised correction c, as in
  `train_step`;
- the driver (`arm.move_to`) refuses anything still outside the rig's limits (`check_move`);
  nothing is ever clamped on the wire.

Before the first move (`config.preflight`): the heater set point, travel speed and positions
against the rig's limits and the writability of the run and checkpoint directories; then an
exclusive lock on the run directory (`checkpoint.RunLock`) for the whole run. A resume
restores the newest checkpoint that verifies (content hashes; broken newer steps are moved
aside as `corrupt_step_<k>` and named in the log) and refuses one whose stored run
configuration differs (`config.record_diff` names the fields).

Before every episode the empty scene is photographed with the nozzle out of view
(`LoopConfig.background_xz`) and its static background removed from that episode's frames; a
frame the camera path finds implausible stops the run (`CameraError`).

Transitions with a non-finite value never enter the buffer (`replay.add_finite`), and a
non-finite DDPG update is skipped (`ddpg.update`); both are counted per episode.

Failures (SerialTimeout, FirmwareError, CameraError, UnsafeCommand, KeyboardInterrupt, any
exception): stop the extruder, stop the arm, make sure the last *completed* episode is
checkpointed (never a half-finished one, and nothing before the first episode completes, so a
corrected rerun is never blocked), and raise `LoopFailure` whose message says what failed and
where the checkpoint is.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax import sim
from fp_jax.hardware.safety import CameraError, UnsafeCommand
from fp_jax.hardware.safety import clip_action as clip_to_limits
from fp_jax.learn import checkpoint, ddpg, noise, replay, train
from fp_jax.learn.replay import Transition
from fp_jax.perception.camera import make_camera
from fp_jax.perception.vision import VisionStatus
from fp_jax.hardware.config import (LoopConfig, LoopFailure, LoopResult, LoopState, Rig, make_env, preflight,
                                    record_diff, run_record)
from fp_jax.hardware.outputs import write_outputs
from fp_jax.hardware.rig_steps import background_frame, calibrate_rig, prepare_bed, read_state, stop_rig
from fp_jax.task import rollout
from fp_jax.task.env import PrintEnv
from fp_jax.task.workspace import Workspace

__all__ = ["LoopConfig", "LoopFailure", "LoopResult", "LoopState", "Rig", "calibrate_rig", "load_policy", "make_env",
           "run", "save_policy"]

# --------------------------------------------------------------------------- jitted pieces
# (module-level jits: compiled once per shape signature and shared by every run in a process)

_explore = jax.jit(train.explore)
_add = jax.jit(replay.add_finite)
_observe = jax.jit(rollout.camera_observe)
_step_reward = jax.jit(rollout.step_reward)


@functools.lru_cache(maxsize=8)
def _learn_fn(config: train.TrainConfig):
    """The jitted `train.make_learn(config)` (a compile cache keyed by the static config)."""
    return jax.jit(train.make_learn(config))


@functools.partial(jax.jit, static_argnums=(0, 1))
def _clip(env: PrintEnv, limits: Workspace, params, nozzle, t, action):
    """The env's own clip (`rollout.clip_action` from the measured nozzle position), then the
    rig's limits. Returns (command (3,), clipped flags (3,))."""
    a, flags = rollout.clip_action(env, params, nozzle, t, action)
    b = clip_to_limits(limits, a)
    return b, flags | (b != a)


def _fresh(env: PrintEnv, config: LoopConfig):
    """(DDPGState, LoopState) of a new run, keys split as in `train.make_train`."""
    k_init, _k_env, k_run = jax.random.split(jax.random.PRNGKey(config.seed), 3)
    d = ddpg.init(k_init, env.obs_dim, env.act_dim, config.hyper, config.train.net, env.action_scale)
    example = Transition.zeros(env.obs_dim, env.act_dim)
    ls = LoopState(
        buffer=replay.init(config.train.buffer_capacity, example),
        noise=noise.init((env.act_dim,)),
        key=k_run,
        episode=jnp.int32(0),
        camera_A=jnp.zeros((2, 3), jnp.float32),
    )
    return d, ls


# --------------------------------------------------------------------------- checkpoints


def save_policy(directory, policy: ddpg.DDPGState, meta: dict | None = None, step: int = 0) -> Path:
    """Save a policy (e.g. `TrainState.ddpg` of a simulated training) for `load_policy`."""
    return checkpoint.save(directory, step, {"ddpg": policy}, meta or {})


def load_policy(directory, template: ddpg.DDPGState) -> ddpg.DDPGState:
    """The "ddpg" item of the newest checkpoint in `directory` (a policy or a loop run)."""
    _, items, _ = checkpoint.restore(directory, {"ddpg": template})
    return items["ddpg"]


def _save(config: LoopConfig, d, ls: LoopState, history: list[dict], env: PrintEnv) -> int:
    step = int(ls.episode)
    meta = {"episodes": history, "config": run_record(config, env)}
    checkpoint.save(config.checkpoint_path, step, {"ddpg": d, "loop": ls}, meta, keep=config.keep_checkpoints)
    return step


def _resume(config: LoopConfig, env: PrintEnv, d, ls, log):
    """(ddpg, loop state, history) of the newest checkpoint that verifies and was written by a
    run of the same configuration; broken newer steps are moved aside (never overwritten)."""
    ckpt, skipped = config.checkpoint_path, []
    step, items, meta = checkpoint.restore(ckpt, {"ddpg": d, "loop": ls}, on_skip=lambda k, why: skipped.append((k, why)))
    stored = meta.get("config")
    if not isinstance(stored, dict):
        raise ValueError(f"--resume refused: checkpoint step {step} in {ckpt} stores no run configuration")
    diff = record_diff(stored, run_record(config, env))
    if diff:
        raise ValueError(f"--resume refused: {ckpt} holds a run with another configuration: " + "; ".join(diff))
    for k, why in skipped:
        aside = ckpt / f"corrupt_step_{k}_{time.strftime('%Y%m%d-%H%M%S')}"
        (ckpt / str(k)).rename(aside)
        log(f"[{config.name}] checkpoint step {k} does not verify ({why}); moved to {aside.name}")
    log(f"[{config.name}] resumed from {ckpt} at episode {step}"
        + (f" (the newest step that verifies; skipped {[k for k, _ in skipped]})" if skipped else ""))
    return items["ddpg"], items["loop"], list(meta.get("episodes", []))


# --------------------------------------------------------------------------- the loop


def run(rig, config: LoopConfig, env: PrintEnv | None = None, policy: ddpg.DDPGState | None = None,
        prompt: Callable[[str], Any] = input, log: Callable[[str], Any] = print) -> LoopResult:
    """Run (or resume) `config.episodes` episodes on `rig` (see the module docstring).

    env: the task (default `make_env(config)`). policy: initial agent (e.g. a simulated
    training's `TrainState.ddpg`; ignored when resuming). prompt / log: operator I/O.
    Raises `LoopFailure` after stopping the rig on any failure; ValueError for bad settings,
    a refused resume, a directory in use or not writable (before the rig moves).
    """
    env = make_env(config) if env is None else env
    limits = getattr(rig, "limits", Workspace())
    preflight(config, env, limits)
    out = config.run_path
    with checkpoint.RunLock(out):
        return _run_locked(rig, config, env, policy, prompt, log, limits, out)


def _run_locked(rig, config, env, policy, prompt, log, limits, out) -> LoopResult:
    ckpt = config.checkpoint_path
    learn = _learn_fn(config.train)
    d, ls = _fresh(env, config)
    history: list[dict] = []
    cal = None
    have = checkpoint.all_steps(ckpt)
    if config.resume and have:
        d, ls, history = _resume(config, env, d, ls, log)
    else:
        if have:
            raise ValueError(f"{ckpt} already holds checkpoints {have}: pass resume=True (--resume) or another directory")
        if policy is None and config.load_policy:
            policy = load_policy(config.load_policy, d)
        if policy is not None:
            if jax.tree_util.tree_structure(policy) != jax.tree_util.tree_structure(d):
                raise ValueError("the loaded policy has other networks than config.train.net / the env's dims")
            if not np.allclose(np.asarray(policy.action_scale), np.asarray(env.action_scale)):
                raise ValueError(
                    f"the policy's action_scale {np.asarray(policy.action_scale)} differs from the env's "
                    f"{np.asarray(env.action_scale)}: it was trained for another correction range"
                )
            d = policy
    saved_step = int(ls.episode) if int(ls.episode) > 0 else None
    last = (d, ls)  # state at the end of the last completed episode

    progress = {"where": "setup"}  # what the run is doing, for the failure message
    try:
        if int(ls.episode) == 0 and not np.any(np.asarray(ls.camera_A)):
            progress["where"] = "camera calibration"
            cal = calibrate_rig(rig, config)
            camera = cal.camera
            ls = ls.replace(camera_A=camera.A)
            last = (d, ls)
            log(f"[{config.name}] calibrated: residuals rms {cal.rms_px:.3f} px, max {cal.max_px:.3f} px"
                + (f"; rejected the detections at points {list(cal.outliers)}" if cal.outliers else ""))
        else:
            camera = make_camera(np.asarray(ls.camera_A), config.vision.crop_size, config.vision.crop_size)
        params = env.make_params(sim.PLA(extrusion_speed=env.ve), camera=camera)
        progress["where"] = "heating"
        rig.extruder.heat(config.temp_c, wait=True)
        wait = getattr(rig, "wait", time.sleep)
        while int(ls.episode) < config.episodes:
            e = int(ls.episode) + 1
            t0 = time.time()
            d, ls, rec = _episode(rig, env, config, params, limits, learn, d, ls, e, wait, prompt, progress, out)
            rec["wall_s"] = time.time() - t0
            history.append(rec)
            last = (d, ls)
            saved_step = _save(config, d, ls, history, env)
            log(
                f"[{config.name}] episode {e:3d}: mean reward {rec['reward_mean']:.4f}, "
                f"updates {rec['n_updates']} (skipped {rec['n_skipped']}), clipped {int(np.sum(rec['clipped']))}, "
                f"dropped transitions {rec['n_dropped']}, critic loss {rec['critic_loss']:.3g}, {rec['wall_s']:.1f} s"
            )
        rig.extruder.stop()
    except BaseException as exc:  # noqa: BLE001 - every failure stops the rig
        problems = stop_rig(rig)
        d_last, ls_last = last
        step = saved_step
        if int(ls_last.episode) > 0 and step != int(ls_last.episode):
            try:
                step = _save(config, d_last, ls_last, history[: int(ls_last.episode)], env)
            except BaseException as e2:  # noqa: BLE001
                problems.append(f"checkpoint could not be saved: {e2!r}")
        kind = "interrupted by the operator (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else (
            f"{type(exc).__name__}: {exc}")
        msg = (
            f"[{config.name}] stopped during {progress['where']}: {kind}. Extruder and arm stopped"
            + (f" ({'; '.join(problems)})" if problems else "")
            + (f"; last completed episode checkpointed as step {step} in {ckpt} (resume with --resume)"
               if step is not None else "; no episode completed, nothing checkpointed (a rerun starts afresh)")
        )
        raise LoopFailure(msg, exc, step) from exc

    write_outputs(out, config, env, params, history, run_record(config, env), log)
    return LoopResult(ddpg=d, state=ls, history=history, camera=camera, calibration=cal, params=params,
                      out_dir=out, checkpoint_dir=ckpt)


def _episode(rig, env, config, params, limits, learn, d, ls, e, wait, prompt, progress, out):
    """One episode (Algorithm 1's inner loop on the rig). Returns (ddpg, loop state, record).
    Keeps progress["where"] up to date for failure messages."""
    L = env.n_steps
    hyper = config.hyper
    explore_hyper = train.episode_hyper(hyper, ls.episode)  # OU sigma decay, as in train_step
    key, _k_reset, k_steps, _k_eval = jax.random.split(ls.key, 4)  # as in train.make_train
    step_keys = jax.random.split(k_steps, L)
    ou = noise.init((env.act_dim,))
    buffer = ls.buffer
    ff_all = np.asarray(params.feedforward)
    start = np.asarray(params.points[0], np.float64)

    def observe(t):
        tip = rig.arm.position()
        vr = read_state(rig.camera.read(), params.camera, tip, config.vision, background)
        if not vr.ok and not (vr.status == VisionStatus.NO_FILAMENT and t == 0):
            what = "no filament in view (extruder jammed or strand lost)" if vr.status == VisionStatus.NO_FILAMENT \
                else f"{vr.status.name.lower().replace('_', ' ')}: {vr.message}"
            raise CameraError(f"camera frame unusable at episode {e}, step {t}: {what}")
        return vr

    progress["where"] = f"episode {e}, bed clearing and move to the start point"
    prepare_bed(rig, config, e, prompt)
    background = background_frame(rig, config, params.camera, e)
    rig.arm.move_to(float(start[0]), float(start[1]), config.travel_speed_m_s)
    vr = observe(0)
    obs, _ = _observe(params, vr.state, 0)
    rig.extruder.extrude(env.ve)
    rec = {k: [] for k in ("rewards", "corr", "actions", "commands", "feedforward", "corrections", "clipped",
                           "n_updates", "n_skipped", "critic_loss", "actor_loss", "q_mean", "stored")}
    for t in range(L):
        where = f"episode {e}, step {t + 1}"
        progress["where"] = where
        k_noise, k_learn = jax.random.split(step_keys[t])
        ff = params.feedforward[t]
        action, c, ou = _explore(d, ou, k_noise, obs, ff, explore_hyper)
        a_host = np.asarray(action)
        if not np.all(np.isfinite(a_host)):
            raise UnsafeCommand(
                f"policy action {a_host.tolist()} at {where} is not finite (the policy diverged); "
                "nothing sent"
            )
        nozzle = jnp.asarray(rig.arm.position(), jnp.float32)
        cmd, flags = _clip(env, limits, params, nozzle, jnp.int32(t), action)
        cmd = np.asarray(cmd)
        rig.arm.move_to(float(cmd[0]), float(cmd[1]), float(cmd[2]))
        if t == L - 1:  # end of print, as the env: stop feeding, let the strand set
            rig.extruder.extrude(0.0)
            wait(env.settle_s)
        vr = observe(t + 1)
        next_obs, corr = _observe(params, vr.state, t + 1)  # the env's observation and Eq. 12
        r = _step_reward(params, corr, t == L - 1)  # the env's training reward (settled step weighted)
        tr = Transition(obs=obs, action=c, reward=jnp.asarray(r, jnp.float32), next_obs=next_obs,
                        done=jnp.float32(t == L - 1))
        buffer, stored = _add(buffer, tr)  # a non-finite transition is dropped (and counted)
        if config.learn:
            d, m = learn(d, buffer, k_learn, hyper)
            m = jax.device_get(m)
        else:
            m = {"n_updates": 0, "n_skipped": 0, "critic_loss": 0.0, "actor_loss": 0.0, "q_mean": 0.0}
        obs = next_obs
        rec["rewards"].append(float(r))
        rec["corr"].append(float(corr))
        rec["actions"].append(a_host.tolist())
        rec["commands"].append(cmd.tolist())
        rec["feedforward"].append(ff_all[t].tolist())
        rec["corrections"].append(np.asarray(c).tolist())
        rec["clipped"].append(np.asarray(flags).astype(int).tolist())
        rec["stored"].append(bool(stored))
        for k in ("n_updates", "n_skipped", "critic_loss", "actor_loss", "q_mean"):
            rec[k].append(int(m[k]) if k.startswith("n_") else float(m[k]))
    crop = np.asarray(vr.crop)
    w = np.asarray(rec["n_updates"], np.float64) - np.asarray(rec["n_skipped"], np.float64)
    summary = {
        "episode": e,
        "reward_mean": float(np.mean(np.asarray(rec["rewards"], np.float32))),
        "reward_sum": float(np.sum(np.asarray(rec["rewards"], np.float32))),
        "corr_mean": float(np.mean(np.asarray(rec["corr"], np.float32))),
        "corr_final": rec["corr"][-1],
        **{k: float(np.sum(np.asarray(rec[k]) * w) / max(w.sum(), 1.0)) for k in ("critic_loss", "actor_loss", "q_mean")},
        "n_updates": int(np.sum(rec["n_updates"])),
        "n_skipped": int(np.sum(rec["n_skipped"])),
        "n_dropped": int(np.sum(~np.asarray(rec["stored"]))),
        **{k: rec[k] for k in ("rewards", "corr", "actions", "commands", "feedforward", "corrections", "clipped")},
    }
    frames = out / "frames"
    frames.mkdir(exist_ok=True)
    np.save(frames / f"episode_{e:04d}.npy", crop)
    ls = ls.replace(buffer=buffer, noise=ou, key=key, episode=ls.episode + 1)
    return d, ls, summary
