"""Install the ``ibmvs`` library and the ``ibmvs`` command.

The Click application lives in the top-level ``cli/`` folder and is installed as the package
``ibmvs_cli`` so that it cannot shadow anybody else's ``cli`` module.
"""
import os
import sys

from setuptools import find_packages, setup

VERSION = "0.1.0"

# ---------------------------------------------------------------------------------------------------
# Optional compiled extension ``ibmvs._C`` (csrc/): C++ always, CUDA when the installed torch has
# CUDA and nvcc is found. IBMVS_BUILD_EXT=0 skips it, IBMVS_FORCE_CUDA=1 forces the CUDA kernels.
# A failed build only prints a warning: at run time ibmvs then JIT-compiles csrc/ or falls back to
# the pure-PyTorch ops (see ibmvs/ops/_loader.py).
_CPP_SOURCES = ["ops.cpp", "ext.cpp", "epipolar_conv_cpu.cpp", "update_entropy_cpu.cpp"]
_CUDA_SOURCES = ["epipolar_conv_cuda.cu", "update_entropy_cuda.cu"]
_HEADERS = ["cpu_math.h", "epipolar_conv.h", "epipolar_geometry.h", "update_entropy.h"]


def _source_digest() -> str:
    """Digest of csrc/ (same recipe as ibmvs.ops._loader._source_digest): a stale prebuilt module is
    recognised at run time in a source checkout and replaced by a JIT build."""
    import hashlib

    digest = hashlib.sha256()
    for name in _CPP_SOURCES + _CUDA_SOURCES + _HEADERS:
        digest.update(name.encode())
        with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc", name), "rb") as fh:
            digest.update(fh.read())
    return digest.hexdigest()[:16]


def _env_flag(name: str, default: str = "") -> bool:
    return os.environ.get(name, default).strip().lower() in ("1", "true", "yes", "on")


def _extension_build():
    """``(ext_modules, cmdclass)`` for the optional extension (both empty when skipped)."""
    if not _env_flag("IBMVS_BUILD_EXT", "1"):
        return [], {}
    try:
        import torch
        from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension
    except Exception as exc:  # no torch in the build environment
        print(f"warning: ibmvs: torch is not importable at build time ({exc}); "
              "skipping the compiled extension", file=sys.stderr)
        return [], {}
    nvcc = CUDA_HOME is not None and os.path.exists(os.path.join(CUDA_HOME, "bin", "nvcc"))
    use_cuda = _env_flag("IBMVS_FORCE_CUDA") or (torch.version.cuda is not None and nvcc)

    def make(cuda: bool):
        defines = ["-DIBMVS_WITH_CUDA"] if cuda else []
        kwargs = dict(
            name="ibmvs._C",
            sources=[os.path.join("csrc", n) for n in _CPP_SOURCES + (_CUDA_SOURCES if cuda else [])],
            include_dirs=[os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc")],
            define_macros=[("IBMVS_SOURCE_DIGEST", "x" + _source_digest())],
            extra_compile_args={"cxx": ["-O3", "-fno-trapping-math"] + defines,
                                "nvcc": ["-O3", "--expt-relaxed-constexpr"] + defines},
        )
        return CUDAExtension(**kwargs) if cuda else CppExtension(**kwargs)

    try:
        ext = make(use_cuda)
    except Exception as exc:  # e.g. CUDA_HOME not found for a forced CUDA build
        if not use_cuda:
            print(f"warning: ibmvs: cannot set up the compiled extension ({exc}); skipping it", file=sys.stderr)
            return [], {}
        print(f"warning: ibmvs: cannot set up the CUDA extension ({exc}); building the C++ part only",
              file=sys.stderr)
        ext = make(False)

    class OptionalBuildExt(BuildExtension):
        """Builds the extension; a failure is reported as a warning instead of failing the install."""

        _failed = False

        def run(self):
            try:
                super().run()
            except Exception as exc:  # compiler errors, missing toolchain, ninja failures
                self._failed = True
                first = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
                print(f"warning: ibmvs: building the compiled extension failed ({first}); ibmvs will "
                      "JIT-compile it on first use or use the pure-PyTorch ops", file=sys.stderr)

        def get_outputs(self):
            return [] if self._failed else super().get_outputs()

        def get_output_mapping(self):
            return {} if self._failed else super().get_output_mapping()

    return [ext], {"build_ext": OptionalBuildExt}


EXT_MODULES, CMDCLASS = _extension_build()

setup(
    name="ibmvs",
    version=VERSION,
    description="IB-MVS: iterative deep multi-view stereo based on binary decisions",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    python_requires=">=3.10",
    packages=find_packages(include=["ibmvs", "ibmvs.*"]) + ["ibmvs_cli"],
    package_dir={"ibmvs_cli": "cli"},
    package_data={"ibmvs": ["weights/*.pt", "weights/*.json"]},
    include_package_data=True,
    install_requires=[
        # 2.13.0 (CPU build on the development machines) and 2.11 (GPU machines) both satisfy it.
        "torch>=2.11,<2.14",
        "numpy>=1.24",
        "click>=8.1",
        "pillow>=9.0",
        "plyfile>=1.0",
        "scipy>=1.10",
    ],
    extras_require={
        # scikit-image: natural-image textures of the synthetic scenes and the Middlebury motorcycle pair
        "data": ["scikit-image>=0.22"],
        "test": ["pytest>=7", "hypothesis>=6", "pycolmap>=3.10", "scikit-image>=0.22"],
    },
    entry_points={"console_scripts": ["ibmvs=ibmvs_cli.main:main"]},
    ext_modules=EXT_MODULES,
    cmdclass=CMDCLASS,
)
