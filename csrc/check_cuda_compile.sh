#!/usr/bin/env bash
# Compile check of the CUDA kernels (csrc/*.cu) with nvcc against the installed torch's headers.
#
# Works with a CPU-only torch wheel too: the .cu files include only ATen and c10/cuda headers
# (no ATen/cuda/*, which would pull in cuBLAS/cuSPARSE headers that a bare CUDA toolkit may lack),
# and C10_CUDA_NO_CMAKE_CONFIGURE_FILE skips c10/cuda/impl/cuda_cmake_macros.h, which only CUDA
# builds of torch ship. Nothing is linked or run: this catches syntax, template and type errors of
# host and device code (all dtype x tile instantiations), and reports register use / spills.
#
#   csrc/check_cuda_compile.sh            # sm_90 (H100/H200)
#   ARCH=sm_80 csrc/check_cuda_compile.sh
#   VERBOSE=1 csrc/check_cuda_compile.sh  # print ptxas resource usage per kernel
set -euo pipefail
cd "$(dirname "$0")/.."
NVCC=${NVCC:-nvcc}
ARCH=${ARCH:-sm_90}
PY=${PYTHON:-python}
TORCH_INC=$("$PY" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "include"))')
# torch >= 2.13 headers need C++20, older ones build with C++17
STD=$("$PY" -c 'import torch; v = tuple(int(x) for x in torch.__version__.split("+")[0].split(".")[:2]); print("c++20" if v >= (2, 13) else "c++17")')
OUT_DIR=$(mktemp -d)
trap 'rm -rf "$OUT_DIR"' EXIT
status=0
for src in csrc/*.cu; do
  log="$OUT_DIR/$(basename "$src").log"
  if "$NVCC" -std="$STD" -arch="$ARCH" -O3 -c "$src" -o "$OUT_DIR/$(basename "$src").o" \
      -I"$TORCH_INC" -I"$TORCH_INC/torch/csrc/api/include" -Icsrc \
      -DIBMVS_WITH_CUDA -DC10_CUDA_NO_CMAKE_CONFIGURE_FILE \
      -D__CUDA_NO_HALF_OPERATORS__ -D__CUDA_NO_HALF_CONVERSIONS__ -D__CUDA_NO_BFLOAT16_CONVERSIONS__ \
      -D__CUDA_NO_HALF2_OPERATORS__ --expt-relaxed-constexpr -Xptxas -v >"$log" 2>&1; then
    spills=$(grep -c "[1-9][0-9]* bytes spill" "$log" || true)
    echo "ok    $src ($ARCH, -std=$STD; kernels with register spills: $spills)"
    if [ "${VERBOSE:-0}" = 1 ]; then grep -E "Compiling entry|Used|spill" "$log"; fi
  else
    echo "FAIL  $src"
    grep -E "error|Error" "$log" | head -40
    status=1
  fi
done
exit $status
