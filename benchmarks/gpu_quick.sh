#!/usr/bin/env bash
# A short GPU lease (about 4 minutes): build the CUDA ops, run the GPU tests (pytest -m gpu), time
# the deformable convolution (NCHW vs NHWC kernel) and one view at 1984x1312 in bfloat16 with the
# source chunk by image size or all sources in one batch, NHWC kernel off and on, and list the
# kernels of one profiled view. The jobs are gpu_session.sh's 'checks opsbench quick'.
exec env NCCL_CHECK=0 OPS_ARGS="${OPS_ARGS:---reps 5 --warmup 2 --dtypes bfloat16,float32}" \
  bash "$(dirname "$0")/gpu_session.sh" 0 checks opsbench quick
