"""The printing loop on a rig: the simulated one (default, runs on a CPU) or a G-code arm with a
camera. Logs per episode and writes metrics.json, reward_curve.png, episodes.png and checkpoints
(checkpoints/, after every episode) to the run directory (--out, default runs/hardware_<rig>).

    python -m experiments.hardware [--rig sim] [--plant rig|train] [--episodes 10] [--resume]
    python -m experiments.hardware --rig gcode --port /dev/ttyUSB0 --camera 0 [--crop 0,0,200,200]
    python -m experiments.hardware --load-policy runs/<sim run>/policy   # start from a sim policy
    python -m experiments.hardware --method ilc [--rig sim|gcode ...]    # another method on the rig

`--method ddpg` (default) is the paper's DDPG with state references, learning on the rig (the
hardware loop: checkpoints, `--resume`). The held-out evaluation's open-loop methods
(`--method feedforward|ilc|ilc_rows|ilc_slow|plan`, `experiments.evaluate`) print on the same rig
through `experiments.plan_rig.RigPrinter` (the same calibration, OpenCV state, action clip and
safety layer), one print per episode; metrics.json (rewritten after every print, so a failed run
keeps the prints it made) and prints.png (the settled strand of every print) go to the run
directory.

On a failure (serial timeout, firmware error, camera fault, refused command, Ctrl-C) the rig is
stopped, the last completed episode is checkpointed and the message says what failed; exit
status 1 (130 for Ctrl-C). `--resume` continues from the newest checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

from experiments.cli import parse as parse_config
from experiments.cli import run_dir
from fp_jax.hardware import loop
from fp_jax.hardware.config import preflight
from fp_jax.perception.camera import Crop
from fp_jax.jax_setup import enable_compilation_cache
from fp_jax.learn import ddpg, train
from fp_jax.task.tasks import TASKS, get_task


OPEN_LOOP_METHODS = ("feedforward", "ilc", "ilc_rows", "ilc_slow", "plan")
"""Methods of the held-out evaluation whose policy depends on the move index only (the rig printer
runs open-loop policies), so they print on a rig as they print in the evaluation."""

METHODS = ("ddpg",) + OPEN_LOOP_METHODS


@dataclasses.dataclass(frozen=True)
class HardwareConfig:
    """Settings of a hardware run (flags of the same names)."""

    rig: str = "sim"  # sim (the simulated rig, runs on a CPU) or gcode (a real arm and camera)
    method: str = "ddpg"  # ddpg (the paper's, learning on the rig) or feedforward, ilc, ilc_rows, ilc_slow, plan
    plant: str = "rig"  # sim rig only: rig = its own plant, unseen in training; train = the training default
    port: str | None = None  # gcode rig: serial port (/dev/ttyUSB0, socket://host:port, ...)
    baud: int = 250000  # gcode rig: baud rate
    camera: str | None = None  # gcode rig: OpenCV camera index or URL
    crop: str = "0,0,200,200"  # gcode rig: camera crop u0,v0,width,height (frame pixels)
    calibration_points: str | None = None  # nozzle positions for the camera calibration, metres: 'x,z;x,z;x,z;x,z[;...]' (>= 4)
    episodes: int = 10  # episodes to have completed (a resumed run continues up to it)
    task: str = "straight_line"  # a built-in task: straight_line, semicircle or s_curve
    curve_points: str | None = None  # a CSV file of (x, z) points in metres instead of a built-in curve
    n_steps: int = 10  # moves per print
    ve: float | None = None  # extrusion speed, m/s; default: the task's
    settle_s: float | None = None  # cooling time after the last move, s; default: the env's
    temp: float = 210.0  # heater set point, deg C
    seed: int = 0  # PRNG seed
    updates_per_step: int = 16  # DDPG updates per move
    resume: bool = False  # continue from the newest checkpoint in the run directory
    load_policy: str | None = None  # checkpoint directory of a policy to start from (e.g. runs/<sim run>/policy)
    learn: bool = True  # run the DDPG updates (--no-learn: run the policy as it is)
    prompt: bool = False  # ask the operator to clear the bed even on the simulated rig
    out: str | None = None  # run directory (default runs/hardware_<rig>)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        if self.rig not in ("sim", "gcode"):
            raise ValueError(f"--rig must be sim or gcode, got {self.rig!r}")
        if self.plant not in ("rig", "train"):
            raise ValueError(f"--plant must be rig or train, got {self.plant!r}")
        if self.method not in METHODS:
            raise ValueError(f"--method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.method != "ddpg" and (self.resume or self.load_policy is not None or not self.learn):
            raise ValueError(f"--resume, --load-policy and --no-learn belong to --method ddpg (the DDPG loop), "
                             f"not to --method {self.method}")
        if self.rig == "gcode" and (self.port is None or self.camera is None):
            raise ValueError("--rig gcode needs --port and --camera")
        for name, lo in (("episodes", 1), ("n_steps", 2), ("updates_per_step", 0), ("seed", 0), ("baud", 1)):
            if getattr(self, name) < lo:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {lo}, got {getattr(self, name)}")
        if self.updates_per_step > 4096:
            raise ValueError(f"--updates-per-step must be <= 4096, got {self.updates_per_step}")
        if self.curve_points is None and self.task not in TASKS:
            raise ValueError(f"--task must be one of {', '.join(TASKS)} (or give --curve-points FILE), got {self.task!r}")
        for name in ("ve", "settle_s", "temp"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and (v > 0 or (v == 0 and name != "ve"))):
                raise ValueError(f"--{name.replace('_', '-')} must be a finite number {'> 0' if name == 've' else '>= 0'}, "
                                 f"got {v}")
        try:
            crop = [int(c) for c in self.crop.split(",")]
            Crop(*crop)
            if len(crop) != 4:
                raise ValueError(f"expected 4 integers, got {len(crop)}")
        except (ValueError, TypeError) as e:
            raise ValueError(f"--crop must be u0,v0,width,height in pixels: {e}") from None
        if self.calibration_points is not None:
            try:
                pts = calibration_points(self.calibration_points)
            except ValueError as e:
                raise ValueError(f"--calibration-points must be 'x,z;x,z;...' in metres: {e}") from None
            if len(pts) < 4 or not all(len(p) == 2 and all(map(math.isfinite, p)) for p in pts):
                raise ValueError(f"--calibration-points needs >= 4 finite x,z pairs (metres), got {self.calibration_points!r}")
        return self


def calibration_points(text: str) -> tuple:
    """'x,z;x,z;...' (metres) -> ((x, z), ...)."""
    return tuple(tuple(float(c) for c in pt.split(",")) for pt in text.split(";") if pt.strip())


def parse(argv=None) -> HardwareConfig:
    return parse_config(HardwareConfig(), argv, __doc__.splitlines()[0])


def make_config(ns: HardwareConfig) -> loop.LoopConfig:
    kw = {}
    if ns.calibration_points:
        kw["calibration_points"] = calibration_points(ns.calibration_points)
    out = Path(ns.out) if ns.out else Path("runs") / f"hardware_{ns.rig}"
    return loop.LoopConfig(
        name=out.name,
        out_dir=str(out.parent),
        episodes=ns.episodes,
        task=ns.task,
        curve_points=ns.curve_points,
        n_steps=ns.n_steps,
        ve=ns.ve,
        hyper=ddpg.Hyper(updates_per_step=ns.updates_per_step),
        train=train.TrainConfig(max_updates_per_step=ns.updates_per_step),
        seed=ns.seed,
        resume=ns.resume,
        load_policy=ns.load_policy,
        learn=ns.learn,
        temp_c=ns.temp,
        operator_prompt=True if ns.prompt else None,
        settle_s=ns.settle_s,
        **kw,
    )


def open_rig(ns: HardwareConfig, env):
    if ns.rig == "sim":
        from fp_jax.hardware.sim_rig import SimRigSpec

        return SimRigSpec(plant=ns.plant).build(env.sim_config, env.ve)
    from fp_jax.hardware import Workspace, OpenCVCamera, open_gcode_rig

    crop = Crop(*(int(c) for c in ns.crop.split(",")))
    source = int(ns.camera) if ns.camera.isdigit() else ns.camera
    limits = Workspace()
    camera = OpenCVCamera(source, crop=crop)
    try:
        g = open_gcode_rig(ns.port, limits=limits, baudrate=ns.baud)
    except BaseException:
        camera.close()
        raise
    return loop.Rig(arm=g.arm, extruder=g.extruder, camera=camera, limits=limits)


class _RecordingPrinter:
    """A printer that hands every record to `on_print` as soon as it exists."""

    def __init__(self, printer, on_print):
        self._printer, self._on_print = printer, on_print

    budget = property(lambda self: self._printer.budget)
    used = property(lambda self: self._printer.used)

    def __call__(self, policy_fn, policy_params=None):
        rec = self._printer(policy_fn, policy_params)
        self._on_print(rec)
        return rec


def run_method(ns: HardwareConfig, config: loop.LoopConfig, env, rig, log=print) -> list:
    """`ns.method` (one of `OPEN_LOOP_METHODS`) for `ns.episodes` prints on `rig`; writes
    metrics.json after every print and prints.png at the end. Returns the per-print summaries.
    The method knows the task's nominal plant only; the rig prints on its own."""
    import jax

    from experiments import plan as plan_exp
    from experiments import plan_rig
    from experiments.evaluate import LEARNERS, PROTOCOL_METHODS
    from fp_jax.learn import learners, methods

    out = config.run_path
    preflight(config, env, getattr(rig, "limits", env.workspace))
    task = get_task(ns.task, ns.curve_points)
    printer = plan_rig.RigPrinter(rig, env, task.plant(extrusion_speed=env.ve), ns.episodes, task=ns.task,
                                  curve_points=ns.curve_points, temp_c=ns.temp,
                                  operator_prompt=ns.rig == "gcode" or ns.prompt)
    params = printer.params
    prints: list = []
    t0 = time.time()

    def write():
        summary = {"config": dataclasses.asdict(ns) | {"ve": env.ve, "n_steps": env.n_steps, "settle_s": env.settle_s},
                   "method": ns.method, "rig_plant": None if ns.rig == "gcode" else ns.plant,
                   "device": str(jax.devices()[0]), "wall_s": time.time() - t0, "prints": prints}
        (out / "metrics.json").write_text(json.dumps(summary, indent=1))

    def on_print(rec):
        p = plan_exp.print_summary(env, params, rec)
        prints.append(p)
        write()
        known = math.isfinite(p["dev_mean_mm"])
        log(f"[{config.name}] {ns.method} print {len(prints)}/{ns.episodes}: "
            + (f"settled distance {p['dev_mean_mm']:.2f} / {p['dev_max_mm']:.2f} mm (mean / max), " if known else "")
            + f"final Eq. 12 {p['reward_final']:.3f}, camera-seen error {p['seen_error_mean_mm']:.2f} mm"
            + (" DIVERGED" if p["diverged"] else ""))

    case = methods.Case(env=env, nominal=params)
    if ns.method in PROTOCOL_METHODS:
        method = PROTOCOL_METHODS[ns.method]
    else:
        method = learners.as_method(lambda c: LEARNERS[ns.method](c, None))
    records = method(case, _RecordingPrinter(printer, on_print), ns.episodes, jax.random.PRNGKey(ns.seed))
    plan_exp.figure(out / "prints.png", env, params, records, f"{ns.method} on the {ns.rig} rig")
    log(f"[{config.name}] wall {time.time() - t0:.0f} s; wrote {out / 'metrics.json'} and {out / 'prints.png'}")
    return prints


