"""A simulated printing rig: the Arm, Extruder and CameraDevice protocols backed by the MJX strand
(`fp_jax.sim`) and MuJoCo-rendered frames (`fp_jax.perception.render.SyntheticCamera`).

This is the hardware boundary, so host-side mutable state is fine here: `SimRig` holds the
current `FilamentState` and the tip position and advances them with jitted `sim.step` /
`sim.settle` calls. Frames are rendered by MuJoCo and read back by the loop through the
OpenCV camera path exactly like a real camera's, so the whole hardware loop (calibration
included) runs on a CPU.

The plant: by default the rig's PLA differs from the training default `sim.PLA()` (a
plant the agent has not seen): `rig_pla()` has h_conv = 200 W/(m^2 K) instead of 250 (a weaker
part-cooling fan: slower setting, more sag) and a melt at 215 deg C instead of 210 (lower
viscosity). On the default leaning line (10 feedforward moves, env defaults) this moves the
settled strand's top end from x = 16.0 to 18.2 mm and drops the last step's Eq. 12 from 0.53 to
0.36 (the fan dominates: 210 deg C alone gives 0.38); h_conv = 150 would throw the end 10 mm
sideways, beyond the policy's correction range. Pass `pla=sim.PLA(extrusion_speed=ve)`
for the training plant.

Behaviour that mirrors a real rig:
- every move passes `safety.check_move` (refused with `UnsafeCommand`, never clamped);
- `extrude(ve > 0)` before `heat()` is refused (Marlin's cold-extrusion guard, `FirmwareError`);
- a move while extruding extrudes (mass-conserving MJX strand); a move while not extruding is a
  travel move; with an empty bed the strand's first bead sits where extrusion starts;
- `wait(seconds)` lets the strand cool (`sim.settle`): the nozzle keeps holding the tip until
  `release_s` seconds have passed since the last extruding move, then lets go (0: at once);
- `hold(seconds)` dwells: the nozzle stays, holding the tip, not extruding (`sim.dwell`);
- `clear_bed()` removes the print (the operator's job on real hardware);
- faults can be injected for tests (`SimCamera.inject_fault`): blank frames or a disconnect.
Units: metres, seconds, m/s, deg C; frames uint8 RGB.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from fp_jax import sim
from fp_jax.hardware.safety import (
    CameraError,
    FirmwareError,
    Workspace,
    UnsafeCommand,
    check_extrusion,
    check_move,
    check_temperature,
)
from fp_jax.perception.render import RenderConfig, SyntheticCamera


def rig_pla(ve: float = 0.01) -> sim.PLA:
    """The simulated rig's default plant: weaker fan (h_conv 200 vs 250 W/(m^2 K)) and a
    5 K hotter melt (215 vs 210 deg C) than the training default, extrusion speed ve m/s."""
    return sim.PLA(extrusion_speed=ve, h_conv=200.0, t_extrude=215.0)


@partial(jax.jit, static_argnums=())
def _step(fil, pla, state, command):
    return sim.step(fil, pla, state, command)


@partial(jax.jit, static_argnums=(3,))
def _settle(fil, pla, state, duration_s, release_s):
    return sim.settle(fil, pla, state, duration_s, release_s=release_s)


@partial(jax.jit, static_argnums=(3,))
def _dwell(fil, pla, state, duration_s):
    return sim.dwell(fil, pla, state, duration_s)


@jax.jit
def _init(fil, pla, start_xz):
    return sim.init(fil, pla, start_xz)


@jax.jit
def _strand_geometry(fil, state):
    return sim.centre_line(fil, state), state.radius, state.active


class SimArm:
    """`Arm` of the simulated rig (see the module docstring)."""

    def __init__(self, rig: SimRig):
        self._rig = rig

    def move_to(self, x_m: float, z_m: float, v_m_s: float) -> None:
        """Straight move to (x_m, z_m) at v_m_s; extrudes while the extruder extrudes."""
        self._rig._move(*check_move(self._rig.limits, x_m, z_m, v_m_s))

    def home(self) -> None:
        """Travel to the rig's home position."""
        self._rig._move(*self._rig.home_xz, self._rig.limits.v_max_m_s)

    def position(self) -> tuple[float, float]:
        return tuple(float(c) for c in self._rig.tip)

    def stop(self) -> None:
        self._rig.stopped = True


