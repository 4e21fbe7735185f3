"""Shared test setup: persistent compilation cache, CPU determinism."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from fp_jax.jax_setup import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
