"""A rig as a printer of the `fp_jax.learn.methods` protocol, for `experiments.plan`: the simulated
rig (MuJoCo frames of a hidden plant) or a G-code arm with a camera, driven through the hardware
loop's pieces (`fp_jax.hardware.rig_steps`: calibration, background frame, the OpenCV state; the
env's action clip then the rig's `safety` clip; the driver refuses anything outside its limits).

`RigPrinter(policy_fn, policy_params)` prints once: clear the bed (the simulated rig clears it, on
a real rig the operator is asked), then take the empty scene's background frame (the nozzle out of
view, as the hardware loop does), move to the start, extrude, per move the policy's action, the
clipped command, a frame and its state; after the last move the extruder stops and the strand
cools for the env's settle time before the last frame. The policy is evaluated on the env's
reset state with only the move index `t` set, so it must be open-loop (a function of t and its
parameters, as `fp_jax.learn.plan_method.open_loop`). The record's ground truth (settled centre
line and its distance from the curve) comes from the simulated rig's strand; NaN on a real rig.
On any failure the extruder and arm are stopped and the exception propagates.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax import sim
from fp_jax.hardware import rig_steps
from fp_jax.hardware.config import LoopConfig
from fp_jax.hardware.safety import CameraError
from fp_jax.hardware.safety import clip_action as clip_to_limits
from fp_jax.perception.vision import VisionStatus
from fp_jax.task import curves, rollout


def sim_rig(env, pla):
    """The simulated rig with plant `pla` (its strand sized by the env, its limits the env's)."""
    from fp_jax.hardware.sim_rig import SimRig

    return SimRig(env.sim_config, pla.replace(extrusion_speed=env.ve), ve=env.ve, limits=env.workspace,
                  release_s=float(getattr(env, "release_s", 0.0)))


def gcode_rig(port: str, baud: int, camera: str, crop: str, env):
    """A G-code arm on `port` and an OpenCV camera (`camera` index or URL, `crop` 'u0,v0,w,h')."""
    from fp_jax.hardware import OpenCVCamera, open_gcode_rig
    from fp_jax.hardware.config import Rig
    from fp_jax.perception.camera import Crop

    cam = OpenCVCamera(int(camera) if camera.isdigit() else camera, crop=Crop(*(int(c) for c in crop.split(","))))
    try:
        g = open_gcode_rig(port, limits=env.workspace, baudrate=baud)
    except BaseException:
        cam.close()
        raise
    return Rig(arm=g.arm, extruder=g.extruder, camera=cam, limits=env.workspace)


class RigPrinter:
    """A rig behind the `methods.Printer` interface (module docstring). Calibrates the camera
    (Eq. 11) and heats the extruder when built; `params` are the env's params with the
    calibrated camera and the nominal plant `pla`."""

    def __init__(self, rig, env, pla, budget: int, task: str = "straight_line", curve_points=None,
                 temp_c: float = 210.0, operator_prompt: bool = False, prompt=input):
        self.rig, self.env, self.budget, self.used = rig, env, int(budget), 0
        self.config = LoopConfig(task=task, curve_points=curve_points, n_steps=env.n_steps, ve=env.ve,
                                 settle_s=env.settle_s, temp_c=temp_c, operator_prompt=operator_prompt)
        self._prompt = prompt
        self.limits = getattr(rig, "limits", env.workspace)
        self.calibration = rig_steps.calibrate_rig(rig, self.config)
        self.params = env.make_params(pla.replace(extrusion_speed=env.ve), camera=self.calibration.camera)
        self._template = jax.jit(env.reset)(jax.random.PRNGKey(0), self.params)
        self._policies: dict = {}
        self._clip = jax.jit(lambda p, nozzle, t, a: rollout.clip_action(env, p, nozzle, t, a))
        self._observe = jax.jit(rollout.camera_observe)
        self._poly = np.asarray(curves.dense_polyline(env.curve), np.float64)
        rig.extruder.heat(temp_c, wait=True)

    def _vision(self, t: int, background):
        tip = self.rig.arm.position()
        vr = rig_steps.read_state(self.rig.camera.read(), self.params.camera, tip, self.config.vision, background)
        if not vr.ok and vr.status != VisionStatus.NO_FILAMENT:
            raise CameraError(f"camera frame unusable after move {t}: {vr.status.name.lower()}: {vr.message}")
        return vr

    def _reading(self, edges) -> dict:
        """The settled strand's 2-D reading, where the record has one (`fp_jax.perception.trace`)."""
        names = {f.name for f in dataclasses.fields(rollout.PrintRecord)}
        if "trace_px" not in names:
            return {}
        from fp_jax.perception import trace

        tr = trace.trace_edges(np.asarray(edges), self.params.camera, np.asarray(self.params.points[0]))
        return {"trace_px": np.asarray(tr.points_px, np.float32), "trace_valid": np.asarray(tr.valid)}

    def _truth(self):
        """(nodes (N+1, 2), mask (N,), mean, max) of the simulated rig's strand; NaN elsewhere."""
        state, fil = getattr(self.rig, "state", None), getattr(self.rig, "sim", None)
        n = self.env.sim_config.n_segments
        if state is None or fil is None:
            nan = np.full((), np.nan, np.float32)
            return np.full((n + 1, 2), np.nan, np.float32), np.zeros(n, bool), nan, nan
        nodes, mask = (np.asarray(x) for x in jax.device_get((sim.centre_line(fil, state), state.active)))
        d = np.asarray(curves.distance_to_polyline(jnp.asarray(nodes[1:]), jnp.asarray(self._poly, jnp.float32)))
        d = np.where(mask, d, 0.0)
        return nodes, mask, np.float32(d.sum() / max(mask.sum(), 1)), np.float32(d.max())

    def __call__(self, policy_fn, policy_params=None) -> rollout.PrintRecord:
        if self.used >= self.budget:
            raise RuntimeError(f"the method asked for print {self.used + 1} of a budget of {self.budget}")
        if policy_fn not in self._policies:
            self._policies[policy_fn] = jax.jit(policy_fn)
        policy = self._policies[policy_fn]
        self.used += 1
        rig, env, cfg = self.rig, self.env, self.config
        try:
            # the bed first: a background frame that still shows the last print would remove the
            # new strand wherever it retraces the old one
            rig_steps.prepare_bed(rig, cfg, self.used, self._prompt)
            background = rig_steps.background_frame(rig, cfg, self.params.camera, self.used)
            start = np.asarray(self.params.points[0], np.float64)
            rig.arm.move_to(float(start[0]), float(start[1]), cfg.travel_speed_m_s)
            rig.extruder.extrude(env.ve)
            states, actions, corr = [], [], []
            for t in range(env.n_steps):
                a = policy(policy_params, self._template.replace(t=jnp.int32(t)))
                nozzle = jnp.asarray(rig.arm.position(), jnp.float32)
                cmd, _ = self._clip(self.params, nozzle, jnp.int32(t), a)
                cmd = np.asarray(clip_to_limits(self.limits, cmd))
                rig.arm.move_to(float(cmd[0]), float(cmd[1]), float(cmd[2]))
                if t == env.n_steps - 1:
                    rig.extruder.extrude(0.0)
                    getattr(rig, "wait", time.sleep)(env.settle_s)
                vr = self._vision(t + 1, background)
                s = np.asarray(vr.state, np.float32)
                _, c = self._observe(self.params, s, t + 1)
                states.append(s)
                actions.append(cmd.astype(np.float32))
                corr.append(np.float32(c))
        except BaseException:
            rig_steps.stop_rig(rig)
            raise
        nodes, mask, dev_mean, dev_max = self._truth()
        return rollout.PrintRecord(states=np.stack(states), actions=np.stack(actions), corr=np.asarray(corr),
                                   diverged=np.bool_(not np.all(np.isfinite(np.stack(states)))), dev_mean_m=dev_mean,
                                   dev_max_m=dev_max, nodes=nodes, mask=mask, **self._reading(vr.edges))
