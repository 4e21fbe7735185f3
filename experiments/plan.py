"""Sim-to-real through the differentiable simulator: print once, identify the plant from the
camera, plan the print by gradient in the identified model, print the plan (the method
`fp_jax.learn.plan_method`).

    print 1 = feedforward -> identify -> plan -> print 2 -> re-identify on both -> re-plan -> print 3

Rigs: `--rig sim` (default) the simulated rig (`fp_jax.hardware.sim_rig`: MuJoCo frames read by the
OpenCV camera path, its plant hidden from the method), `--rig env` the env's printer (the soft
rasteriser's states, as the held-out evaluation prints), `--rig gcode` a real arm and camera
through the hardware loop's pieces (calibration, OpenCV state, safety checks). The simulated
plant is the task's default (`--plant task`), a sample of the training plants (`--plant train
--plant-index k`) or a held-out plant (`--plant heldout`: for final numbers only).

Writes to the run directory: metrics.json (per print: settled deviation where known, Eq. 12,
camera-seen error; per identification: the fitted parameters with their 1-sigma and whether the
data pins them down; per plan: model loss and trace; the hidden plant for the record) and
prints.png (the settled strand of every print against the curve).

    python -m experiments.plan [--task straight_line] [--rig sim] [--prints 3] [--quick]
    python -m experiments.plan --rig gcode --port /dev/ttyUSB0 --camera 0
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import numpy as np

from experiments.cli import parse, run_dir
from fp_jax.jax_setup import enable_compilation_cache
from fp_jax.learn import ilc, methods, plan as planning, plan_method, sysid
from fp_jax.sim import plants
from fp_jax.task import curves
from fp_jax.task.tasks import TASKS, get_task

QUICK = {"n_steps": 6, "settle_s": 3.0, "restarts": 1, "iterations": 8, "screen": 4, "starts": 2,
         "id_iterations": 4, "plant_index": 5}
"""--quick: what fits a 2-core CPU in a few minutes (fewer moves, a 3 s settle, one planner restart;
two identification starts, one per half of T_extrude's range, so that the report sees both) on a
training plant whose feedforward line sags (plant 5: h 126 W/(m^2 K), melt viscosity 2216 Pa s)."""


@dataclasses.dataclass(frozen=True)
class PlanRunConfig:
    """Settings of a run (flags of the same names)."""

    task: str = "straight_line"  # a built-in task: straight_line, semicircle or s_curve
    curve_points: str | None = None  # a CSV file of (x, z) points in metres instead of a built-in curve
    rig: str = "sim"  # sim (simulated rig, camera frames), env (the env's printer), gcode (a real arm)
    plant: str = "train"  # simulated rigs: task (its default plant), train (a training plant), heldout
    plant_index: int | None = None  # which plant of the train sample (seed 0) or of the held-out set (default 0; --quick on a train plant: 5)
    prints: int = 3  # prints in all (print 1 is the feedforward one)
    n_steps: int | None = None  # moves per print (default: the task's; --quick: 6)
    settle_s: float | None = None  # cooling time after the last move, s (default: the env's; --quick: 3)
    restarts: int | None = None  # planner restarts (default 4; --quick: 1)
    iterations: int | None = None  # planner iterations (default 30; --quick: 8)
    screen: int | None = None  # identification screen (default 12; --quick: 4)
    starts: int | None = None  # identification starts (default 3; --quick: 2)
    id_iterations: int | None = None  # identification fan rounds at most (default 8; --quick: 4)
    curvature_all: bool | None = None  # the jacobian over every ranged parameter: its identifiability and what the unfitted ones do to the fit (default on)
    quick: bool = False  # a run that fits a 2-core CPU in a few minutes
    seed: int = 0  # PRNG seed of the method
    port: str | None = None  # gcode rig: serial port
    baud: int = 250000  # gcode rig: baud rate
    camera: str | None = None  # gcode rig: OpenCV camera index or URL
    crop: str = "0,0,200,200"  # gcode rig: camera crop u0,v0,width,height (frame pixels)
    temp: float = 210.0  # gcode rig: heater set point, deg C
    out: str | None = None  # run directory (default runs/plan_<task>)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        if self.curve_points is None and self.task not in TASKS:
            raise ValueError(f"--task must be one of {', '.join(TASKS)} (or give --curve-points FILE), "
                             f"got {self.task!r}")
        if self.rig not in ("sim", "env", "gcode"):
            raise ValueError(f"--rig must be sim, env or gcode, got {self.rig!r}")
        if self.plant not in ("task", "train", "heldout"):
            raise ValueError(f"--plant must be task, train or heldout, got {self.plant!r}")
        if self.rig == "gcode" and (self.port is None or self.camera is None):
            raise ValueError("--rig gcode needs --port and --camera")
        if self.prints < 1 or (self.plant_index is not None and self.plant_index < 0):
            raise ValueError("need --prints >= 1 and --plant-index >= 0")
        for name in ("n_steps", "restarts", "iterations", "screen", "starts", "id_iterations"):
            v = getattr(self, name)
            if v is not None and v < (2 if name == "n_steps" else 1):
                raise ValueError(f"--{name.replace('_', '-')} must be >= {2 if name == 'n_steps' else 1}, got {v}")
        if self.settle_s is not None and not (np.isfinite(self.settle_s) and self.settle_s > 0):
            raise ValueError(f"--settle-s must be a finite time > 0 s, got {self.settle_s}")
        return self

    def setting(self, name):
        """A setting: the flag if given, else --quick's value, else None (the library default)."""
        v = getattr(self, name)
        return QUICK.get(name) if v is None and self.quick else v


MACHINE = ("ve", "nozzle_radius", "release_s")
"""Sampled plant values that are the machine's or the print's settings, known to the method: the
print speed is the task's, the nozzle and the release delay go into the env and nominal plant."""


def hidden_plant(a: PlanRunConfig, task) -> tuple[dict, dict]:
    """(the simulated rig's material plant, name -> value, never shown to the method; the
    machine settings of that plant, which are)."""
    if a.plant == "task":
        return {"h_conv": float(task.h_conv)}, {}
    i = a.plant_index if a.plant_index is not None else (a.setting("plant_index") if a.plant == "train" else None) or 0
    if a.plant == "heldout":
        vals = plants.heldout_plants(max(12, i + 1))[i]
    else:
        v = jax.device_get(plants.sample(jax.random.PRNGKey(0), i + 1, "train"))
        vals = {k: float(x[i]) for k, x in v.items()}
    machine = {k: v for k, v in vals.items() if k in MACHINE and k != "ve"}
    return {k: v for k, v in vals.items() if k not in MACHINE}, machine


def method_config(a: PlanRunConfig) -> plan_method.PlanMethodConfig:
    p, s = planning.PlanConfig(), sysid.SysIdConfig()
    kw_p = {k: a.setting(k) for k in ("restarts", "iterations") if a.setting(k) is not None}
    kw_s = {k: a.setting(k) for k in ("screen", "starts") if a.setting(k) is not None}
    if a.setting("id_iterations") is not None:
        kw_s["iterations"] = a.setting("id_iterations")
    return plan_method.PlanMethodConfig(plan=dataclasses.replace(p, **kw_p), sysid=dataclasses.replace(s, **kw_s))


def print_summary(env, params, rec) -> dict:
    """Per print: ground truth where the rig knows it, Eq. 12 and the camera-seen error."""
    seen = np.asarray(ilc.settled_errors(np.asarray(rec.states[-1], np.float32), params.camera, params.points))
    return {
        "dev_mean_mm": 1e3 * float(rec.dev_mean_m), "dev_max_mm": 1e3 * float(rec.dev_max_m),
        "reward_final": float(rec.corr[-1]), "reward_mean": float(np.mean(rec.corr)), "diverged": bool(rec.diverged),
        "seen_error_mean_mm": 1e3 * float(np.mean(np.linalg.norm(seen, axis=-1))),
        "actions": np.asarray(rec.actions).tolist(),
    }


def figure(path, env, params, records, hidden_text: str):
    """prints.png: per print, the settled centre line (ground truth, where known), the camera's
    settled state read back into metres, and the desired curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    poly = np.asarray(curves.dense_polyline(env.curve, 256)) * 1e3
    n = len(records)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 4.4), squeeze=False)
    for k, (ax, rec) in enumerate(zip(axes[0], records)):
        ax.plot(poly[:, 0], poly[:, 1], "k--", lw=1, label="curve")
        pts, ok = ilc.observed_polyline(np.asarray(rec.states[-1], np.float32), params.camera)
        pts, ok = np.asarray(pts) * 1e3, np.asarray(ok)
        ax.plot(pts[ok, 0], pts[ok, 1], ".", ms=2, color="tab:orange", label="camera state")
        nodes, mask = np.asarray(rec.nodes) * 1e3, np.asarray(rec.mask)
        if np.all(np.isfinite(nodes)) and mask.any():
            m = int(mask.sum())
            ax.plot(nodes[: m + 1, 0], nodes[: m + 1, 1], "-", color="tab:blue", lw=2, label="strand")
        tgt = np.asarray(rec.actions)[:, :2] * 1e3
        ax.plot(tgt[:, 0], tgt[:, 1], "x", color="tab:green", ms=4, label="targets")
        dev = "" if not np.isfinite(float(rec.dev_mean_m)) else \
            f"\n{1e3 * float(rec.dev_mean_m):.2f} / {1e3 * float(rec.dev_max_m):.2f} mm"
        ax.set_title(f"print {k + 1}{' (feedforward)' if k == 0 else ''}: Eq. 12 {float(rec.corr[-1]):.2f}{dev}",
                     fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        if k == 0:
            ax.set_ylabel("z (mm)")
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"{env.curve.name}: {hidden_text}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def make_printer(a: PlanRunConfig, env, nominal, hidden: dict, budget: int):
    """(printer, params the method uses (with the rig's calibrated camera), close())."""
    from experiments import plan_rig

    if a.rig == "env":
        hidden_params = nominal.replace(pla=plants.to_pla(hidden, nominal.pla))
        return methods.Printer(env, hidden_params, budget), nominal, lambda: None
    if a.rig == "sim":
        rig = plan_rig.sim_rig(env, plants.to_pla(hidden, nominal.pla))
    else:
        rig = plan_rig.gcode_rig(a.port, a.baud, a.camera, a.crop, env)
    try:
        printer = plan_rig.RigPrinter(rig, env, nominal.pla, budget, task=a.task, curve_points=a.curve_points,
                                      temp_c=a.temp, operator_prompt=(a.rig == "gcode"))
    except BaseException:
        rig.close()
        raise
    return printer, printer.params, rig.close


def main(argv=None):
    a = parse(PlanRunConfig(), argv, __doc__.splitlines()[0])
    task = get_task(a.task, a.curve_points)
    kw = {k: a.setting(k) for k in ("n_steps", "settle_s") if a.setting(k) is not None}
    hidden, machine = ({}, {}) if a.rig == "gcode" else hidden_plant(a, task)
    env = task.env(**kw)
    if "release_s" in machine:  # the machine's release delay, within the env's settle
        machine["release_s"] = min(machine["release_s"], env.settle_s)
        env = task.env(**kw, release_s=machine["release_s"])
    name = f"plan_{task.name}"
    out = run_dir(a.out, name)
    enable_compilation_cache()
    nozzle = {"nozzle_radius": machine["nozzle_radius"]} if "nozzle_radius" in machine else {}
    nominal = env.make_params(task.plant(**nozzle))
    cfg = method_config(a)
    curvature_all = bool(a.setting("curvature_all")) if a.setting("curvature_all") is not None else True
    hidden_text = "a real rig" if a.rig == "gcode" else f"hidden plant {plants.describe(hidden)}"
    print(f"[{name}] rig {a.rig}, {hidden_text}; {a.prints} prints, {env.n_steps} moves, settle {env.settle_s:g} s, "
          f"N={env.sim_config.n_segments} on {jax.devices()[0].platform}", flush=True)
    t0 = time.time()
    printer, params, close = make_printer(a, env, nominal, hidden, a.prints)
    try:
        case = methods.Case(env=env, nominal=params)
        records, steps = plan_method.run_plan(case, printer, a.prints, jax.random.PRNGKey(a.seed), cfg,
                                              log=lambda s: print(f"[{name}] {s}", flush=True),
                                              curvature_all=curvature_all)
    finally:
        close()
    wall = time.time() - t0
    prints = [print_summary(env, params, r) for r in records]
    for k, p in enumerate(prints):
        known = np.isfinite(p["dev_mean_mm"])
        print(f"[{name}] print {k + 1}: " + (f"settled distance {p['dev_mean_mm']:.2f} / {p['dev_max_mm']:.2f} mm "
              f"(mean / max), " if known else "") + f"final Eq. 12 {p['reward_final']:.3f}, camera-seen error "
              f"{p['seen_error_mean_mm']:.2f} mm" + (" DIVERGED" if p["diverged"] else ""))
    truth = {}
    for step in steps:
        for n, v in step["identified"]["fitted"].items():
            if n in hidden:
                v["true"] = hidden[n]
                v["error_rel"] = v["value"] / hidden[n] - 1.0
        truth = step["identified"]["fitted"]
    if truth and hidden:
        print(f"[{name}] identified (last): " + ", ".join(
            f"{n} {v['value']:.4g} (true {v.get('true', float('nan')):.4g}, +- {v['std']:.2g}, "
            f"{'identified' if v['identified'] else 'not pinned down'})" for n, v in truth.items()))
    figure(out / "prints.png", env, params, records, hidden_text)
    summary = {"config": dataclasses.asdict(a) | {"task": task.name, "ve": env.ve, "n_steps": env.n_steps,
                                                  "settle_s": env.settle_s},
               "method": {"plan": dataclasses.asdict(cfg.plan), "sysid": dataclasses.asdict(cfg.sysid),
                          "refine": cfg.refine},
               "hidden_plant": hidden, "machine": machine, "device": str(jax.devices()[0]), "wall_s": wall,
               "prints": prints, "steps": steps}
    (out / "metrics.json").write_text(json.dumps(summary, indent=1))
    print(f"[{name}] wall {wall:.0f} s including compile; wrote {out / 'metrics.json'} and {out / 'prints.png'}")


if __name__ == "__main__":
    main()
