"""Test-session settings: one private persistent compilation cache for every test and subprocess.

Training code turns on ``config.train.compilation_cache_dir`` (the user's
``~/.cache/jgrasp/xla``); the environment variable wins over it
(:mod:`jgrasp.runtime.compile_cache`), so tests never write there. Set before
JAX is imported, so subprocesses inherit it too.
"""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "jgrasp-test-xla-cache")
)
