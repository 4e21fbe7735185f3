"""Where one batched strand substep spends its time, stage by stage, on the default JAX device
(the GPU where there is one; the CPU runs it at toy size).

A batch of B fully extruded strands of N segments (a leaning straight strand, every connect
active, weight applied) goes through one substep (`fp_jax.sim.strand._substep`, vmapped) and,
separately jitted, through each stage of the chain solver's step (`fp_jax.sim.chain.step`):
position (kinematics, mass matrix, collision, compressed constraint rows), velocity (tendon
velocities, passive forces, RNE), acceleration (actuation, applied forces, M^-1 qfrc), the
Newton solve (warm start, one line search, constraint update) and the implicitfast integrator.
Model fields a substep changes per env (solref, geometry, armature, tendon springs, eq data,
timestep) are batched as in a training batch. Per stage: wall time per call (minimum over
`--repeats`), the XLA kernels of its compiled program (instructions outside fusions, loops
counted once), and from a `jax.profiler` trace of the timed calls the device events (kernel
launches on a GPU, XLA op executions on the CPU) and their total time. "substep - chain.step"
is the part before the physics (emission, cooling, the material law, the model update).

    python -m benchmarks.profile_gpu [--n 40] [--batch 8192] [--repeats 20] [--out runs/bench_profile]
    JAX_PLATFORMS=cpu python -m benchmarks.profile_gpu --n 8 --batch 4 --repeats 3     # toy size

Writes <out>/profile.json and the raw trace under <out>/trace/.
"""

from __future__ import annotations

import collections
import dataclasses
import gzip
import json
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.filament_bench import command, machine
from experiments.cli import parse, run_dir
from fp_jax import sim as F
from fp_jax.sim import chain
from fp_jax.sim import mjx_private as P
from fp_jax.sim.chain.step import fwd_acceleration, fwd_velocity
from fp_jax.sim.strand import _substep

BATCHED_MODEL_FIELDS = ("eq_solref", "geom_solref", "geom_size", "geom_pos", "body_ipos", "dof_armature",
                        "tendon_stiffness", "tendon_damping", "tendon_lengthspring", "eq_data")
_NOT_KERNELS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
                "replica-id", "opt-barrier"}


@dataclasses.dataclass(frozen=True)
class ProfileConfig:
    """Size of the batched substep and where the results go."""

    n: int = 40  # segments N
    batch: int = 8192  # vmapped strands B
    repeats: int = 20  # timed calls per stage (the minimum is kept; all are traced)
    trace: bool = True  # record a jax.profiler trace and count its device events per stage
    out: str | None = None  # run directory (default runs/bench_profile)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        if self.n < 2:
            raise ValueError(f"--n must be >= 2, got {self.n}")
        if self.batch < 1:
            raise ValueError(f"--batch must be >= 1, got {self.batch}")
        if self.repeats < 1:
            raise ValueError(f"--repeats must be >= 1, got {self.repeats}")
        return self


def batch_inputs(n: int, b: int):
    """(sim, pla, batched strand states (B,), batched model, model vmap axes, batched data)."""
    cfg = F.SimConfig(n_segments=n, segment_length=1e-3, substeps=1)
    sim, pla = F.build(cfg), F.PLA(extrusion_speed=0.01)
    s = F.straight_strand(sim, pla, jnp.zeros(2), 1.2, n, 150.0)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), s)
    m = sim.mjx_model
    dt = 2.5e-3
    k = jnp.linspace(0.5, 1.5, b)[:, None]  # env-to-env differences in the tendon springs
    fields = {f: jnp.broadcast_to(getattr(m, f), (b,) + getattr(m, f).shape) for f in BATCHED_MODEL_FIELDS}
    fields["tendon_stiffness"] = k * 1e-4
    fields["tendon_damping"] = k * 1e-4 * cfg.tau_num
    fields["dof_armature"] = fields["dof_armature"] + dt**2 * 1e-4
    mb = m.replace(**fields, opt=m.opt.replace(timestep=jnp.full(b, dt)))
    axes = jax.tree_util.tree_map(lambda _: None, m)
    axes = axes.replace(**{f: 0 for f in BATCHED_MODEL_FIELDS}, opt=axes.opt.replace(timestep=0))
    eq = jnp.concatenate([jnp.ones(n, bool), jnp.zeros(n, bool)])
    weight = jnp.zeros((n + 1, 6)).at[1:, 2].set(-9.81 * np.asarray(s.mass))
    d = s.data.replace(eq_active=eq, xfrc_applied=weight)
    db = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), d)
    return sim, pla, states, mb, axes, db


