"""Settings, state and outcome of a hardware run (`fp_jax.hardware.loop`): `LoopConfig`, the
task it prints (`make_env`), what is checkpointed between episodes (`LoopState`), a real rig's
parts (`Rig`) and the run's `LoopResult` / `LoopFailure`."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import struct

from fp_jax.learn import ddpg, noise, replay, train
from fp_jax.perception.camera import CalibrationResult, Camera
from fp_jax.perception.vision import VisionConfig
from fp_jax.task import curves
from fp_jax.task.env import PrintEnv
from fp_jax.task.tasks import TASKS, get_task
from fp_jax.task.workspace import Workspace


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Settings of a hardware run (lengths in metres, speeds m/s, temperatures deg C).

    episodes: episodes to have completed at the end (a resumed run continues up to it).
    task, curve_points, n_steps, ve, settle_s: the task, used when `run` gets no env (see
      `make_env`): a name of `fp_jax.task.tasks.TASKS` or a CSV file of (x, z) points (m);
      ve None: the task's print speed; settle_s None: the env's default cooling time.
    hyper, train: the DDPG hyperparameters and static settings (TrainConfig.n_episodes is
      ignored: `episodes` counts here).
    seed: the run's PRNG seed (split exactly as in `train.make_train`).
    out_dir / name: metrics.json, reward_curve.png, episodes.png and the final crop of every
      episode go to out_dir/name/; checkpoints to checkpoint_dir (default out_dir/name/checkpoints).
    resume: continue from the newest checkpoint in checkpoint_dir (fresh start if none).
    load_policy: a checkpoint directory whose "ddpg" item (a policy trained in simulation, see
      `save_policy`, or another run's checkpoint) initialises the agent (ignored when resuming).
    learn: run the DDPG updates (False: run the policy, exploring per `hyper`, without learning).
    calibration_points: (x, z) nozzle positions for Eq. 11, at least four (three determine the
      camera exactly, so a bad detection would go unnoticed); six by default, so that one bad
      detection is rejected and four or more agreeing points remain (`perception.camera.calibrate`).
    calibration_max_px: refuse a calibration whose largest residual exceeds this (pixels).
    background_xz: a nozzle position (x, z) m out of the camera's view; before every episode the
      empty scene is photographed there and its static background removed from the frames
      (`perception.vision`). None: no background removal.
    travel_speed_m_s: speed of non-printing moves (calibration, to the start point).
    temp_c: heater set point.
    operator_prompt: True: ask the operator to clear the bed before each episode; False: call
      the rig's `clear_bed()`; None: prompt unless the rig has `clear_bed()`.
    keep_checkpoints: newest checkpoints kept.
    figures: write reward_curve.png and episodes.png at the end.
    vision: the OpenCV camera path's settings (crop size, Canny thresholds, nozzle mask).
    """

    name: str = "hardware"
    episodes: int = 10
    task: str = "straight_line"
    curve_points: str | None = None
    n_steps: int = 10
    ve: float | None = None
    settle_s: float | None = None
    hyper: ddpg.Hyper = ddpg.Hyper()
    train: train.TrainConfig = train.TrainConfig()
    seed: int = 0
    out_dir: str = "runs"
    checkpoint_dir: str | None = None
    resume: bool = False
    load_policy: str | None = None
    learn: bool = True
    calibration_points: tuple = ((0.0, 0.01), (0.02, 0.01), (0.01, 0.03), (0.0, 0.025), (0.025, 0.035),
                                 (0.03, 0.005))
    calibration_max_px: float = 1.0
    background_xz: tuple | None = (0.0, 0.08)
    travel_speed_m_s: float = 0.01
    temp_c: float = 210.0
    operator_prompt: bool | None = None
    keep_checkpoints: int = 3
    figures: bool = True
    vision: VisionConfig = VisionConfig()

    def __post_init__(self):
        if not (isinstance(self.episodes, int) and self.episodes >= 1):
            raise ValueError(f"LoopConfig.episodes must be an int >= 1, got {self.episodes!r}")
        if self.curve_points is None and self.task not in TASKS:
            raise ValueError(f"LoopConfig.task must be one of {sorted(TASKS)} (or give curve_points), got {self.task!r}")
        pts = np.asarray(self.calibration_points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 4 or not np.isfinite(pts).all():
            raise ValueError(
                f"LoopConfig.calibration_points must be >= 4 finite (x, z) pairs, got {self.calibration_points!r}"
            )
        if self.background_xz is not None and (np.shape(self.background_xz) != (2,)
                                               or not np.isfinite(np.asarray(self.background_xz, float)).all()):
            raise ValueError(f"LoopConfig.background_xz must be None or a finite (x, z) pair, got {self.background_xz!r}")
        if not (isinstance(self.n_steps, int) and self.n_steps >= 2):
            raise ValueError(f"LoopConfig.n_steps must be an int >= 2, got {self.n_steps!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"LoopConfig.seed must be an int >= 0, got {self.seed!r}")
        ddpg.check_hyper(self.hyper, "LoopConfig.hyper.")
        for name in ("travel_speed_m_s", "calibration_max_px", "settle_s", "temp_c", "ve"):
            v = getattr(self, name)
            if v is None and name in ("settle_s", "ve"):
                continue
            if not (math.isfinite(v) and v >= 0) or (name in ("travel_speed_m_s", "ve", "calibration_max_px") and v <= 0):
                raise ValueError(f"LoopConfig.{name} must be finite and positive, got {v!r}")
        if not (isinstance(self.keep_checkpoints, int) and self.keep_checkpoints >= 1):
            raise ValueError(f"LoopConfig.keep_checkpoints must be an int >= 1, got {self.keep_checkpoints!r}")

    @property
    def run_path(self) -> Path:
        """The run directory: out_dir / name."""
        return Path(self.out_dir) / self.name

    @property
    def checkpoint_path(self) -> Path:
        return Path(self.checkpoint_dir) if self.checkpoint_dir else self.run_path / "checkpoints"


def make_env(config: LoopConfig) -> PrintEnv:
    """The PrintEnv of the task in `config` (task or curve_points, n_steps, ve, settle_s)."""
    task = get_task(config.task, config.curve_points)
    kw = {"n_steps": config.n_steps} | ({} if config.ve is None else {"ve": config.ve}) | (
        {} if config.settle_s is None else {"settle_s": config.settle_s})
    return task.env(**kw)


@struct.dataclass
class LoopState:
    """What a run carries between episodes besides the DDPG state (all checkpointed)."""

    buffer: replay.ReplayBuffer
    noise: noise.OUState
    key: jax.Array  # raw uint32 PRNG key for the next episode
    episode: jax.Array  # int32, episodes completed
    camera_A: jax.Array  # (2, 3) calibrated Eq. 11 matrix


@dataclasses.dataclass
class Rig:
    """A real rig: an arm and extruder (e.g. `open_gcode_rig(...)`'s) and a camera."""

    arm: Any
    extruder: Any
    camera: Any
    limits: Workspace = Workspace()

    def close(self) -> None:
        for part in (self.camera, getattr(self.arm, "conn", None)):
            try:
                if part is not None:
                    part.close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass


class LoopFailure(RuntimeError):
    """The run stopped on a failure; the rig was stopped and the last completed episode is
    checkpointed. `cause` is the original exception, `checkpoint_step` the saved step (or None
    when no checkpoint could be written)."""

    def __init__(self, message: str, cause: BaseException, checkpoint_step: int | None):
        super().__init__(message)
        self.cause = cause
        self.checkpoint_step = checkpoint_step


@dataclasses.dataclass
class LoopResult:
    """Outcome of `run`: the final agent and buffer, per-episode metrics and the calibration."""

    ddpg: ddpg.DDPGState
    state: LoopState
    history: list[dict]
    camera: Camera
    calibration: CalibrationResult | None  # None when the calibration came from a checkpoint
    params: Any  # EnvParams with the calibrated camera's references
    out_dir: Path
    checkpoint_dir: Path


def run_record(config: LoopConfig, env: PrintEnv) -> dict:
    """The run's configuration as stored with every checkpoint (JSON types): a resume must
    match it field by field (`record_diff`); `name` and `episodes` may differ."""
    import dataclasses as dc
    import hashlib
    import json

    points = np.asarray(curves.sample(env.curve, env.n_steps), np.float64)
    train_cfg = {k: v for k, v in dc.asdict(config.train).items() if k != "n_episodes"}
    record = {
        "name": config.name,
        "seed": config.seed,
        "curve": env.curve.name,
        "curve_points_sha256": hashlib.sha256(np.round(points, 12).tobytes()).hexdigest(),
        "n_steps": env.n_steps,
        "ve_m_s": env.ve,
        "settle_s": env.settle_s,
        "action_scale": np.asarray(env.action_scale, np.float64).tolist(),
        "final_weight": float(getattr(env, "final_weight", 1.0)),
        "hyper": {k: float(v) for k, v in dc.asdict(config.hyper).items()},
        "train": train_cfg,
        "learn": config.learn,
        "vision": dc.asdict(config.vision),
        "background_xz": None if config.background_xz is None else list(map(float, config.background_xz)),
    }
    return json.loads(json.dumps(record))


def record_diff(stored: dict, current: dict) -> list[str]:
    """Fields (dotted) whose values differ between two `run_record`s, `name` ignored."""
    out = []
    for key in sorted(set(stored) | set(current)):
        if key == "name":
            continue
        a, b = stored.get(key, "<missing>"), current.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{key}.{sub}" for sub in record_diff(a, b)]
        elif a != b:
            out.append(f"{key} (stored {a!r}, now {b!r})")
    return out


def check_writable(path: Path, what: str) -> None:
    """Create `path` and write a file in it now, so that a run never ends in lost results."""
    import tempfile

    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write_check_"):
            pass
    except OSError as e:
        raise ValueError(f"{what} {str(path)!r} is not a writable directory: {e.strerror or e}") from None


def preflight(config: LoopConfig, env: PrintEnv, limits: Workspace) -> None:
    """Everything that can be refused before the rig moves (ValueError naming it): the heater set
    point, travel speed, calibration and background positions against the rig's limits, and
    the run and checkpoint directories' writability."""
    from fp_jax.hardware.safety import check_move, check_temperature

    try:
        check_temperature(limits, config.temp_c)
        for k, (x, z) in enumerate(config.calibration_points):
            check_move(limits, x, z, config.travel_speed_m_s)
        if config.background_xz is not None:
            check_move(limits, *config.background_xz, config.travel_speed_m_s)
    except ValueError as e:
        raise ValueError(f"refused before the first move: {e}") from None
    check_writable(config.run_path, "the run directory")
    check_writable(config.checkpoint_path, "the checkpoint directory")
