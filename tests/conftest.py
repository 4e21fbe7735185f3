"""Shared test setup: persistent compilation cache, XLA's backend optimisation level, CPU
determinism."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from fp_jax.jax_setup import enable_compilation_cache, set_backend_optimization_level  # noqa: E402

enable_compilation_cache()
# The suite is compile-bound and its programs run briefly: at XLA's backend level 0 it took
# 560-630 s instead of 840 s on a 2-core CPU (fp_jax.jax_setup.BACKEND_OPT_FLAG); run-heavy programs
# ask for jax_setup.OPTIMIZED. FP_JAX_TEST_XLA_OPT=3 runs the suite at XLA's default level.
set_backend_optimization_level(int(os.environ.get("FP_JAX_TEST_XLA_OPT", "0")))


@pytest.fixture(scope="module")
def rigs():
    """Synthetic cameras (MuJoCo offscreen): a clean one and a noisy, blurred one."""
    from fp_jax.perception.render import RenderConfig, SyntheticCamera

    clean = SyntheticCamera(RenderConfig())
    noisy = SyntheticCamera(RenderConfig(noise_std=6.0, blur_sigma_px=0.6))
    yield {"clean": clean, "noisy": noisy}
    clean.close()
    noisy.close()
