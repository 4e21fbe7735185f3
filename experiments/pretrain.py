"""Pre-train the contextual DDPG learner in simulation across the training distribution of plants
(`fp_jax.learn.pretrain`; never the held-out plants), one policy per task, for the evaluation
(`python -m experiments.evaluate --pretrained <this run directory>`).

    python -m experiments.pretrain --plants 256 --rounds 40 [--curve-points FILE]   # a GPU job
    python -m experiments.pretrain --quick                                           # machinery check (CPU)

Writes <run dir>/<task>/ (a checkpoint of the learner, with its training history) and
<run dir>/pretrain.json.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time

import jax

from experiments.cli import parse, run_dir
from experiments.evaluate import case_env
from fp_jax.jax_setup import enable_compilation_cache
from fp_jax.learn import pretrain
from fp_jax.task.tasks import TASKS, get_task


@dataclasses.dataclass(frozen=True)
class PretrainRunConfig:
    """Settings of a pre-training run (flags of the same names); the env settings must match the
    evaluation's (same defaults)."""

    quick: bool = False  # 2 plants, 2 rounds, 8 updates, the line only (a machinery check on the CPU)
    tasks: tuple[str, ...] = ("straight_line", "semicircle", "s_curve")  # built-in curves
    curve_points: str | None = None  # a CSV of (x, z) points (m) as a further task
    plants: int = 256  # training plants printed in parallel per round
    prints_per_plant: int = 10  # prints of a plant in a row before new plants are drawn (as experiments.evaluate's prints)
    rounds: int = 40  # rounds of prints (plants x rounds prints per task)
    updates_per_round: int = 400  # DDPG updates after each round
    n_steps: int = 10  # as experiments.evaluate
    settle_s: float = 6.0  # as experiments.evaluate
    correction_m: float = 0.01  # the env's correction range per axis, m (as experiments.evaluate)
    max_correction_step_m: float = 0.006  # as experiments.evaluate
    v_min_frac: float = 0.75  # as experiments.evaluate
    speed_correction: float = 0.25  # as experiments.evaluate
    sigma: float = pretrain.PRETRAIN_LEARNER.hyper.sigma  # OU exploration sigma, in units of the correction range
    seed: int = 0
    out: str | None = None  # run directory (default runs/pretrain)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"--tasks: {t!r} is not a built-in task ({', '.join(TASKS)})")
        for name in ("plants", "prints_per_plant", "rounds", "updates_per_round"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.sigma <= 1:
            raise ValueError(f"--sigma must be in [0, 1] (units of the correction range), got {self.sigma}")
        return self

    def sized(self) -> "PretrainRunConfig":
        if not self.quick:
            return self
        return dataclasses.replace(self, tasks=self.tasks[:1], curve_points=None, plants=2, prints_per_plant=2,
                                   rounds=2, updates_per_round=8)


def main(argv=None):
    cfg = parse(PretrainRunConfig(), argv, __doc__.splitlines()[0]).sized()
    out = run_dir(cfg.out, "pretrain")
    enable_compilation_cache()
    tasks = [get_task(t) for t in cfg.tasks] + ([get_task(None, cfg.curve_points)] if cfg.curve_points else [])
    summary = {"command": "python -m experiments.pretrain " + " ".join(sys.argv[1:] if argv is None else argv),
               "device": str(jax.devices()[0]), "config": dataclasses.asdict(cfg), "tasks": {}}
    for task in tasks:
        env = case_env(task, cfg)
        nominal = env.make_params(task.plant())
        pc = pretrain.PretrainConfig(plants=cfg.plants, prints_per_plant=cfg.prints_per_plant, rounds=cfg.rounds,
                                     updates_per_round=cfg.updates_per_round, seed=cfg.seed)
        hyper = dataclasses.replace(pc.learner.hyper, sigma=cfg.sigma)
        pc = dataclasses.replace(pc, learner=dataclasses.replace(pc.learner, hyper=hyper))
        if cfg.quick:
            pc = dataclasses.replace(pc, learner=dataclasses.replace(pc.learner, batch_size=16, warmup=16,
                                                                     buffer_capacity=1024))
        print(f"[pretrain] {task.name}: {pc.plants} training plants x {pc.rounds} rounds ({pc.prints_per_plant} prints "
              f"per plant), {pc.updates_per_round} updates per round on {jax.devices()[0].platform}", flush=True)
        t0 = time.time()
        state, hist = pretrain.pretrain(env, nominal, pc, tag=f"pretrain {task.name}")
        wall = time.time() - t0
        shutil.rmtree(out / task.name, ignore_errors=True)
        pretrain.save((out / task.name).resolve(), state, env, pc, hist, {"wall_s": wall})
        summary["tasks"][task.name] = {"wall_s": wall, "history": hist}
        print(f"[pretrain] {task.name}: wall {wall:.0f} s; wrote {out / task.name}", flush=True)
    (out / "pretrain.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
