"""The held-out evaluation that every print-improving method is judged by.

A fixed, seeded set of held-out plants (`fp_jax.sim.plants.heldout_plants`: the black cells of
the (h_conv, melt viscosity) checkerboard, ranges and sources in that module; no method is tuned
on them) crossed with the line, the semicircle, the S curve and, with `--curve-points FILE`, a
curve of (x, z) points. Every method gets `--prints` prints per plant (print 1 first) through
the camera side only (`fp_jax.learn.learners`); per method, plant, curve and print the rows hold
the settled deviation from the curve (mean and max, mm; simulator ground truth), the paper's
Eq. 12 average episode reward and the settled final-step reward, and whether the print diverged.
Methods (`LEARNERS`, batched; `PROTOCOL_METHODS`, behind a Printer): feedforward; ilc (targets
learnt from the settled image's 2-D reading), ilc_rows (from the one-column-per-row state),
ilc_slow (ilc with every move at the slowest speed the action space allows); ddpg (the paper's
DDPG with state references); ddpg_ctx (the contextual residual DDPG, `fp_jax.learn.ddpg_print`,
pre-trained on training plants with `--pretrained`). Methods with exploration noise also get a
row for their noise-free policy after k prints (`<method>_noise_free`). `--v-min-frac` and
`--speed-correction` widen the action space (slower moves). Per case, the headroom: a search
over plans within the same action limits scored by the true settled deviation
(`fp_jax.learn.learners.headroom_search`), so "not fixed" and "not fixable" can be told apart. Each task prints at its registry speed, so one env (one compile) serves all plants of
a task; the plants vary in everything else (cooling, melt viscosity, temperatures, modulus).

    python -m experiments.evaluate --quick                    # 2 plants, the line, 3 prints (CPU, minutes)
    python -m experiments.evaluate --curve-points benchmarks/curves/overhang.csv --pretrained runs/pretrain

Writes <run dir>/results.json (rows, per-case summary, headroom, machine, command) and
settled_deviation.png (median settled deviation against the prints used).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import parse, require_positive, run_dir
from fp_jax.jax_setup import enable_compilation_cache
from fp_jax.learn import ddpg_print, learners, methods, plan_method, pretrain, rounds
from fp_jax.learn.methods import Case
from fp_jax.report.machine import command, machine
from fp_jax.sim import plants as plants_lib
from fp_jax.task.tasks import TASKS, get_task

LEARNERS = {
    "feedforward": lambda case, pre: learners.feedforward(case),
    "ilc": lambda case, pre: learners.ilc_learner(case, reading="trace"),
    "ilc_rows": lambda case, pre: learners.ilc_learner(case, reading="rows"),
    "ilc_slow": lambda case, pre: learners.ilc_learner(case, reading="trace", speed=-1.0),
    "ddpg": lambda case, pre: ddpg_print.paper_ddpg(case),
    "ddpg_ctx": lambda case, pre: ddpg_print.context_ddpg(case, pre),
}
"""The methods with a learner form (`fp_jax.learn.learners`), run batched: name -> factory
(case, pre-trained ddpg_ctx state or None) -> Learner."""

PROTOCOL_METHODS: dict[str, methods.Method] = {
    "plan": plan_method.plan,  # print once, identify the plant from the camera, plan by gradient, print again
}
"""Further methods that follow only the `fp_jax.learn.methods.Method` protocol (name -> Method),
run plant by plant and seed by seed behind a `Printer`; add one here to evaluate it."""

METHODS = tuple(LEARNERS)  # the default; add `--methods ... plan` for the identify-then-plan loop (slower)
SEEDED = ("ddpg", "ddpg_ctx")  # methods with randomness: `seeds` copies per plant


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Settings of the evaluation (flags of the same names)."""

    quick: bool = False  # 2 plants, the line only, 3 prints, 1 seed, a small headroom search (CPU)
    plants: int = 12  # held-out plants (the fixed seeded set's first n)
    tasks: tuple[str, ...] = ("straight_line", "semicircle", "s_curve")  # built-in curves
    curve_points: str | None = None  # a CSV of (x, z) points (m) added as a further curve
    prints: int = 10  # prints per method and plant
    seeds: int = 8  # seeds per plant of the learners with randomness (ddpg, ddpg_ctx)
    methods: tuple[str, ...] = METHODS  # any of feedforward, ilc, ilc_rows, ilc_slow, ddpg, ddpg_ctx, PROTOCOL_METHODS
    headroom_pop: int = 16  # plans per headroom search iteration (one iteration per print; 0: none)
    n_steps: int = 10  # moves per print
    settle_s: float = 6.0  # cooling after the last move before the settled image, s
    correction_m: float = 0.01  # every method's correction range per axis, m (the env's)
    max_correction_step_m: float = 0.006  # largest correction change between moves followed in full, m
    v_min_frac: float = 0.75  # slowest move as a fraction of ve (the env's)
    speed_correction: float = 0.25  # speed correction range as a fraction of ve (the env's)
    pretrained: str | None = None  # experiments.pretrain's run directory (one sub-directory per task)
    merge: tuple[str, ...] = ()  # results.json files of runs over other tasks to merge into one (no printing)
    seed: int = 0  # PRNG seed of the learners
    out: str | None = None  # run directory (default runs/evaluate)

    def sized(self) -> "EvalConfig":
        """The config with --quick's sizes applied."""
        if not self.quick:
            return self
        return dataclasses.replace(self, plants=min(self.plants, 2), tasks=self.tasks[:1], curve_points=None,
                                   prints=min(self.prints, 3), seeds=1,
                                   headroom_pop=min(self.headroom_pop, 4))

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"--tasks: {t!r} is not a built-in task ({', '.join(TASKS)})")
        if not self.tasks and self.curve_points is None:
            raise ValueError("--tasks is empty and no --curve-points given: nothing to evaluate")
        for m in self.methods:
            if m not in LEARNERS and m not in PROTOCOL_METHODS:
                raise ValueError(f"--methods: {m!r} is not one of {', '.join(list(LEARNERS) + list(PROTOCOL_METHODS))}")
        for name in ("plants", "prints", "seeds"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.headroom_pop != 0 and self.headroom_pop < 4:
            raise ValueError(f"--headroom-pop must be 0 (no search) or >= 4, got {self.headroom_pop}")
        require_positive(self, "correction_m", "max_correction_step_m")
        if self.n_steps < 2 or not (np.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"need --n-steps >= 2 and a finite --settle-s >= 0, got {self.n_steps}, {self.settle_s}")
        if not 0 < self.v_min_frac <= 1 or not 0 <= self.speed_correction < 1:
            raise ValueError("need 0 < --v-min-frac <= 1 and 0 <= --speed-correction < 1")
        if self.pretrained is not None and not Path(self.pretrained).is_dir():
            raise ValueError(f"--pretrained {self.pretrained!r} is not a directory")
        for f in self.merge:
            if not Path(f).is_file():
                raise ValueError(f"--merge: {f!r} is not a file")
        return self


def case_tasks(cfg: EvalConfig) -> list:
    """The tasks of the evaluation (the built-ins, then the CSV curve)."""
    out = [get_task(t) for t in cfg.tasks]
    if cfg.curve_points is not None:
        out.append(get_task(None, cfg.curve_points))
    return out


def case_env(task, cfg: EvalConfig):
    """The env every method of a task is evaluated in (shared with experiments.pretrain)."""
    return task.env(n_steps=cfg.n_steps, settle_s=cfg.settle_s, correction_m=cfg.correction_m,
                    v_min_frac=cfg.v_min_frac, speed_correction=cfg.speed_correction,
                    max_correction_step_m=cfg.max_correction_step_m)


def heldout(n: int, nominal_pla):
    """(plant dicts, batched `sim.PLA`) of the first n held-out plants; the plant's print speed
    is replaced by the task's (one env per task)."""
    vals = plants_lib.heldout_plants(n)
    plas = [plants_lib.to_pla({k: v for k, v in p.items() if k != "ve"}, nominal_pla) for p in vals]
    return vals, jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v, jnp.float32) for v in x]), *plas)