def stages(sim, pla, mb, axes, states, db):
    """{name: (jitted fn, args)} for the whole substep, chain.step and each of its stages."""
    lay = chain.layout(sim.mjx_model)
    method = chain.resolve_method(sim.cfg.tridiag)  # the block solve the substep runs on this backend
    vm = lambda f, *ax: jax.jit(jax.vmap(f, in_axes=(axes, *ax)))  # noqa: E731

    def position(m, d):
        return chain.fwd_position(m, d, lay)

    def velocity(m, d, ten):
        return fwd_velocity(m, d, ten)

    def acceleration(m, d):
        return fwd_acceleration(m, P.fwd_actuation(m, d))

    def solve(m, d, efc):
        return chain.solve(m, d, method, efc)

    def implicit(m, d, ten):
        return chain.implicit(m, d, method, ten)

    d_pos, efc, ten = vm(position, 0)(mb, db)
    d_vel = vm(velocity, 0, 0)(mb, d_pos, ten)
    d_acc = vm(acceleration, 0)(mb, d_vel)
    d_sol = vm(solve, 0, 0)(mb, d_acc, efc)
    substep = jax.jit(jax.vmap(lambda s: _substep(sim, pla, s, s.nozzle, jnp.float32(2.5e-3), jnp.bool_(False),
                                                  jnp.bool_(False))))
    return {
        "substep": (substep, (states,)),
        "chain.step": (vm(lambda m, d: chain.step(m, d, method), 0), (mb, db)),
        "position": (vm(position, 0), (mb, db)),
        "velocity": (vm(velocity, 0, 0), (mb, d_pos, ten)),
        "acceleration": (vm(acceleration, 0), (mb, d_vel)),
        "solve": (vm(solve, 0, 0), (mb, d_acc, efc)),
        "implicit": (vm(implicit, 0, 0), (mb, d_sol, ten)),
    }


def hlo_kernels(compiled_text: str) -> dict:
    """Instructions of a compiled XLA module that run as kernels: those outside fused
    computations other than parameters, constants, tuples and bitcasts (a loop body counts
    once), by opcode."""
    counts: collections.Counter = collections.Counter()
    inside_fused = False
    for line in compiled_text.splitlines():
        head = line.strip()
        if head.endswith("{") and ("computation" in head or head.startswith(("ENTRY", "%", "region", "wide"))):
            inside_fused = "fused" in head.split("(")[0] or "fusion" in head.split("(")[0]
            continue
        if inside_fused or "=" not in head:
            continue
        m = re.match(r"(?:ROOT )?%?[\w.\-]+ = [^ ]+(?: [^ ]+)*? ([a-z\-]+)\(", head)
        if m and m.group(1) not in _NOT_KERNELS:
            counts[m.group(1)] += 1
    return dict(counts)


def _device_events(trace_dir: Path) -> list[dict]:
    """Complete events ("ph": "X") of the perfetto trace the profiler wrote, each with its
    process name."""
    files = sorted(trace_dir.rglob("*.trace.json.gz")) or sorted(trace_dir.rglob("perfetto_trace.json.gz"))
    if not files:
        return []
    with gzip.open(files[-1], "rt") as f:
        tr = json.load(f)
    events = tr["traceEvents"] if isinstance(tr, dict) else tr
    pname = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    return [dict(e, process=pname.get(e.get("pid"), "")) for e in events if e.get("ph") == "X"]


