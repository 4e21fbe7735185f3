"""The physics of the print: the hot PLA strand in MJX (material law, model, substep, print
schedules), its linear-cost chain solver (`fp_jax.sim.chain`) and a C MuJoCo twin
(`fp_jax.sim.mujoco_c`) for comparison with the usual tools.

    from fp_jax import sim
    f = sim.build(sim.SimConfig(n_segments=40), sim.PLA())
    state = sim.print_path(f, pla, sim.init(f, pla, start_xz), commands, settle_s=6.0, release_s=0.0)
"""

import contextlib as _contextlib
import io as _io
import sys as _sys

# mujoco-mjx prints "Failed to import warp / mujoco_warp" on import when its optional Warp
# backend is absent (fp_jax does not use it); other output of that import is passed on.
with _contextlib.redirect_stdout(_io.StringIO()) as _out:
    from mujoco import mjx as _mjx  # noqa: F401
_sys.stdout.write("".join(line for line in _out.getvalue().splitlines(True)
                          if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp"))))

from fp_jax.sim import cooling
from fp_jax.sim.material import FLOW_STOP_TIME_S, G, PLA, check, still_air, with_fan
from fp_jax.sim.model import Filament, SimConfig, build, mj_model, mjcf
from fp_jax.sim.schedule import (
    Schedule,
    concat,
    dwell,
    dwell_schedule,
    move,
    move_schedule,
    move_substeps,
    own_move_schedule,
    path_schedule,
    print_path,
    run_parts,
    run_schedule,
    settle,
    settle_schedule,
    step,
)
from fp_jax.sim.strand import (
    PARK_Z,
    FilamentState,
    body_lengths,
    centre_line,
    init,
    safe_norm,
    segment_ends,
    segment_lengths,
    segment_mask,
    straight_strand,
    tensions,
)

__all__ = [
    "FLOW_STOP_TIME_S", "G", "PARK_Z", "PLA", "Filament", "FilamentState", "Schedule", "SimConfig", "body_lengths",
    "build", "centre_line", "check", "concat", "cooling", "dwell", "dwell_schedule", "init", "mj_model", "mjcf",
    "move", "move_schedule", "move_substeps", "own_move_schedule", "path_schedule", "print_path", "run_parts", "run_schedule", "safe_norm", "segment_ends", "segment_lengths",
    "segment_mask", "settle", "settle_schedule", "step", "still_air", "straight_strand", "tensions", "with_fan",
]