def context_coverage_note(task_name: str, pretrain_meta: dict, prints: int) -> str | None:
    """A warning when the pre-trained ddpg_ctx saw fewer prints of a plant than the evaluation
    makes: from the next print on, its context (the last print's corrections and reading) comes
    from further along a plant's prints than anything it was trained on."""
    seen = pretrain_meta.get("prints_per_plant")
    if seen is None or seen >= prints:
        return None
    return (f"{task_name}: the pre-trained ddpg_ctx saw at most {seen} prints of a plant; from print {seen + 1} of "
            f"{prints} on its context is outside its training (pre-train with --prints-per-plant {prints})")


def make_learners(case: Case, cfg: EvalConfig, pretrained_state=None) -> tuple[dict, dict]:
    """(name -> Learner, name -> seeds) of the configured learner methods and the headroom search."""
    lrn = {m: LEARNERS[m](case, pretrained_state) for m in cfg.methods if m in LEARNERS}
    seeds = {m: (cfg.seeds if m in SEEDED else 1) for m in lrn}
    if cfg.headroom_pop:
        lrn["headroom"] = learners.headroom_search(case, pop=cfg.headroom_pop, n_elite=max(1, cfg.headroom_pop // 4))
        seeds["headroom"] = 1
    return lrn, seeds


def protocol_rows(name: str, method, case: Case, task_name: str, vals: list, plas, cfg: EvalConfig,
                  on_plant: Callable[[list[dict]], None] | None = None) -> list[dict]:
    """Rows of a `Method` run behind a `Printer` on each plant (`cfg.seeds` seeds each for the
    methods in SEEDED, else one); `on_plant(rows so far)` after each plant (a slow method's run
    stopped part-way keeps the plants it finished)."""
    rows = []
    for p in range(len(vals)):
        t0 = time.time()
        hidden = case.nominal.replace(pla=jax.tree_util.tree_map(lambda x: x[p], plas))
        for s in range(cfg.seeds if name in SEEDED else 1):
            printer = methods.Printer(case.env, hidden, budget=cfg.prints)
            recs = method(case, printer, cfg.prints, jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1000 * p + s))
            for k, r in enumerate(recs):
                m = jax.device_get(rounds.record_metrics(r))
                rows.append(_row(name, task_name, p, s, k, lambda key: m[key]))
        last = [f"{r['dev_mean_mm']:.2f}" if not r["diverged"] else "diverged" for r in rows if r["plant"] == p]
        print(f"[{task_name}] {name}: plant {p + 1}/{len(vals)} ({time.time() - t0:.0f} s): settled deviation (mm) "
              f"by print {' -> '.join(last)}", flush=True)
        if on_plant is not None:
            on_plant(rows)
    return rows


def _row(label, task_name, p, s, k, at) -> dict:
    return {"method": label, "task": task_name, "plant": p, "seed": s, "print": k + 1,
            "dev_mean_mm": 1e3 * float(at("dev_mean_m")), "dev_max_mm": 1e3 * float(at("dev_max_m")),
            "reward_mean": float(at("reward_mean")), "reward_final": float(at("reward_final")),
            "diverged": bool(at("diverged")), "split": "heldout"}


def case_rows(task_name: str, out: dict, lrn: dict) -> list[dict]:
    """results.json rows of one task from `rounds.run_rounds`' output."""
    rows = []
    for name, res in out.items():
        if name == "wall_s":
            continue
        variants = [(name, "")]
        if lrn[name].greedy is not None:
            variants.append((f"{name}_noise_free" if name != "headroom" else "headroom", "greedy_"))
        for label, pre in variants:
            if name == "headroom" and pre == "":
                continue  # the headroom's rows are its best plan so far
            dev = res[pre + "dev_mean_m"]
            K, P, S = dev.shape[:3]
            for p, s, k in itertools.product(range(P), range(S), range(K)):
                rows.append(_row(label, task_name, p, s, k, lambda m, i=(k, p, s): np.ravel(res[pre + m][i])[0]))
    return rows


def _median_curve(rows, method, task, plant, prints, key="dev_mean_mm"):
    """(prints,) median over seeds of `key` (NaN where every seed diverged)."""
    out = []
    for k in range(1, prints + 1):
        v = [r[key] for r in rows if r["method"] == method and r["task"] == task and r["plant"] == plant
             and r["print"] == k and not r["diverged"]]
        out.append(float(np.median(v)) if v else float("nan"))
    return np.asarray(out)


def summarise(rows: list[dict], tasks: list[str], n_plants: int, prints: int) -> dict:
    """Per task and method: per plant the median (over seeds) settled deviation at the last print
    and at print 5, its change against the feedforward print, and the goal fractions: plants
    halved (over the plants whose feedforward print did not fail), the Eq. 12 gain where the
    feedforward print sags >= 2 mm, within 1 mm by print 5 where the headroom reaches 1 mm; and
    per print the median over all plants with a failed print ranked worst (a median over the
    printed plants only would move with which plants failed: on a strand near tearing, identical
    actions tear in one batch entry and not in another on a GPU)."""
    out = {}
    methods = sorted({r["method"] for r in rows})
    for t in tasks:
        ff = np.array([_median_curve(rows, "feedforward", t, p, prints)[0] for p in range(n_plants)])
        ff_r = np.array([_median_curve(rows, "feedforward", t, p, prints, "reward_mean")[0] for p in range(n_plants)])
        head = np.array([_nanmin(_median_curve(rows, "headroom", t, p, prints)) if any(
            r["method"] == "headroom" for r in rows) else np.nan for p in range(n_plants)])
        per = {}
        for m in methods:
            if m == "headroom" or not any(r["method"] == m and r["task"] == t for r in rows):
                continue
            curves = np.array([_median_curve(rows, m, t, p, prints) for p in range(n_plants)])  # (plants, prints)
            last = curves[:, -1]
            k5 = min(5, prints)
            at5 = curves[:, k5 - 1]
            rew = np.array([_median_curve(rows, m, t, p, prints, "reward_mean")[-1] for p in range(n_plants)])
            sag = ff >= 2.0
            reach = head <= 1.0
            ok = np.isfinite(ff)  # plants where the feedforward print did not fail (a method failing counts as not halved)
            per[m] = {
                "dev_mean_mm_last": last.tolist(), f"dev_mean_mm_print{k5}": at5.tolist(),
                "median_all_plants_by_print": np.median(np.where(np.isnan(curves), np.inf, curves), axis=0).tolist(),
                "failed_plants_by_print": np.isnan(curves).sum(axis=0).tolist(),
                "change_vs_feedforward_last": (last / ff - 1).tolist(),
                "plants_halved_fraction": float(np.mean(last[ok] <= 0.5 * ff[ok])) if ok.any() else None,
                "plants_compared": int(ok.sum()),
                "reward_gain_where_ff_sags_2mm": (rew[sag] / ff_r[sag] - 1).tolist(),
                "within_1mm_by_print5_where_reachable": float(np.mean(at5[reach] <= 1.0)) if reach.any() else None,
            }
        out[t] = {"feedforward_dev_mean_mm": ff.tolist(), "feedforward_reward_mean": ff_r.tolist(),
                  "feedforward_diverged_plants": int(np.sum(~np.isfinite(ff))),
                  "headroom_dev_mean_mm": head.tolist(), "methods": per}
    return out


def _nanmedian(x) -> float:
    """Median of the finite values (NaN, without a warning, where there are none)."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def _nanmin(x) -> float:
    x = np.asarray(x, np.float64)
    return float(np.min(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def finite_or_null(x):
    """x with every non-finite float as None (JSON has no NaN or inf: a diverged print's
    deviation, a case without a finite value)."""
    if isinstance(x, dict):
        return {k: finite_or_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_null(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def plot(path: Path, rows: list[dict], tasks: list[str], n_plants: int, prints: int):
    """settled_deviation.png: per task, the median over plants of the per-plant median settled
    deviation against the prints used, per method; the headroom dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tasks), figsize=(max(6.0, 4.5 * len(tasks)), 4.0), squeeze=False)
    ks = np.arange(1, prints + 1)
    for ax, t in zip(axes[0], tasks):
        for m in sorted({r["method"] for r in rows if r["task"] == t}):
            curves = np.array([_median_curve(rows, m, t, p, prints) for p in range(n_plants)])
            med = np.array([_nanmedian(curves[:, k]) for k in range(prints)])
            if m == "headroom":
                ax.plot(ks, np.fmin.accumulate(med), "k--", label="headroom (search, true plant)")
            else:
                ax.plot(ks, med, "o-", ms=3, label=m)
        ax.set(title=t, xlabel="prints used", ylabel="settled deviation, mean (mm)", yscale="log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"held-out plants (median over {n_plants}); seeds: median per plant")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def json_row(row: dict) -> dict:
    """A results.json row: its numbers to 7 significant digits (a float32 print's precision)."""
    return {k: float(f"{v:.7g}") if isinstance(v, float) else v for k, v in finite_or_null(row).items()}


def write_results(path: Path, result: dict):
    """results.json: the header indented, then the rows as a table, "row_fields" naming the columns
    and one line per row (`json_row`; rows name their plant by index into "plants"); NaN written
    as null. `read_results` gives the rows back as dicts."""
    rows = [json_row(r) for r in result.get("rows", [])]
    fields = list(rows[0]) if rows else []
    head = json.dumps(finite_or_null({k: v for k, v in result.items() if k != "rows"}) | {"row_fields": fields},
                      indent=1)
    body = ",\n".join("  " + json.dumps([r.get(f) for f in fields]) for r in rows)
    path.write_text(head[:-2] + ',\n "rows": [\n' + body + "\n ]\n}\n")


def read_results(path) -> dict:
    """A results.json (`write_results`'s table, or rows already written as dicts) with its rows as dicts."""
    result = json.loads(Path(path).read_text())
    fields = result.pop("row_fields", None)
    if fields is not None:
        result["rows"] = [dict(zip(fields, r)) for r in result["rows"]]
    return result


def merge(cfg: EvalConfig, out_dir: Path) -> dict:
    """One results.json from runs of the same evaluation over different tasks (e.g. split over
    two device calls): their rows and walls joined, the summary and the plot made anew."""
    parts = [read_results(f) for f in cfg.merge]
    first = parts[0]
    for p in parts[1:]:
        same = {k: p["config"][k] for k in ("plants", "prints", "seeds", "headroom_pop", "n_steps", "correction_m")}
        if same != {k: first["config"][k] for k in same}:
            raise SystemExit(f"error: --merge: the runs differ in their settings {same}")
    rows = [r for p in parts for r in p["rows"]]
    rows = [r | {k: (np.nan if r[k] is None else r[k]) for k in ("dev_mean_mm", "dev_max_mm")} for r in rows]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    n_plants, prints = first["config"]["plants"], first["config"]["prints"]
    result = first | {"command": " && ".join(p["command"] for p in parts), "merged_from": list(cfg.merge),
                      "parts": [{k: p.get(k) for k in ("command", "machine", "config", "wall_s_total")} for p in parts],
                      "wall_s": {k: v for p in parts for k, v in p["wall_s"].items()},
                      "wall_s_total": sum(p["wall_s_total"] for p in parts),
                      "pretrained": {k: v for p in parts for k, v in p["pretrained"].items()},
                      "tasks_done": tasks, "summary": summarise(rows, tasks, n_plants, prints), "rows": rows}
    write_results(out_dir / "results.json", result)
    plot(out_dir / "settled_deviation.png", rows, tasks, n_plants, prints)
    print(f"[evaluate] merged {len(parts)} runs ({', '.join(tasks)}); wrote {out_dir / 'results.json'}")
    return result


def save(cfg: EvalConfig, out_dir: Path, rows: list, names: list, meta: dict, walls: dict, t_start: float) -> dict:
    """results.json of the tasks done so far (written after every task, so a run stopped part-way
    keeps what it measured)."""
    result = {
        "command": command("experiments.evaluate"),
        "machine": machine(),
        "config": dataclasses.asdict(cfg), "plants": plants_lib.heldout_plants(cfg.plants),
        "plants_note": "held-out split; each task prints at its registry speed (the plants' ve is not used)",
        "pretrained": meta, "wall_s": walls, "wall_s_total": time.time() - t_start,
        "tasks_done": names, "summary": summarise(rows, names, cfg.plants, cfg.prints), "rows": rows,
    }
    write_results(out_dir / "results.json", result)
    return result


def run(cfg: EvalConfig) -> dict:
    cfg = cfg.check().sized()
    out_dir = run_dir(cfg.out, "evaluate")
    if cfg.merge:
        return merge(cfg, out_dir)
    enable_compilation_cache()
    t_start = time.time()
    rows, walls, meta = [], {}, {}
    tasks = case_tasks(cfg)
    for task in tasks:
        env = case_env(task, cfg)
        nominal = env.make_params(task.plant())
        case = Case(env, nominal)
        state = None
        if cfg.pretrained is not None and "ddpg_ctx" in cfg.methods:
            state, m = pretrain.load(Path(cfg.pretrained) / task.name, env)
            meta[task.name] = {"pretrained": str(Path(cfg.pretrained) / task.name),
                               "pretrain_plants": m.get("plants"), "pretrain_rounds": m.get("rounds"),
                               "pretrain_prints_per_plant": m.get("prints_per_plant")}
            note = context_coverage_note(task.name, m, cfg.prints)
            if note:
                meta[task.name]["note"] = note
                print(f"[evaluate] warning: {note}", flush=True)
        vals, plas = heldout(cfg.plants, nominal.pla)
        lrn, seeds = make_learners(case, cfg, state)
        sc = env.sim_config
        print(f"[evaluate] {task.name}: {cfg.plants} held-out plants x {', '.join(f'{k} ({seeds[k]})' for k in lrn)} x "
              f"{cfg.prints} prints, ve {1e3 * env.ve:g} mm/s, N={sc.n_segments}, {sc.substeps} substeps/move on "
              f"{jax.devices()[0].platform}; ddpg_ctx {'pre-trained' if state is not None else 'NOT pre-trained'}",
              flush=True)
        t0 = time.time()
        res = rounds.run_rounds(env, nominal, plas, lrn, seeds, cfg.prints, jax.random.PRNGKey(cfg.seed),
                                tag=task.name)
        walls[task.name] = time.time() - t0
        rows += case_rows(task.name, res, lrn)
        done = [t.name for t in tasks if t.name in walls]
        for m in cfg.methods:
            if m not in LEARNERS:
                save(cfg, out_dir, rows, done, meta, walls, t_start)

                def keep(part, rows=rows, done=done):  # a run stopped part-way keeps the plants done
                    save(cfg, out_dir, rows + part, done, meta, walls, t_start)

                rows += protocol_rows(m, PROTOCOL_METHODS[m], case, task.name, vals, plas, cfg, on_plant=keep)
        result = save(cfg, out_dir, rows, done, meta, walls, t_start)
    names = [t.name for t in tasks]
    summary = result["summary"]
    plot(out_dir / "settled_deviation.png", rows, names, cfg.plants, cfg.prints)
    for t in names:
        s = summary[t]
        ff = _nanmedian(s["feedforward_dev_mean_mm"])
        for m, v in s["methods"].items():
            if m == "feedforward":
                continue
            print(f"[evaluate] {t}: {m} after {cfg.prints} prints {_nanmedian(v['dev_mean_mm_last']):.2f} mm settled "
                  f"(median over plants) vs noise-free feedforward {ff:.2f} mm; halved on "
                  f"{v['plants_halved_fraction'] or 0:.0%} of the {v['plants_compared']} plants the feedforward printed; "
                  f"headroom {_nanmedian(s['headroom_dev_mean_mm']):.2f} mm")
    print(f"[evaluate] wall {result['wall_s_total']:.0f} s on {jax.devices()[0].platform}; wrote {out_dir / 'results.json'}")
    return result


def main(argv=None):
    return run(parse(EvalConfig(), argv, __doc__.splitlines()[0]))


if __name__ == "__main__":
    main()
