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
#include <cstdint>
#include <type_traits>

#include "epipolar_geometry.h"
#include "update_entropy.h"

namespace ibmvs {
namespace {

constexpr int kThreads = 256;

// VEC consecutive values of one thread, loaded and stored as one aligned access (16 bytes for
// 4 x float32, 8 bytes for 4 x float16 / bfloat16).
template <typename T, int VEC>
struct alignas(sizeof(T) * VEC) Pack {
  T v[VEC];
};

// tests/cuda_emulation runs these kernels on host threads and checks the alignment there
#ifndef IBMVS_EMU_CHECK_ALIGNED
#define IBMVS_EMU_CHECK_ALIGNED(p, bytes) ((void)0)
#endif

template <typename T, int VEC>
__device__ __forceinline__ Pack<T, VEC> load_pack(const T* p) {
  IBMVS_EMU_CHECK_ALIGNED(p, sizeof(Pack<T, VEC>));
  return *reinterpret_cast<const Pack<T, VEC>*>(p);
}

template <typename T, int VEC>
__device__ __forceinline__ void store_pack(T* p, const Pack<T, VEC>& x) {
  IBMVS_EMU_CHECK_ALIGNED(p, sizeof(Pack<T, VEC>));
  *reinterpret_cast<Pack<T, VEC>*>(p) = x;
}

// One thread per VEC consecutive pixels (VEC > 1 only when HW % VEC == 0 and every pointer is
// aligned to its pack, checked by the host), so each load of a warp is one wide coalesced access.
template <typename in_t, typename acc_t, bool MEAN, bool WRITE_S, int VEC>
__global__ void __launch_bounds__(kThreads)
    update_kernel(const acc_t* __restrict__ h,         // [B, HW]
                  const in_t* __restrict__ masks,      // [B, S, HW]
                  const in_t* __restrict__ logits,     // [B, S, HW] (unused for MEAN)
                  const acc_t* __restrict__ step,      // [B]
                  acc_t* __restrict__ fused,           // [B, HW]
                  acc_t* __restrict__ per_source,      // [B, S, HW] (written if WRITE_S)
                  int S, int64_t HW) {                 // grid (pixel blocks of kThreads * VEC, B)
  const int b = blockIdx.y;
  const int64_t pix = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) * VEC;
  if (pix >= HW) return;
  const Pack<acc_t, VEC> hv = load_pack<acc_t, VEC>(h + int64_t(b) * HW + pix);
  const acc_t st = step[b];
  const int64_t base = int64_t(b) * S * HW + pix;
  // per pixel: running max of -w, softmax normaliser, weighted sum (MEAN: plain sum in a)
  acc_t mx[VEC], z[VEC], a[VEC];
#pragma unroll 4
  for (int s = 0; s < S; ++s) {
    const Pack<in_t, VEC> mv = load_pack<in_t, VEC>(masks + base + s * HW);
    Pack<acc_t, VEC> hs;
#pragma unroll
    for (int i = 0; i < VEC; ++i) hs.v[i] = hv.v[i] - st * (acc_t(2) * static_cast<acc_t>(mv.v[i]) - acc_t(1));
    if (WRITE_S) store_pack<acc_t, VEC>(per_source + base + s * HW, hs);
    if (MEAN) {
#pragma unroll
      for (int i = 0; i < VEC; ++i) a[i] = s == 0 ? hs.v[i] : a[i] + hs.v[i];
      continue;
    }
    const Pack<in_t, VEC> wv = load_pack<in_t, VEC>(logits + base + s * HW);
#pragma unroll
    for (int i = 0; i < VEC; ++i) {
      const acc_t x = -static_cast<acc_t>(wv.v[i]);
      if (s == 0) {
        mx[i] = x;
        z[i] = 1;
        a[i] = hs.v[i];
      } else if (x > mx[i]) {
        const acc_t r = exp(mx[i] - x);
        z[i] = z[i] * r + acc_t(1);
        a[i] = a[i] * r + hs.v[i];
        mx[i] = x;
      } else {
        const acc_t e = exp(x - mx[i]);
        z[i] += e;
        a[i] += e * hs.v[i];
      }
    }
  }
  Pack<acc_t, VEC> result;
#pragma unroll
  for (int i = 0; i < VEC; ++i) result.v[i] = MEAN ? a[i] / acc_t(S) : a[i] / z[i];
  store_pack<acc_t, VEC>(fused + int64_t(b) * HW + pix, result);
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

bool aligned_to(const void* p, size_t bytes) { return reinterpret_cast<uintptr_t>(p) % bytes == 0; }

}  // namespace

void hypothesis_update_cuda(const at::Tensor& h, const at::Tensor& masks, const at::Tensor& logits,
                            const at::Tensor& step, at::Tensor& out_fused, at::Tensor& out_per_source,
                            bool vectorize) {
  const c10::cuda::CUDAGuard guard(h.device());
  const int64_t B = masks.size(0), S = masks.size(1), HW = masks.size(2) * masks.size(3);
  TORCH_CHECK(B <= 65535, "hypothesis_update (CUDA): at most 65535 views per call, got ", B);
  const bool mean = !logits.defined();
  const bool write_s = out_per_source.defined();
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(h.scalar_type(), "hypothesis_update_cuda", [&] {
    using acc_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, masks.scalar_type(), "hypothesis_update_cuda_in", [&] {
      using in_t = scalar_t;
      constexpr int kVec = 4;
      const acc_t* h_p = h.data_ptr<acc_t>();
      const in_t* m_p = masks.data_ptr<in_t>();
      const in_t* w_p = mean ? nullptr : logits.data_ptr<in_t>();
      acc_t* f_p = out_fused.data_ptr<acc_t>();
      acc_t* s_p = write_s ? out_per_source.data_ptr<acc_t>() : nullptr;
      const size_t acc_pack = sizeof(acc_t) * kVec, in_pack = sizeof(in_t) * kVec;
      const bool vec = vectorize && HW % kVec == 0 && aligned_to(h_p, acc_pack) && aligned_to(f_p, acc_pack) &&
                       aligned_to(m_p, in_pack) && (mean || aligned_to(w_p, in_pack)) &&
                       (!write_s || aligned_to(s_p, acc_pack));
      auto launch = [&](auto vec_width) {  // std::integral_constant<int, VEC>
        constexpr int V = decltype(vec_width)::value;
        const int64_t threads = (HW + V - 1) / V;
        const dim3 grid(unsigned((threads + kThreads - 1) / kThreads), unsigned(B));
        auto kernel = mean ? (write_s ? update_kernel<in_t, acc_t, true, true, V> : update_kernel<in_t, acc_t, true, false, V>)
                           : (write_s ? update_kernel<in_t, acc_t, false, true, V> : update_kernel<in_t, acc_t, false, false, V>);
        kernel<<<grid, kThreads, 0, stream>>>(h_p, m_p, w_p, step.data_ptr<acc_t>(), f_p, s_p, int(S), HW);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      };
      // float64 results or masks (tests, gradcheck) stay one pixel per thread: their 4-pixel
      // instantiations would spill registers, and they are never a fast path
      constexpr bool packable = std::is_same<acc_t, float>::value && !std::is_same<in_t, double>::value;
      if (vec && packable) launch(std::integral_constant<int, packable ? kVec : 1>{});
      else launch(std::integral_constant<int, 1>{});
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
