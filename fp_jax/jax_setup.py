"""Process-wide JAX settings that experiments and tests share.

The persistent compilation cache (MJX programs take 5-25 s to compile on a CPU, and the cache
makes the second run of a test or experiment pay that once) and XLA's CPU flags (`XLA_CPU_FLAGS`,
set in XLA_FLAGS when `fp_jax` is imported, before the CPU backend starts).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

_DEFAULT_CACHE = Path(__file__).resolve().parents[1] / ".jax_cache"

# XLA's CPU backend (GPUs ignore xla_cpu_* flags), measured on a 2-core CPU:
# - its legacy loop emitter instead of the MLIR fusion emitters: a 10-move semicircle print
#   compiles in 4.4 s instead of 6.9 s (runs in 1.0 s either way) and a reverse-mode program of
#   32 substeps in 14 s instead of 24 s;
# - no YNNPACK library fusions (an empty list of fusion types): XLA hands small reductions and
#   dots to YNNPACK, whose per-call cost dwarfs the strand's (3 x 3)-block work (one contact-frame
#   product took 160 us a substep in a batch of 4 envs); the semicircle print runs in 0.94 s
#   instead of 1.11 s, and a batch of 4 in 2.9 s instead of 3.6 s.
XLA_CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_cpu_experimental_ynn_fusion_type=")


# The jaxlib releases whose XLA has each flag (XLA aborts the process on an unknown flag in
# XLA_FLAGS, and a removed flag's name stays in the library as a proto field, so the library
# cannot be searched for it): both were measured on jaxlib 0.10; jaxlib 0.11 aborts on the first.
XLA_CPU_FLAGS_BEFORE = {"--xla_cpu_use_fusion_emitters": (0, 11), "--xla_cpu_experimental_ynn_fusion_type": (0, 11)}


def xla_knows_flag(flag: str, jaxlib_version: str | None = None) -> bool:
    """Whether the installed (or the given) jaxlib's XLA has `flag` of `XLA_CPU_FLAGS` (a name
    "--xla_cpu_foo" or "--xla_cpu_foo=value"); False for a flag not in `XLA_CPU_FLAGS_BEFORE`."""
    import jaxlib  # the package only: no backend starts

    before = XLA_CPU_FLAGS_BEFORE.get(flag.split("=")[0])
    version = tuple(int(p) for p in (jaxlib_version or jaxlib.__version__).split(".")[:2])
    return before is not None and version < before


def set_xla_cpu_flags(environ=os.environ, known=xla_knows_flag) -> str:
    """Add each of `XLA_CPU_FLAGS` that this jaxlib's XLA knows (`known`) to environ["XLA_FLAGS"]
    unless XLA_FLAGS already sets that flag (a user's own value wins); `FP_JAX_XLA_DEFAULTS=0`
    leaves XLA_FLAGS alone. Takes effect only before the process's first JAX computation.
    Returns the XLA_FLAGS value."""
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("FP_JAX_XLA_DEFAULTS", "1") != "0":
        for flag in XLA_CPU_FLAGS:
            if flag.split("=")[0] not in flags and known(flag):
                flags = f"{flags} {flag}".strip()
        environ["XLA_FLAGS"] = flags
    return flags


# XLA's backend (LLVM) optimisation level. XLA's default is 3; at 0, measured on a 2-core CPU, a
# reverse-mode program of 32 substeps compiles in 10 s instead of 15-17 s and runs 1.8x slower, a
# forward print up to 3.2x slower. A process whose programs compile for longer than they run
# (the test suite: backend compile was 1050 s of its 1630 s) is faster at 0; `OPTIMIZED` is the
# per-compile option (`jax.jit(f, compiler_options=OPTIMIZED)`) that gives a run-heavy program of
# such a process the default level back.
BACKEND_OPT_FLAG = "--xla_backend_optimization_level"
OPTIMIZED = {"xla_backend_optimization_level": 3}


def set_backend_optimization_level(level: int, environ=os.environ) -> str:
    """Add `BACKEND_OPT_FLAG`=level to environ["XLA_FLAGS"] unless XLA_FLAGS already sets it (a
    user's own value wins). Takes effect only before the process's first JAX computation.
    Returns the XLA_FLAGS value."""
    if not 0 <= int(level) <= 3:
        raise ValueError(f"XLA's backend optimisation level is 0..3, got {level!r}")
    flags = environ.get("XLA_FLAGS", "")
    if BACKEND_OPT_FLAG not in flags:
        flags = f"{flags} {BACKEND_OPT_FLAG}={int(level)}".strip()
        environ["XLA_FLAGS"] = flags
    return flags


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (default: `<repo>/.jax_cache`, git-ignored).

    `FP_JAX_CACHE_DIR` overrides the folder. Returns the folder used.
    """
    folder = Path(path or os.environ.get("FP_JAX_CACHE_DIR", _DEFAULT_CACHE))
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
