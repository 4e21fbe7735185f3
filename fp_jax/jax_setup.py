"""Process-wide JAX settings that experiments and tests share.

Only the persistent compilation cache lives here: MJX programs take 10-20 s to compile on a CPU,
and the cache makes the second run of a test or experiment pay that once.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

_DEFAULT_CACHE = Path(__file__).resolve().parents[1] / ".jax_cache"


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
