"""The strand's `mjx.step` at linear cost in N: compressed constraint and tendon rows
(`rows`), block-tridiagonal solves (`tridiag`) and the pipeline that uses them (`step`)."""

from fp_jax.sim.chain.rows import Rows, blocks, blocks_dense, compress, layout, validate
from fp_jax.sim.chain.step import (
    SOLVERS,
    fwd_position,
    implicit,
    mass_blocks,
    physics_step,
    solve,
    step,
)
from fp_jax.sim.chain.tridiag import BLOCK, METHODS, resolve_method, tridiag_solve

__all__ = ["BLOCK", "METHODS", "SOLVERS", "Rows", "blocks", "blocks_dense", "compress", "fwd_position", "implicit",
           "layout", "mass_blocks", "physics_step", "resolve_method", "solve", "step", "tridiag_solve",
           "validate"]
