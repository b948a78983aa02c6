"""JAX's persistent compilation cache for training, evaluation and sweeps.

A train step compiles in tens of seconds on a laptop CPU (``make bench-train``);
the same program (same model, shapes, devices, XLA flags and jax version) is
compiled again by every repeated seed, resumed run, ``make eval`` and sweep
group. With the cache on, those read the compiled executable from disk
instead (content-addressed by JAX: a changed model or flag is a new entry, never
a stale hit). ``config.train.compilation_cache_dir`` names the folder; ``""``
turns it off. ``JAX_COMPILATION_CACHE_DIR`` in the environment wins over the config.
"""

from __future__ import annotations

import os

import jax
from jax.experimental.compilation_cache import compilation_cache

MAX_BYTES = 4 << 30  # least-recently-used entries are evicted past this size


def default_dir() -> str:
    """``$XDG_CACHE_HOME/jgrasp/xla`` (``~/.cache/jgrasp/xla``)."""
    return os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache"), "jgrasp", "xla"
    )


def enable(cache_dir: str | None) -> str | None:
    """Points JAX's persistent cache at ``cache_dir`` (created); the folder in use, or None if off.

    ``JAX_COMPILATION_CACHE_DIR`` wins over ``cache_dir``; with neither (``""``/``None``)
    the cache is off for what compiles from now on.

    Programs that compile in under a second are not stored (they are cheaper to
    compile than to read back). Takes effect even after earlier compilations in
    this process (JAX fixes its cache folder at the first compile otherwise). JAX
    trusts what the folder holds: keep it private to the user.
    """
    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or cache_dir
    if not path:
        if jax.config.jax_compilation_cache_dir:  # on from an earlier run in this process: off now
            use(None)
        return None
    path = os.path.abspath(os.path.expanduser(path))
    os.makedirs(path, exist_ok=True)
    if jax.config.jax_compilation_cache_dir != path:
        use(path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return path


def use(path: str | None) -> None:
    """Switches JAX's cache folder to ``path`` (``None``: no cache) from now on, in this process."""
    compilation_cache.set_cache_dir(path)
    compilation_cache.reset_cache()
