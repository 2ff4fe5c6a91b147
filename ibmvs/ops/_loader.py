"""Loading the compiled (C++/CUDA) extension of :mod:`ibmvs.ops._ext`: prebuilt or built on first use.

The kernels live in ``csrc/`` at the repository root. They are loaded lazily, on the first call of
:func:`available` or of an op:

1. the prebuilt module ``ibmvs._C`` that ``setup.py`` compiles (``pip install``), if it imports
   and was built against the running torch's major.minor version (and has CUDA when a GPU is
   visible and the JIT route could add it);
2. otherwise a JIT build of the same sources with ``torch.utils.cpp_extension.load`` and ninja,
   cached in ``$IBMVS_EXT_CACHE`` or ``~/.cache/ibmvs/ext-<hash>`` (the hash covers the sources,
   the torch, CUDA and Python versions and the build flags), so it compiles once (~1 min on a
   few cores; a notice is printed to stderr while it does).

Environment switches: ``IBMVS_NO_JIT=1`` skips step 2; ``IBMVS_FORCE_CUDA=1`` builds the CUDA
kernels in step 2 even without a visible GPU; ``IBMVS_NO_CUDA=1`` builds them never;
``IBMVS_JIT_VERBOSE=1`` shows the compiler's output.
"""
from __future__ import annotations

import hashlib
import importlib
import os
import sys
import threading
from pathlib import Path

import torch

_CSRC = Path(__file__).resolve().parents[2] / "csrc"
_CPP_SOURCES = ("ops.cpp", "ext.cpp", "epipolar_conv_cpu.cpp", "update_entropy_cpu.cpp")
_CUDA_SOURCES = ("epipolar_conv_cuda.cu", "update_entropy_cuda.cu")
_HEADERS = ("cpu_math.h", "epipolar_conv.h", "epipolar_geometry.h", "update_entropy.h")
_CXX_FLAGS = ["-O3", "-fno-trapping-math"]
_CUDA_FLAGS = ["-O3", "--expt-relaxed-constexpr"]

_lock = threading.RLock()
_module = None
_error: str | None = None
_tried = False
_notified = False
_cuda_error: str | None = None


def env_flag(name: str, default: bool = False) -> bool:
    """Whether the environment variable ``name`` is set to 1 / true / yes / on; ``default`` when it
    is unset or empty (so a switch that is on by default is turned off by 0 / false / no / off)."""
    value = os.environ.get(name, "").strip().lower()
    return default if not value else value in ("1", "true", "yes", "on")


def _torch_major_minor() -> str:
    return ".".join(torch.__version__.split("+")[0].split(".")[:2])


def _jit_wants_cuda() -> bool:
    if env_flag("IBMVS_NO_CUDA") or torch.version.cuda is None:
        return False
    from torch.utils.cpp_extension import CUDA_HOME

    if CUDA_HOME is None or not (Path(CUDA_HOME) / "bin" / "nvcc").exists():
        return False
    return env_flag("IBMVS_FORCE_CUDA") or torch.cuda.is_available()


def _load_prebuilt():
    """``(module, None)`` or ``(None, reason)`` for the ``ibmvs._C`` module built by setup.py."""
    try:
        mod = importlib.import_module("ibmvs._C")
    except ImportError as exc:  # not built, or built against another torch (undefined symbols)
        return None, f"no usable prebuilt ibmvs._C ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
    built = getattr(mod, "torch_version", "?")
    if built != _torch_major_minor():
        return None, f"prebuilt ibmvs._C was built for torch {built}, running {_torch_major_minor()}"
    digest = getattr(mod, "source_digest", "")
    if digest and _sources_present() and digest != "x" + _source_digest():
        return None, "prebuilt ibmvs._C is older than the sources in csrc/"
    return mod, None


def _sources_present() -> bool:
    return all((_CSRC / n).is_file() for n in _CPP_SOURCES + _CUDA_SOURCES + _HEADERS)


def _source_digest() -> str:
    """Digest of the csrc/ files (the recipe of setup.py's ``_source_digest``)."""
    digest = hashlib.sha256()
    for name in _CPP_SOURCES + _CUDA_SOURCES + _HEADERS:
        digest.update(name.encode())
        digest.update((_CSRC / name).read_bytes())
    return digest.hexdigest()[:16]


def _cache_dir(with_cuda: bool) -> Path:
    digest = hashlib.sha256(_source_digest().encode())
    for part in (torch.__version__, str(torch.version.cuda), sys.version, str(with_cuda), " ".join(_CXX_FLAGS),
                 " ".join(_CUDA_FLAGS)):
        digest.update(part.encode())
    root = os.environ.get("IBMVS_EXT_CACHE")
    if root:
        base = Path(root)
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ibmvs"
    return base / f"ext-{digest.hexdigest()[:16]}"


