"""Time-step convergence of the MJX strand simulator on the leaning-line print.

Leaning line (0,0)->(15,40) mm as 10 feedforward moves at v = ve = 10 mm/s, PLA with a fixed
h = 250 W/(m^2 K) (a part-cooling fan), SimConfig(n_segments=32, segment_length=1.5 mm, the axial
element on), then settle 3 s (released at once). The substeps per move are refined 50 -> 100 ->
200 -> 400 with the settle substeps scaled alike (300 -> 2400). Reports the largest centre-line
node change between successive refinements in % of the strand length (a node is a material
point: each segment is exactly one segment length, emitted at the first substep past it, so a
node's birth moves by up to one substep), the largest distance of a node from the previous run's
centre line (the shape change), the largest neighbour gap and whether any substep exceeded
dt_max.
Writes <out>/convergence.json.

    python -m benchmarks.convergence [--substeps 50 100 200 400] [--out runs/bench_convergence]
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import parse, run_dir
from fp_jax import sim as F

END_XZ = (0.015, 0.04)  # m
N_MOVES = 10
SPEED = 0.01  # m/s, v = ve
SETTLE_S = 3.0
SETTLE_PER_MOVE_SUBSTEP = 6  # settle substeps = 6 x substeps per move (50 -> 300)


def line_commands(end_xz, v, n=N_MOVES):
    """Waypoints (n+1, 2) m and feedforward commands (n, 3) [x, z, v] along a straight line."""
    p = np.stack([np.linspace(0, end_xz[0], n + 1), np.linspace(0, end_xz[1], n + 1)], -1)
    return p, np.concatenate([p[1:], np.full((n, 1), v)], -1).astype(np.float32)


def polyline_distance(points, poly):
    """(n,) m: distance of each point (n, 2) from the polyline `poly` (k, 2)."""
    a, b = poly[:-1][None], poly[1:][None]
    ab = b - a
    t = np.clip(np.sum((points[:, None] - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-30), 0.0, 1.0)
    return np.min(np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1), axis=1)


def run_case(substeps: int, settle_substeps: int, pla: F.PLA):
    """Print and settle at the given substeps; returns (centre line (33,2) m, final state)."""
    sim = F.build(F.SimConfig(n_segments=32, segment_length=1.5e-3, substeps=substeps))
    p, cmds = line_commands(END_XZ, SPEED)

    @jax.jit
    def go(sim, pla, cmds):
        s = F.print_path(sim, pla, F.init(sim, pla, jnp.zeros(2)), cmds)
        s = F.settle(sim, pla, s, SETTLE_S, substeps=settle_substeps)
        return F.centre_line(sim, s), s

    nodes, s = jax.device_get(go(sim, pla, jnp.asarray(cmds)))
    return np.asarray(nodes), s


@dataclasses.dataclass(frozen=True)
class ConvergenceConfig:
    """The substep refinements and where the results go."""

    substeps: tuple[int, ...] = (50, 100, 200, 400)  # substeps per move, increasing
    out: str | None = None  # run directory (default runs/bench_convergence)

    def check(self):
        """ValueError naming the flag of the first bad setting; returns self."""
        if not self.substeps or any(k < 1 for k in self.substeps) or list(self.substeps) != sorted(set(self.substeps)):
            raise ValueError(f"--substeps must be increasing counts >= 1, got {self.substeps}")
        return self


def main(argv=None):
    args = parse(ConvergenceConfig(), argv, __doc__.splitlines()[0])
    out_dir = run_dir(args.out, "bench_convergence")
    pla = F.PLA(extrusion_speed=SPEED, h_conv=250.0)
    l_seg = 1.5e-3
    rows, prev = [], None
    for k in args.substeps:
        ks = SETTLE_PER_MOVE_SUBSTEP * k
        t0 = time.perf_counter()
        nodes, s = run_case(k, ks, pla)
        wall = time.perf_counter() - t0
        n_act = int(s.n_active)
        length = n_act * l_seg
        row = {
            "substeps_per_move": k,
            "settle_substeps": ks,
            "dt_move_s": float(np.linalg.norm(np.array(END_XZ)) / N_MOVES / SPEED / k),
            "dt_settle_s": SETTLE_S / ks,
            "n_active": n_act,
            "strand_length_m": length,
            "max_gap_m": float(s.max_gap),
            "max_gap_pct_segment": 100 * float(s.max_gap) / l_seg,
            "dt_exceeded": bool(s.dt_exceeded),
            "finite": bool(np.all(np.isfinite(nodes))),
            "tip_xz_m": nodes[n_act].tolist(),
            "wall_s_incl_compile": wall,
            "max_node_change_pct": None,
            "max_shape_change_pct": None,
        }
        if prev is not None:
            m = min(n_act, prev["n_active"]) + 1
            row["max_node_change_pct"] = float(
                100 * np.max(np.linalg.norm(nodes[:m] - prev["nodes"][:m], axis=-1)) / length)
            row["max_shape_change_pct"] = float(
                100 * np.max(polyline_distance(nodes[:n_act + 1], prev["nodes"][:prev["n_active"] + 1])) / length)
        print(row, flush=True)
        rows.append(row)
        prev = {"n_active": n_act, "nodes": nodes}
    print("\n| substeps/move | settle substeps | dt move (ms) | dt settle (ms) | segments | max node change vs "
          "previous (% of strand) | max shape change vs previous (% of strand) | max gap (% of segment) | dt_exceeded |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ch = "-" if r["max_node_change_pct"] is None else f"{r['max_node_change_pct']:.3f}"
        sh = "-" if r["max_shape_change_pct"] is None else f"{r['max_shape_change_pct']:.3f}"
        print(f"| {r['substeps_per_move']} | {r['settle_substeps']} | {1e3 * r['dt_move_s']:.2f} "
              f"| {1e3 * r['dt_settle_s']:.2f} | {r['n_active']} | {ch} | {sh} | {r['max_gap_pct_segment']:.3f} "
              f"| {r['dt_exceeded']} |")
    out = out_dir / "convergence.json"
    out.write_text(json.dumps({"end_xz_m": END_XZ, "speed_m_s": SPEED, "settle_s": SETTLE_S,
                               "n_segments": 32, "segment_length_m": l_seg, "rows": rows}, indent=2))
    print("wrote", out)


if __name__ == "__main__":
    main()
