"""fp_jax: vision-assisted arm motion planning for freeform 3D printing, in JAX.

Data flows one way: desired curve -> references and feedforward actions -> MJX filament model
-> camera / rasteriser -> state and reward -> DDPG with state references -> actions.
"""

__version__ = "0.1.0"
