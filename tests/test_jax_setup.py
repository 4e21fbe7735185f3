"""Process-wide JAX settings (`fp_jax.jax_setup`): XLA's CPU flags and backend optimisation level."""

import os

import jax
import jax.numpy as jnp
import pytest

from fp_jax import jax_setup


def test_xla_cpu_flags_are_added_once_and_a_users_own_value_wins():
    every = lambda f: True  # noqa: E731  (as on a jaxlib whose XLA has every flag)
    env = {}
    flags = jax_setup.set_xla_cpu_flags(env, known=every)
    assert all(f in flags.split() for f in jax_setup.XLA_CPU_FLAGS) and env["XLA_FLAGS"] == flags
    assert jax_setup.set_xla_cpu_flags(env, known=every) == flags  # idempotent
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    assert jax_setup.set_xla_cpu_flags(env, known=every).split() == ["--xla_force_host_platform_device_count=4",
                                                                     *jax_setup.XLA_CPU_FLAGS]
    own = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert jax_setup.set_xla_cpu_flags(own, known=every).split() == ["--xla_cpu_use_fusion_emitters=true",
                                                                     *jax_setup.XLA_CPU_FLAGS[1:]]
    # a flag this jaxlib's XLA does not define is left out (XLA would abort the process on it)
    assert jax_setup.set_xla_cpu_flags({}, known=lambda f: f != jax_setup.XLA_CPU_FLAGS[0]).split() == [
        *jax_setup.XLA_CPU_FLAGS[1:]]
    off = {"FP_JAX_XLA_DEFAULTS": "0"}
    assert jax_setup.set_xla_cpu_flags(off) == "" and "XLA_FLAGS" not in off
    # importing fp_jax set them in this process (before its first computation)
    assert all(f.split("=")[0] in os.environ.get("XLA_FLAGS", "")
               for f in jax_setup.XLA_CPU_FLAGS if jax_setup.xla_knows_flag(f))


def test_xla_cpu_flags_only_for_the_jaxlib_that_has_them():
    """jaxlib 0.10's XLA has both CPU flags, 0.11's not (it aborts on the fusion-emitter flag);
    a flag outside the table is never added; this process, which imported fp_jax, parsed its
    flags (a computation runs)."""
    assert all(jax_setup.xla_knows_flag(f, "0.10.2") for f in jax_setup.XLA_CPU_FLAGS)
    assert not any(jax_setup.xla_knows_flag(f, "0.11.2") for f in jax_setup.XLA_CPU_FLAGS)
    assert not jax_setup.xla_knows_flag("--xla_cpu_no_such_flag=1", "0.10.2")
    assert float(jax.jit(lambda x: x + 1)(jnp.float32(1))) == 2.0


def test_backend_optimization_level_is_added_once_and_a_users_own_value_wins():
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    flags = jax_setup.set_backend_optimization_level(0, env)
    assert flags.split() == ["--xla_force_host_platform_device_count=4", "--xla_backend_optimization_level=0"]
    assert jax_setup.set_backend_optimization_level(2, env) == flags  # the first value stays
    own = {"XLA_FLAGS": "--xla_backend_optimization_level=3"}
    assert jax_setup.set_backend_optimization_level(0, own) == "--xla_backend_optimization_level=3"
    with pytest.raises(ValueError, match="0..3"):
        jax_setup.set_backend_optimization_level(4, {})


def test_optimized_compile_options_compile_and_agree():
    """`OPTIMIZED` is an option set XLA accepts per compile (an unknown option name raises) and
    a program compiled with it gives the numbers of the process's own compile of it."""
    f = lambda x: jnp.cumsum(jnp.sin(x) * x) / (1.0 + x)  # noqa: E731
    x = jnp.linspace(0.0, 3.0, 64)
    fast = jax.jit(f).lower(x).compile()
    opt = jax.jit(f).lower(x).compile(compiler_options=jax_setup.OPTIMIZED)
    assert jnp.allclose(fast(x), opt(x), rtol=1e-6, atol=1e-7)
    with pytest.raises(Exception, match="no_such_option"):
        jax.jit(f).lower(x).compile(compiler_options={"xla_no_such_option": 1})
