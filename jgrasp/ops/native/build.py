"""Compiles ``conv.cc``, ``group_norm.cc`` and ``local_attention.cc`` into
:func:`library.library_path` for this environment.

``python -m jgrasp.ops.native.build`` (the Makefile's set-up runs it). Needs a
C++17 compiler (``$CXX``, default ``g++``), jaxlib's FFI headers
(``jax.ffi.include_dir()``) and oneDNN 3.x headers and ``libdnnl``: by default
from the ``onednn-cpu-gomp`` / ``onednn-devel-cpu-gomp`` wheels in this
environment (``<prefix>/include``, ``<prefix>/lib``), else ``$DNNL_ROOT``.
Exits non-zero with the compiler's message when the build fails; the model
then runs its convolutions, GroupNorms and Eq. 11 on XLA (``conv_impl="auto"``,
``norm_impl="auto"``) or refuses (``conv_impl="onednn"``, ``norm_impl="native"``).
``group_norm.cc``'s and ``local_attention.cc``'s loops are compiled for AVX-512,
AVX2 and baseline x86-64 (``target_clones``), picked when the library loads, so
the library also runs on a CPU other than the one that built it.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile

import jax

from jgrasp.ops.native import library


def dnnl_root() -> pathlib.Path:
    """``$DNNL_ROOT``, else this environment's prefix (where the PyPI wheels put oneDNN)."""
    return pathlib.Path(os.environ.get("DNNL_ROOT", sys.prefix))


def compile_command(output: pathlib.Path) -> list[str]:
    root = dnnl_root()
    lib = root / "lib"
    return [
        os.environ.get("CXX", "g++"),
        "-O3",
        "-std=c++17",
        "-fPIC",
        # GroupNorm's SiLU loops clamp before a float -> int conversion, which GCC will not
        # speculate while FP traps are observable: without this flag its AVX2 clones stay scalar
        # (AVX-512's masks vectorize them anyway). Values are unchanged (no fast-math).
        "-fno-trapping-math",
        "-shared",
        # GNU OpenMP, oneDNN's runtime: its team size per convolution, GroupNorm's and Eq. 11's
        # parallel loops
        "-fopenmp",
        "-Wall",
        "-o",
        str(output),
        *(str(source) for source in library.SOURCES),
        # -isystem: jaxlib's and oneDNN's headers warn under -Wall; ours must not.
        "-isystem",
        jax.ffi.include_dir(),
        "-isystem",
        str(root / "include"),
        f"-L{lib}",
        "-ldnnl",
        f"-Wl,-rpath,{lib}",
    ]


def build(output: pathlib.Path | None = None, verbose: bool = False) -> pathlib.Path:
    """Compiles the library to ``output`` (default :func:`library.library_path`) atomically.

    Raises:
      RuntimeError: headers or ``libdnnl`` missing, or the compiler failed (its output included).
    """
    output = output or library.library_path()
    root = dnnl_root()
    header = root / "include" / "oneapi" / "dnnl" / "dnnl.hpp"
    if not header.exists():
        raise RuntimeError(
            f"oneDNN headers not found at {header}: pip install onednn-devel-cpu-gomp, "
            "or set DNNL_ROOT to a oneDNN 3.x install"
        )
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=output.parent, suffix=".so", delete=False) as tmp:
        partial = pathlib.Path(tmp.name)
    cmd = compile_command(partial)
    if verbose:
        print(shlex.join(cmd))
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        partial.unlink(missing_ok=True)
        raise RuntimeError(f"building {output} failed:\n{shlex.join(cmd)}\n{result.stderr}")
    os.replace(partial, output)
    return output


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=pathlib.Path, default=None)
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    try:
        path = build(args.output, args.verbose)
    except RuntimeError as e:
        print(f"jgrasp: native kernels not built: {e}", file=sys.stderr)
        return 1
    print(f"jgrasp: built {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