def _load_jit(with_cuda: bool | None = None, retry_cpu: bool = True):
    """``(module, None)`` or ``(None, reason)`` from a (cached) JIT build of ``csrc/``.

    ``with_cuda=None`` builds the CUDA kernels when :func:`_jit_wants_cuda`; a failed CUDA build
    is retried without them if ``retry_cpu`` (the reason of the failure is kept in ``_cuda_error``).
    """
    global _cuda_error
    missing = [n for n in _CPP_SOURCES + _CUDA_SOURCES + _HEADERS if not (_CSRC / n).is_file()]
    if missing:
        return None, f"sources not found in {_CSRC} (missing {missing[0]})"
    try:
        from torch.utils import cpp_extension
    except Exception as exc:  # pragma: no cover - torch always ships it
        return None, f"torch.utils.cpp_extension unavailable: {exc}"
    if not cpp_extension.is_ninja_available():
        return None, "ninja is not installed (pip install ninja), needed for the JIT build"
    if with_cuda is None:
        with_cuda = _jit_wants_cuda()
    build_dir = _cache_dir(with_cuda)
    name = f"ibmvs_ext_{build_dir.name[4:]}"
    sources = [str(_CSRC / n) for n in _CPP_SOURCES]
    if with_cuda:
        sources += [str(_CSRC / n) for n in _CUDA_SOURCES]
    defines = ["-DIBMVS_WITH_CUDA"] if with_cuda else []
    build_dir.mkdir(parents=True, exist_ok=True)
    if not any(build_dir.glob(f"{name}*.so")) and not any(build_dir.glob(f"{name}*.pyd")):
        kind, eta = ("C++/CUDA", "a few minutes") if with_cuda else ("C++", "~1 min")
        print(f"ibmvs: compiling the {kind} extension (first use, {eta}) into {build_dir} ...",
              file=sys.stderr, flush=True)
    try:
        mod = cpp_extension.load(
            name=name,
            sources=sources,
            extra_cflags=_CXX_FLAGS + defines,
            extra_cuda_cflags=_CUDA_FLAGS + defines,
            extra_include_paths=[str(_CSRC)],
            build_directory=str(build_dir),
            with_cuda=with_cuda,
            verbose=env_flag("IBMVS_JIT_VERBOSE"),
        )
    except Exception as exc:
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        reason = f"JIT build failed: {first[:200]} (IBMVS_JIT_VERBOSE=1 shows the compiler output)"
        if with_cuda:
            _cuda_error = reason
            if retry_cpu:
                return _load_jit(with_cuda=False)
        return None, reason
    return mod, None


def _load():
    """The compiled module, loading it on first use; ``(module or None, reason or None)``."""
    global _module, _error, _tried
    with _lock:
        if _tried:
            return _module, _error
        _tried = True
        mod, reason = _load_prebuilt()
        if mod is not None and not mod.has_cuda() and _jit_wants_cuda() and not env_flag("IBMVS_NO_JIT"):
            jit, _ = _load_jit(with_cuda=True, retry_cpu=False)  # the prebuilt one has no CUDA kernels
            mod = jit or mod
        if mod is None:
            if env_flag("IBMVS_NO_JIT"):
                reason = f"{reason}; JIT build disabled by IBMVS_NO_JIT"
            else:
                mod, jit_reason = _load_jit()
                reason = None if mod is not None else f"{jit_reason}; {reason}"
        _module, _error = mod, reason
        return _module, _error


def available(required: bool = False) -> bool:
    """Whether the compiled extension can be used (loads or builds it on the first call).

    Args:
        required: raise ``ImportError`` with the reason when it cannot be loaded (backend
            ``'ext'``); otherwise return False and print a one-line notice once (``'auto'``),
            also when a GPU is visible but the loaded build has no CUDA kernels.
    """
    global _notified
    mod, reason = _load()
    if mod is not None:
        if required or mod.has_cuda() or not torch.cuda.is_available():
            return True
        # 'auto' on a GPU machine with a CPU-only build: the reference's CUDA path beats failing
        reason = "it was built without CUDA kernels and a GPU is visible"
        if _cuda_error:
            reason += f"; CUDA {_cuda_error}"
    elif required:
        raise ImportError(f"ibmvs: compiled extension unavailable ({reason})")
    with _lock:
        if not _notified:
            _notified = True
            print(f"ibmvs: compiled extension unavailable ({reason}); using the pure-PyTorch path",
                  file=sys.stderr, flush=True)
    return False


def has_cuda() -> bool:
    """Whether the loaded extension contains the CUDA kernels (False when it is unavailable)."""
    mod, _ = _load()
    return mod is not None and bool(mod.has_cuda())


def compiled_module(device: torch.device):
    """The loaded module for tensors on ``device`` (ImportError / RuntimeError / ValueError saying why not)."""
    mod, reason = _load()
    if mod is None:
        raise ImportError(f"ibmvs: compiled extension unavailable ({reason})")
    if device.type == "cuda" and not mod.has_cuda():
        raise RuntimeError("ibmvs: the compiled extension was built without CUDA kernels; rebuild it with nvcc "
                           "available (or IBMVS_FORCE_CUDA=1), or use backend='torch'")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"ibmvs: the compiled extension supports CPU and CUDA tensors, got {device}")
    return mod


def reset_for_tests() -> None:
    """Forget the loaded module and the one-time notice (tests only)."""
    global _module, _error, _tried, _notified, _cuda_error
    with _lock:
        _module, _error, _tried, _notified, _cuda_error = None, None, False, False, None
