"""Process-wide JAX settings (`fp_jax.jax_setup`): XLA's CPU flags."""

import os

from fp_jax import jax_setup


def test_xla_cpu_flags_are_added_once_and_a_users_own_value_wins():
    env = {}
    flags = jax_setup.set_xla_cpu_flags(env)
    assert all(f in flags.split() for f in jax_setup.XLA_CPU_FLAGS) and env["XLA_FLAGS"] == flags
    assert jax_setup.set_xla_cpu_flags(env) == flags  # idempotent
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    assert jax_setup.set_xla_cpu_flags(env).split() == ["--xla_force_host_platform_device_count=4",
                                                        *jax_setup.XLA_CPU_FLAGS]
    own = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert jax_setup.set_xla_cpu_flags(own).split() == ["--xla_cpu_use_fusion_emitters=true",
                                                        *jax_setup.XLA_CPU_FLAGS[1:]]
    off = {"FP_JAX_XLA_DEFAULTS": "0"}
    assert jax_setup.set_xla_cpu_flags(off) == "" and "XLA_FLAGS" not in off
    # importing fp_jax set them in this process (before its first computation)
    assert all(f.split("=")[0] in os.environ.get("XLA_FLAGS", "") for f in jax_setup.XLA_CPU_FLAGS)