class SimExtruder:
    """`Extruder` of the simulated rig."""

    def __init__(self, rig: SimRig):
        self._rig = rig

    def heat(self, temp_c: float, wait: bool = True) -> None:
        """Record the set point. The melt temperature of the simulated plant is its PLA's
        t_extrude whatever the set point (like a rig whose thermistor reads off)."""
        self._rig.set_point_c = check_temperature(self._rig.limits, temp_c)

    def extrude(self, ve_m_s: float) -> None:
        ve = check_extrusion(self._rig.limits, ve_m_s)
        if ve > 0 and self._rig.set_point_c < self._rig.min_extrude_temp_c:
            raise FirmwareError(
                f"cold extrusion prevented: set point {self._rig.set_point_c:.0f} deg C is below "
                f"{self._rig.min_extrude_temp_c:.0f} deg C (call heat() first)"
            )
        self._rig._extrude(ve)

    def stop(self) -> None:
        self._rig.ve_m_s = 0.0
        self._rig.set_point_c = 0.0


class SimCamera:
    """`CameraDevice` of the simulated rig: the 200x200 crop of a MuJoCo frame of strand + extruder."""

    def __init__(self, rig: SimRig, render: RenderConfig):
        self._rig = rig
        self.renderer = SyntheticCamera(render)
        self.reads = 0
        self._fault: tuple[int, str] | None = None
        self._closed = False

    def inject_fault(self, after_reads: int, kind: str = "blank") -> None:
        """From read number `after_reads` + 1 on (counted since the rig was built), deliver
        blank (uniform grey) frames (kind "blank") or raise CameraError (kind "disconnect")."""
        if kind not in ("blank", "disconnect"):
            raise ValueError(f"fault kind must be 'blank' or 'disconnect', got {kind!r}")
        self._fault = (int(after_reads), kind)

    def read(self) -> np.ndarray:
        if self._closed:
            raise CameraError("simulated camera is closed")
        self.reads += 1
        if self._fault is not None and self.reads > self._fault[0]:
            if self._fault[1] == "disconnect":
                raise CameraError("simulated camera disconnected (injected fault)")
            n = self.renderer.config.crop.width
            return np.full((n, n, 3), 128, np.uint8)
        nodes, radius, mask = jax.device_get(_strand_geometry(self._rig.sim, self._rig.state))
        frame = self.renderer.render(nodes, radius, mask, self._rig.tip)
        return np.ascontiguousarray(self.renderer.crop(frame))

    def close(self) -> None:
        self._closed = True
        self.renderer.close()


