"""Every use of MuJoCo MJX's private API (`mujoco.mjx._src`, `Data._impl`, private solver and
collision functions) goes through this module, so an MJX upgrade has one place to check.

The chain solver reuses MJX's own pipeline stages and solver pieces (collision, the Newton line
search, the constraint update, the integrator's `_advance`, the smooth stages and `make_m` where
a layout is outside `fp_jax.sim.chain.smooth`) and reads the
`_impl` fields where MJX keeps efc/ten Jacobians and the mass matrix. These are not public and
change between MJX releases: `check_version` refuses a version this code was not checked
against and names what to re-check.
"""

from __future__ import annotations

import importlib.metadata

SUPPORTED = ((3, 17),)
"""(major, minor) releases of mujoco-mjx whose private API this module was checked against."""

USED = (
    "mjx._src.{collision_driver,constraint,forward,math,smooth,solver,support,types}",
    "solver._linesearch, solver._update_constraint, solver._rescale, solver.Context",
    "constraint._kbi, forward._advance, forward.fwd_actuation",
    "collision_driver._numeric, _geom_groups, _COLLISION_FUNC, geom_pairs, make_condim, collision",
    "Data._impl.{M, efc_J, efc_D, efc_aref, efc_pos, efc_margin, efc_frictionloss, efc_force, nefc,"
    " contact, ten_J, ten_velocity, actuator_velocity, actuator_moment}",
    "Data._impl.{cinert, crb} (written by fp_jax.sim.chain.smooth)",
    "Model._impl.{dof_hasfrictionloss, tendon_hasfrictionloss}, Model.opt._impl.has_fluid_params",
)


def check_version(version: str | None = None) -> tuple[int, int]:
    """Raise ImportError unless mujoco-mjx `version` (default: the installed one) is a release
    this module supports; returns its (major, minor)."""
    v = version or importlib.metadata.version("mujoco-mjx")
    try:
        mm = tuple(int(p) for p in v.split(".")[:2])
    except ValueError as e:
        raise ImportError(f"fp_jax.sim.mjx_private: cannot read the mujoco-mjx version {v!r}") from e
    if mm not in SUPPORTED:
        raise ImportError(
            f"fp_jax.sim.mjx_private: mujoco-mjx {v} is not a supported release "
            f"({', '.join('%d.%d' % s for s in SUPPORTED)}). The chain solver uses MJX's private API; "
            "re-check these against the new release's sources, then add it to SUPPORTED: "
            + "; ".join(USED))
    return mm


check_version()

from mujoco.mjx._src import collision_driver, constraint, forward, math, smooth, solver, support  # noqa: E402,F401
from mujoco.mjx._src.types import (  # noqa: E402,F401
    ConeType,
    DisableBit,
    EqType,
    IntegratorType,
    JointType,
    SolverType,
    TrnType,
    WrapType,
)

# private functions, under the names the chain solver uses
kbi = constraint._kbi
linesearch = solver._linesearch
update_constraint = solver._update_constraint
rescale = solver._rescale
Context = solver.Context
advance = forward._advance
fwd_actuation = forward.fwd_actuation
numeric = collision_driver._numeric
geom_groups = collision_driver._geom_groups
COLLISION_FUNC = collision_driver._COLLISION_FUNC
geom_pairs = collision_driver.geom_pairs
make_condim = collision_driver.make_condim
collision = collision_driver.collision


def impl(x):
    """The private `_impl` part of an mjx.Data, mjx.Model or mjx.Option."""
    return x._impl


def replace_impl(d, **fields):
    """`d` with private `_impl` fields replaced (e.g. `replace_impl(d, efc_J=rows)`)."""
    return d.tree_replace({f"_impl.{k}": v for k, v in fields.items()})