def _main_method(ns: HardwareConfig, config: loop.LoopConfig, env, rig) -> int:
    """`run_method` with the loop's exit statuses: 0, 2 (refused: settings, a move outside the
    limits), 130 (Ctrl-C), 1 (any other failure); the rig is stopped on any failure."""
    from fp_jax.hardware import rig_steps

    kept = f"prints made before it, if any, are in {config.run_path / 'metrics.json'}"
    try:
        run_method(ns, config, env, rig)
        return 0
    except BaseException as e:  # noqa: BLE001 - stop the rig, then say what failed
        problems = rig_steps.stop_rig(rig)
        stopped = "the rig is stopped" if not problems else "stopping the rig failed: " + "; ".join(problems)
        if isinstance(e, KeyboardInterrupt):
            print(f"[{config.name}] interrupted; {stopped}; {kept}", file=sys.stderr)
            return 130
        if isinstance(e, ValueError):  # refused settings, or a move outside the rig's limits
            print(f"error: [{config.name}] refused: {e}; {stopped}; {kept}", file=sys.stderr)
            return 2
        if not isinstance(e, Exception):
            raise
        print(f"[{config.name}] {ns.method} failed: {type(e).__name__}: {e}; {stopped}; {kept}", file=sys.stderr)
        return 1
    finally:
        rig.close()


def main(argv=None) -> int:
    ns = parse(argv)
    run_dir(ns.out, f"hardware_{ns.rig}")  # checked before anything is computed or moved
    enable_compilation_cache()
    try:
        config = make_config(ns)
    except ValueError as e:
        print(f"error: bad settings: {e}", file=sys.stderr)
        return 2
    env = loop.make_env(config)
    try:
        rig = open_rig(ns, env)
    except Exception as e:  # noqa: BLE001 - report any failure to open the rig
        print(f"cannot open the {ns.rig} rig: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    if ns.method != "ddpg":
        return _main_method(ns, config, env, rig)
    try:
        result = loop.run(rig, config, env=env)
    except loop.LoopFailure as e:
        print(str(e), file=sys.stderr)
        return 130 if isinstance(e.cause, KeyboardInterrupt) else 1
    except (ValueError, FileNotFoundError) as e:  # bad settings, refused resume, directory problems
        print(f"error: [{config.name}] refused: {e}", file=sys.stderr)
        return 2
    finally:
        rig.close()
    r = [h["reward_mean"] for h in result.history]
    print(f"[{config.name}] done: {len(r)} episodes, mean reward first {r[0]:.4f}, last {r[-1]:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
