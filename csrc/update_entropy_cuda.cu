// CUDA kernels of the hypothesis update + fusion and of the mask entropy (see update_entropy.h).
//
// All are memory bound: one thread per pixel (update) or element (entropy), coalesced over the
// pixel index; the update reads each mask/logit once (online softmax over the sources, the S
// loads of a pixel independent of each other so that they are in flight together).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>

#include "epipolar_geometry.h"
#include "update_entropy.h"

namespace ibmvs {
namespace {

constexpr int kThreads = 256;

template <typename in_t, typename acc_t, bool MEAN, bool WRITE_S>
__global__ void __launch_bounds__(kThreads)
    update_kernel(const acc_t* __restrict__ h,         // [B, HW]
                  const in_t* __restrict__ masks,      // [B, S, HW]
                  const in_t* __restrict__ logits,     // [B, S, HW] (unused for MEAN)
                  const acc_t* __restrict__ step,      // [B]
                  acc_t* __restrict__ fused,           // [B, HW]
                  acc_t* __restrict__ per_source,      // [B, S, HW] (written if WRITE_S)
                  int S, int64_t HW) {                 // grid (pixel blocks, B)
  const int b = blockIdx.y;
  const int64_t pix = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (pix >= HW) return;
  const acc_t hv = h[int64_t(b) * HW + pix];
  const acc_t st = step[b];
  const int64_t base = int64_t(b) * S * HW + pix;
  const in_t* m = masks + base;
  acc_t result;
  if (MEAN) {
    acc_t sum = 0;
#pragma unroll 4
    for (int s = 0; s < S; ++s) {
      const acc_t hs = hv - st * (acc_t(2) * static_cast<acc_t>(m[s * HW]) - acc_t(1));
      if (WRITE_S) per_source[base + s * HW] = hs;
      sum += hs;
    }
    result = sum / acc_t(S);
  } else {
    const in_t* w = logits + base;
    acc_t mx = 0, z = 0, a = 0;
#pragma unroll 4
    for (int s = 0; s < S; ++s) {
      const acc_t hs = hv - st * (acc_t(2) * static_cast<acc_t>(m[s * HW]) - acc_t(1));
      if (WRITE_S) per_source[base + s * HW] = hs;
      const acc_t x = -static_cast<acc_t>(w[s * HW]);
      if (s == 0) {
        mx = x;
        z = 1;
        a = hs;
      } else if (x > mx) {
        const acc_t r = exp(mx - x);
        z = z * r + acc_t(1);
        a = a * r + hs;
        mx = x;
      } else {
        const acc_t e = exp(x - mx);
        z += e;
        a += e * hs;
      }
    }
    result = a / z;
  }
  fused[int64_t(b) * HW + pix] = result;
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    entropy_kernel(const scalar_t* __restrict__ m,  // [n]
                   scalar_t* __restrict__ out,      // [n]
                   acc_t eps, int64_t n) {
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) {
    out[i] = static_cast<scalar_t>(binary_entropy<acc_t>(static_cast<acc_t>(m[i]), eps));
  }
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    entropy_backward_kernel(const scalar_t* __restrict__ g, const scalar_t* __restrict__ m,
                            scalar_t* __restrict__ out, acc_t eps, int64_t n) {
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) {
    const acc_t d = binary_entropy_grad<acc_t>(static_cast<acc_t>(m[i]), eps);
    out[i] = static_cast<scalar_t>(static_cast<acc_t>(g[i]) * d);
  }
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    sigmoid_entropy_kernel(const scalar_t* __restrict__ z, scalar_t* __restrict__ masks, scalar_t* __restrict__ ent,
                           acc_t eps, int64_t n) {
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) {
    const scalar_t b = static_cast<scalar_t>(acc_t(1) / (acc_t(1) + exp(-static_cast<acc_t>(z[i]))));
    masks[i] = b;
    ent[i] = static_cast<scalar_t>(binary_entropy<acc_t>(static_cast<acc_t>(b), eps));
  }
}

unsigned elementwise_blocks(int64_t n) {
  return unsigned(std::min<int64_t>((n + kThreads - 1) / kThreads, int64_t(1) << 20));
}

}  // namespace

void hypothesis_update_cuda(const at::Tensor& h, const at::Tensor& masks, const at::Tensor& logits,
                            const at::Tensor& step, at::Tensor& out_fused, at::Tensor& out_per_source) {
  const c10::cuda::CUDAGuard guard(h.device());
  const int64_t B = masks.size(0), S = masks.size(1), HW = masks.size(2) * masks.size(3);
  TORCH_CHECK(B <= 65535, "hypothesis_update (CUDA): at most 65535 views per call, got ", B);
  const bool mean = !logits.defined();
  const bool write_s = out_per_source.defined();
  const dim3 grid(unsigned((HW + kThreads - 1) / kThreads), unsigned(B));
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(h.scalar_type(), "hypothesis_update_cuda", [&] {
    using acc_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, masks.scalar_type(), "hypothesis_update_cuda_in", [&] {
      using in_t = scalar_t;
      auto launch = [&](auto kernel) {
        kernel<<<grid, kThreads, 0, stream>>>(h.data_ptr<acc_t>(), masks.data_ptr<in_t>(),
                                              mean ? nullptr : logits.data_ptr<in_t>(), step.data_ptr<acc_t>(),
                                              out_fused.data_ptr<acc_t>(),
                                              write_s ? out_per_source.data_ptr<acc_t>() : nullptr, int(S), HW);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      };
      if (mean && write_s) launch(update_kernel<in_t, acc_t, true, true>);
      else if (mean) launch(update_kernel<in_t, acc_t, true, false>);
      else if (write_s) launch(update_kernel<in_t, acc_t, false, true>);
      else launch(update_kernel<in_t, acc_t, false, false>);
    });
  });
}

void entropy_forward_cuda(const at::Tensor& masks, double eps, at::Tensor& out) {
  const c10::cuda::CUDAGuard guard(masks.device());
  const int64_t n = masks.numel();
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, masks.scalar_type(), "entropy_forward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    entropy_kernel<scalar_t, acc_t><<<elementwise_blocks(n), kThreads, 0, stream>>>(
        masks.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), static_cast<acc_t>(eps), n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

void entropy_backward_cuda(const at::Tensor& grad, const at::Tensor& masks, double eps, at::Tensor& out) {
  const c10::cuda::CUDAGuard guard(masks.device());
  const int64_t n = masks.numel();
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, masks.scalar_type(), "entropy_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    entropy_backward_kernel<scalar_t, acc_t><<<elementwise_blocks(n), kThreads, 0, stream>>>(
        grad.data_ptr<scalar_t>(), masks.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), static_cast<acc_t>(eps), n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

void sigmoid_entropy_cuda(const at::Tensor& logits, double eps, at::Tensor& masks, at::Tensor& ent) {
  const c10::cuda::CUDAGuard guard(logits.device());
  const int64_t n = logits.numel();
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, logits.scalar_type(), "sigmoid_entropy_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    sigmoid_entropy_kernel<scalar_t, acc_t><<<elementwise_blocks(n), kThreads, 0, stream>>>(
        logits.data_ptr<scalar_t>(), masks.data_ptr<scalar_t>(), ent.data_ptr<scalar_t>(), static_cast<acc_t>(eps),
        n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

}  // namespace ibmvs
