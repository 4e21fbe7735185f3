"""fp_jax: vision-assisted arm motion planning for freeform 3D printing, in JAX.

Data flows one way: desired curve -> references and feedforward actions -> MJX filament model
-> camera / rasteriser -> state and reward -> DDPG with state references -> actions.
"""

from fp_jax.jax_setup import set_xla_cpu_flags

set_xla_cpu_flags()  # before the CPU backend starts (see fp_jax.jax_setup.XLA_CPU_FLAGS)

__version__ = "0.1.0"
