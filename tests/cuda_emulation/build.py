"""Build the ibmvs extension with its CUDA sources compiled for the host (see cuda_emulation.h).

:func:`load` returns a module with the API of ``ibmvs._C`` in which every op runs the CUDA
kernels of ``csrc/*.cu`` on CPU tensors (one host thread per CUDA thread), plus
``emulated_launches()`` / ``clear_emulated_launches()``. Used by tests/test_cuda_emulated.py.

The .cu files are rewritten mechanically before compiling; each rewrite must match exactly the
number of places it expects, so a change of the kernels' syntax that the rewrite would miss stops
the build with a message instead of compiling something else.
"""
from __future__ import annotations

import hashlib
import itertools
import os
import re
from pathlib import Path

HERE = Path(__file__).resolve().parent
CSRC = HERE.parents[1] / "csrc"
CUDA_SOURCES = ("epipolar_conv_cuda.cu", "update_entropy_cuda.cu")
CPP_SOURCES = ("ops.cpp", "ext.cpp", "epipolar_conv_cpu.cpp", "update_entropy_cpu.cpp")
FLAGS = ["-O1", "-DIBMVS_WITH_CUDA", "-DIBMVS_CUDA_EMULATION", "-Wno-unknown-pragmas"]
ASAN_FLAGS = ["-fsanitize=address", "-fno-omit-frame-pointer"]

_CUDA_INCLUDE = re.compile(r"^#include <c10/cuda/\w+\.h>\n", re.M)
# kernel<<<grid, block, shared, stream>>>(   with `kernel` a name or a template-id
_LAUNCH = re.compile(r"([A-Za-z_]\w*(?:<[^<>;]*>)?)<<<([^<>;]*)>>>\(")
_DYNAMIC_SHARED = re.compile(r"extern __shared__ __align__\(16\) unsigned char (\w+)\[\];")
_STATIC_SHARED = re.compile(r"__shared__ (\w+) (\w+)\[(\w+)\];")


class RewriteError(RuntimeError):
    pass


def rewrite(text: str, name: str) -> str:
    """``text`` of a .cu file as host C++ for cuda_emulation.h."""

    def sub(pattern, repl, s, what):
        out, n = pattern.subn(repl, s)
        if n == 0:
            raise RewriteError(f"{name}: no {what} found to rewrite")
        return out

    text = sub(_CUDA_INCLUDE, "\n", text, "c10/cuda include")  # keeps the line numbers
    text = sub(_LAUNCH, r"::ibmvs_emu::launch(\2, \1)(", text, "kernel launch")
    if "<<<" in text or ">>>" in text:
        raise RewriteError(f"{name}: a kernel launch the rewrite does not understand is left")
    if "extern __shared__" in text:
        text = sub(_DYNAMIC_SHARED, r"unsigned char* \1 = ::ibmvs_emu::dynamic_shared();", text,
                      "dynamic shared array")
    declaration = itertools.count()
    text = _STATIC_SHARED.sub(
        lambda m: f"{m[1]}* {m[2]} = ::ibmvs_emu::block_shared<{m[1]}>({next(declaration)}, {m[3]});", text)
    if "__shared__" in text:
        raise RewriteError(f"{name}: a __shared__ declaration the rewrite does not understand is left")
    return f'#include "cuda_emulation.h"\n#line 1 "{name}"\n' + text


def load(verbose: bool = False, sanitize: bool = False):
    """The emulated build of csrc/ (compiled once per source digest, ~1 min on 2 cores, then cached).

    ``sanitize``: built with AddressSanitizer (importable only in a process started with libasan
    preloaded, see :func:`asan_environment`).
    """
    return _build("ibmvs_cuda_emulated" + ("_asan" if sanitize else ""), [CSRC / n for n in CUDA_SOURCES],
                  [CSRC / n for n in CPP_SOURCES], verbose, ASAN_FLAGS if sanitize else [])


def load_selftest(verbose: bool = False):
    """The faulty and correct kernels of selftest_kernels.cu, emulated the same way."""
    return _build("ibmvs_cuda_emulation_selftest", [HERE / "selftest_kernels.cu"], [], verbose)


def _build(prefix: str, cuda_sources: list[Path], cpp_sources: list[Path], verbose: bool, extra: list[str] | None = None):
    extra = extra or []
    import torch
    from torch.utils import cpp_extension

    digest = hashlib.sha256()
    for path in cuda_sources + cpp_sources + sorted(CSRC.glob("*.h")) + [HERE / "cuda_emulation.h", Path(__file__)]:
        digest.update(path.name.encode() + path.read_bytes())
    digest.update((torch.__version__ + " ".join(FLAGS + extra)).encode())
    tag = digest.hexdigest()[:16]
    root = os.environ.get("IBMVS_EXT_CACHE") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ibmvs"
    build_dir = Path(root) / f"{prefix}-{tag}"
    src_dir = build_dir / "src"
    src_dir.mkdir(parents=True, exist_ok=True)
    sources = []
    for path in cuda_sources:
        out = src_dir / (path.stem + "_emulated.cpp")
        text = rewrite(path.read_text(), path.name)
        if not out.is_file() or out.read_text() != text:
            out.write_text(text)
        sources.append(str(out))
    return cpp_extension.load(
        name=f"{prefix}_{tag}",
        sources=sources + [str(p) for p in cpp_sources],
        extra_cflags=FLAGS + extra,
        extra_ldflags=[f for f in extra if f.startswith("-fsanitize")],
        extra_include_paths=[str(HERE), str(CSRC)],
        build_directory=str(build_dir),
        with_cuda=False,
        verbose=verbose,
    )