class SimRig:
    """Arm, extruder and camera over one simulated strand.

    Args:
      sim_config: the strand simulator's static config (use `env.sim_config` so that every move
        the env allows is resolved with substeps <= dt_max).
      pla: the plant (default `rig_pla(ve)`: differs from the training default).
      ve: extrusion speed (m/s) for the default plant.
      limits: the rig's safe envelope (checked before every command).
      render: synthetic camera settings (its crop is what `camera.read()` returns).
      home_xz: home position of the tip, metres.
      min_extrude_temp_c: cold-extrusion guard, deg C.
      release_s: how long (s) the nozzle holds the tip after the last extruding move before it
        lets go (`PrintEnv.release_s`; 0: at once).
    """

    def __init__(
        self,
        sim_config: sim.SimConfig,
        pla: sim.PLA | None = None,
        *,
        ve: float = 0.01,
        limits: Workspace = Workspace(),
        render: RenderConfig = RenderConfig(),
        home_xz: tuple[float, float] = (0.0, 0.02),
        min_extrude_temp_c: float = 170.0,
        release_s: float = 0.0,
    ):
        if not (isinstance(release_s, (int, float)) and math.isfinite(release_s) and release_s >= 0):
            raise ValueError(f"release_s must be a finite number of seconds >= 0, got {release_s!r}")
        self.release_s = float(release_s)
        self.held_s = 0.0  # s the nozzle has held the tip since the last extruding move
        self.pla = rig_pla(ve) if pla is None else pla
        self.sim_config = sim_config
        self.sim = sim.build(sim_config, self.pla)
        self.limits = limits
        self.home_xz = tuple(float(c) for c in home_xz)
        check_move(limits, *self.home_xz, limits.v_max_m_s)
        self.min_extrude_temp_c = float(min_extrude_temp_c)
        self.set_point_c = 0.0
        self.ve_m_s = 0.0
        self.stopped = False
        self.moves: list[tuple[float, float, float, bool]] = []  # (x, z, v, extruding) sent
        self.tip = np.array(self.home_xz, np.float64)
        self.state = _init(self.sim, self.pla, jnp.asarray(self.tip, jnp.float32))
        self.arm = SimArm(self)
        self.extruder = SimExtruder(self)
        self.camera = SimCamera(self, render)

    # -- rig-level operations -------------------------------------------------------------
    def true_camera(self):
        """The exact Eq. 11 camera of the crop (ground truth for calibration checks)."""
        return self.camera.renderer.camera()

    def clear_bed(self) -> None:
        """Remove the print: a fresh, empty strand at the current tip (the operator's job)."""
        self.state = _init(self.sim, self.pla, jnp.asarray(self.tip, jnp.float32))
        self.held_s = 0.0

    def wait(self, seconds: float) -> None:
        """Let time pass, not extruding: the strand cools; the nozzle holds the tip until
        `release_s` s have passed since the last extruding move, then lets go."""
        s = float(seconds)
        if not (math.isfinite(s) and s >= 0):
            raise ValueError(f"wait needs a finite duration >= 0 s, got {seconds!r}")
        if s > 0 and int(self.state.n_active) > 0:
            hold = min(max(self.release_s - self.held_s, 0.0), s)
            self.state = _settle(self.sim, self.pla, self.state, s, jnp.float32(hold))
            self.held_s += s

    def hold(self, seconds: float) -> None:
        """Dwell: the nozzle stays where it is for `seconds`, holding the tip, not extruding."""
        s = float(seconds)
        if not (math.isfinite(s) and s >= 0):
            raise ValueError(f"hold needs a finite duration >= 0 s, got {seconds!r}")
        if s > 0 and int(self.state.n_active) > 0:
            self.state = _dwell(self.sim, self.pla, self.state, s)

    def stop(self) -> None:
        """Emergency stop of extruder and arm; never raises."""
        self.extruder.stop()
        self.arm.stop()

    def close(self) -> None:
        self.camera.close()

    # -- internals --------------------------------------------------------------------------
    def _extrude(self, ve: float) -> None:
        if ve > 0 and abs(ve - float(self.pla.extrusion_speed)) > 1e-12:
            self.pla = self.pla.replace(extrusion_speed=ve)
        if ve > 0 and int(self.state.n_active) == 0:
            # the first bead sits where extrusion starts
            self.state = _init(self.sim, self.pla, jnp.asarray(self.tip, jnp.float32))
        self.ve_m_s = ve

    def _move(self, x: float, z: float, v: float) -> None:
        self.stopped = False
        extruding = self.ve_m_s > 0
        if extruding:
            duration = math.hypot(x - self.tip[0], z - self.tip[1]) / v
            dt = duration / self.sim_config.substeps
            if dt > self.sim_config.dt_max * 1.0001:
                raise UnsafeCommand(
                    f"extruding move of {duration:.3g} s needs substeps of {dt:.3g} s > dt_max "
                    f"{self.sim_config.dt_max:g} s of the simulated plant; move refused"
                )
            self.state = _step(self.sim, self.pla, self.state, jnp.array([x, z, v], jnp.float32))
            self.held_s = 0.0
        elif int(self.state.n_active) == 0:
            self.state = self.state.replace(nozzle=jnp.array([x, z], jnp.float32))
        self.moves.append((x, z, v, extruding))
        self.tip = np.array([x, z], np.float64)


@dataclasses.dataclass(frozen=True)
class SimRigSpec:
    """How to rebuild a `SimRig` (for the CLI and resumed runs): plant name and camera."""

    plant: str = "rig"  # "rig" (unseen plant, `rig_pla`) or "train" (training default)
    render: RenderConfig = RenderConfig()
    release_s: float = 0.0  # s the nozzle holds the tip after the last move (`SimRig`)

    def build(self, sim_config: sim.SimConfig, ve: float, limits: Workspace = Workspace()) -> SimRig:
        if self.plant == "rig":
            pla = rig_pla(ve)
        elif self.plant == "train":
            pla = sim.PLA(extrusion_speed=ve)
        else:
            raise ValueError(f"plant must be 'rig' or 'train', got {self.plant!r}")
        return SimRig(sim_config, pla, ve=ve, limits=limits, render=self.render, release_s=self.release_s)