def attribute(events: list[dict], windows, gpu: bool) -> dict:
    """Per stage (`windows`: the annotation names of its timed calls): device events inside
    those calls (us since the trace start) and their total duration. GPU: events of the GPU processes; CPU: the XLA op events of the host."""
    def is_device(e):
        p = e["process"].lower()
        if gpu:
            return "gpu" in p or "device" in p and "host" not in p
        return e.get("name", "") not in windows and "python" not in p and e.get("dur", 0) > 0 and \
            not e.get("name", "").startswith(("PjitFunction", "ExecuteHelper", "PjRt"))

    marks = [e for e in events if e.get("name") in windows]
    out = {}
    for name in windows:
        spans = [(e["ts"], e["ts"] + e["dur"]) for e in marks if e["name"] == name]
        inside = [e for e in events if is_device(e) and any(a <= e["ts"] <= b for a, b in spans)]
        out[name] = {"events": len(inside), "calls": len(spans), "events_per_call": len(inside) / max(len(spans), 1),
                     "event_us_per_call": sum(e.get("dur", 0) for e in inside) / max(len(spans), 1)}
    return out


def profile(cfg: ProfileConfig, trace_dir: Path | None) -> dict:
    sim, pla, states, mb, axes, db = batch_inputs(cfg.n, cfg.batch)
    progs = stages(sim, pla, mb, axes, states, db)
    rows = {}
    for name, (fn, args) in progs.items():
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        t_compile = time.perf_counter() - t0
        jax.block_until_ready(compiled(*args))
        rows[name] = {"compile_s": t_compile, "hlo_kernels": hlo_kernels(compiled.as_text()), "_compiled": compiled}
        rows[name]["hlo_kernel_count"] = sum(rows[name]["hlo_kernels"].values())
    windows = tuple(progs)  # the TraceAnnotation names of the timed calls

    def timed_calls():
        for name, (_, args) in progs.items():
            f = rows[name]["_compiled"]
            ts = []
            for _ in range(cfg.repeats):
                with jax.profiler.TraceAnnotation(name):
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(*args))
                    ts.append(time.perf_counter() - t0)
            rows[name]["wall_us_min"] = 1e6 * min(ts)
            rows[name]["wall_us_median"] = 1e6 * float(np.median(ts))

    if trace_dir is not None:
        with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
            timed_calls()
        gpu = jax.devices()[0].platform == "gpu"
        try:
            per = attribute(_device_events(trace_dir), windows, gpu)
        except (OSError, ValueError, KeyError) as e:  # a trace format this parser does not know: keep the timings
            per = {name: {"error": f"{type(e).__name__}: {e}"} for name in progs}
        for name in progs:
            rows[name]["trace"] = per[name]
    else:
        timed_calls()
    for r in rows.values():
        r.pop("_compiled")
    sub, step = rows["substep"]["wall_us_min"], rows["chain.step"]["wall_us_min"]
    rows["substep - chain.step"] = {"wall_us_min": sub - step}
    for r in rows.values():
        r["share_of_substep"] = r["wall_us_min"] / sub
        r["us_per_env_substep"] = r["wall_us_min"] / cfg.batch
    return rows


def table(rows: dict, batch: int) -> str:
    lines = [f"| stage | wall per call (us, batch {batch}) | share of the substep | us per env | XLA kernels "
             "| trace events per call | event time per call (us) |", "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        tr = r.get("trace", {})
        ev = f"{tr['events_per_call']:.0f}" if "events_per_call" in tr else "-"
        et = f"{tr['event_us_per_call']:.0f}" if "event_us_per_call" in tr else "-"
        lines.append(f"| {name} | {r['wall_us_min']:.0f} | {100 * r['share_of_substep']:.0f} % "
                     f"| {r['us_per_env_substep']:.3f} | {r.get('hlo_kernel_count', '-')} | {ev} | {et} |")
    return "\n".join(lines)


def main(argv=None):
    cfg = parse(ProfileConfig(), argv, __doc__.splitlines()[0])
    out = run_dir(cfg.out, "bench_profile")
    info = machine()
    print("machine:", info, flush=True)
    rows = profile(cfg, out / "trace" if cfg.trace else None)
    (out / "profile.json").write_text(json.dumps({
        "machine": info, "command": command("benchmarks.profile_gpu", argv), "seeds": None,
        "config": dataclasses.asdict(cfg), "device": str(jax.devices()[0]), "stages": rows}, indent=2))
    print(table(rows, cfg.batch))
    print("wrote", out / "profile.json")


if __name__ == "__main__":
    main()
