// CUDA kernels of the fused epipolar deformable convolution (see epipolar_conv.h).
//
// Forward: one thread per reference pixel and block-tile of TILE output channels. The block's
// weights [K][C][TILE] (float32, float64 for float64) sit in shared memory; the thread computes
// the geometry once, then per tap the four bilinear corners, reads the C channels (NCHW: the 32
// threads of a warp cover 32 neighbouring pixels of a row, so their reads of one channel plane
// fall on a few cache lines) and accumulates TILE outputs in registers. Nothing of size
// [N, C*K, H, W] is ever written.
//
// Backward (persistent blocks, grid-stride over pixels; same thread mapping):
//   grad_src: per tap and channel t = sum_o g_o w[o, c, k] and four atomicAdds t * w_corner into
//             a float32 (float64) buffer, cast to the feature dtype by the caller.
//   grad_weight: per tap and channel the TILE products g_o * sample are summed over the warp
//             with a transposing butterfly (TILE - 1 + 5 - log2 TILE shuffles instead of
//             5 TILE), added to a block-private shared-memory copy, flushed once per block with
//             atomicAdd.
// The CUDA parts use only c10/cuda (no ATen/cuda), so that they compile against a CPU build of
// torch too (see csrc/README.md).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "epipolar_conv.h"
#include "epipolar_geometry.h"

namespace ibmvs {
namespace {

constexpr int kThreads = 256;
constexpr unsigned kFullMask = 0xffffffffu;

int device_attribute(cudaDeviceAttr attr, int device) {
  int value = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&value, attr, device));
  return value;
}

int next_pow2(int64_t x) {
  int p = 1;
  while (p < x && p < 32) p *= 2;
  return p;
}

//! Output-channel tile: the largest power of two <= 32 covering Cout whose shared-memory need
//! (`buffers` copies of K*C*TILE accumulators) fits `limit` bytes; 0 if none fits.
int choose_tile(int64_t Cout, int64_t C, int64_t K, size_t acc_bytes, int buffers, size_t limit) {
  for (int tile = next_pow2(Cout); tile >= 1; tile /= 2) {
    if (size_t(buffers) * size_t(K * C * tile) * acc_bytes <= limit) return tile;
  }
  return 0;
}

template <typename acc_t, typename scalar_t>
__device__ __forceinline__ acc_t bilinear_read(const scalar_t* __restrict__ f, const Bilinear<acc_t>& s) {
  return s.w[0] * static_cast<acc_t>(f[s.off[0]]) + s.w[1] * static_cast<acc_t>(f[s.off[1]]) +
         s.w[2] * static_cast<acc_t>(f[s.off[2]]) + s.w[3] * static_cast<acc_t>(f[s.off[3]]);
}

//! Loads V consecutive elements: one 16-byte vector when V > 1 (the caller guarantees alignment).
template <typename scalar_t, int V>
__device__ __forceinline__ void load_vec(const scalar_t* __restrict__ p, scalar_t (&v)[V]) {
  if constexpr (V == 1) {
    v[0] = p[0];
  } else {
    static_assert(sizeof(scalar_t) * V == 16, "V elements must make one 16-byte vector");
    const uint4 u = __ldg(reinterpret_cast<const uint4*>(p));
    memcpy(v, &u, 16);
  }
}

//! Forward pass, one thread per output pixel and channel tile. V selects the memory layout of
//! src and out: V == 0 NCHW (src [N, C, Hs, Ws], out [N, Cout, H, W]: one read per corner and
//! channel); V >= 1 NHWC (src [N, Hs, Ws, C], out [N, H, W, Cout]: a corner's channels are
//! contiguous and read V at a time, 16-byte vectors for V > 1 with C % V == 0, so 4 * K * C / V
//! loads per pixel instead of 4 * K * C).
template <typename scalar_t, typename acc_t, int TILE, int V>
__global__ void __launch_bounds__(kThreads)
    forward_kernel(const scalar_t* __restrict__ src,    // [N, C, Hs, Ws] or [N, Hs, Ws, C]
                   const acc_t* __restrict__ hyp,       // [N, H * W]
                   const acc_t* __restrict__ cams,      // [N, 12]
                   const acc_t* __restrict__ wpack,     // [tiles, K, C, TILE]
                   const scalar_t* __restrict__ bias,   // [Cout] or nullptr
                   scalar_t* __restrict__ out,          // [N, Cout, H, W] or [N, H, W, Cout]
                   int C, int Hs, int Ws, int H, int W, int Cout, int K) {  // grid (pixel blocks, tiles, N)
  extern __shared__ __align__(16) unsigned char smem_raw[];
  acc_t* wsh = reinterpret_cast<acc_t*>(smem_raw);
  __shared__ acc_t cam[kCamStride];
  const int tile = blockIdx.y;
  const int n = blockIdx.z;
  const int wcount = K * C * TILE;
  const acc_t* wsrc = wpack + int64_t(tile) * wcount;
  for (int q = threadIdx.x; q < wcount; q += blockDim.x) wsh[q] = wsrc[q];
  if (threadIdx.x < kCamStride) cam[threadIdx.x] = cams[n * kCamStride + threadIdx.x];
  __syncthreads();

  const int HW = H * W;
  const int pix = blockIdx.x * blockDim.x + threadIdx.x;
  if (pix >= HW) return;
  const int i = pix / W;
  const int j = pix - i * W;
  acc_t acc[TILE];
#pragma unroll
  for (int o = 0; o < TILE; ++o) acc[o] = acc_t(0);
  const EpipolarPoint<acc_t> g =
      epipolar_point<acc_t>(cam, acc_t(j) + acc_t(0.5), acc_t(i) + acc_t(0.5), hyp[int64_t(n) * HW + pix]);
  if (g.in_front) {
    const int64_t plane = int64_t(Hs) * Ws;
    const scalar_t* base = src + int64_t(n) * C * plane;
    for (int k = 0; k < K; ++k) {
      const acc_t off = acc_t(k - kTapCenter);
      Bilinear<acc_t> s;
      if (!bilinear_corners<acc_t>(g.px + off * g.ux, g.py + off * g.uy, Hs, Ws, s)) continue;
      const acc_t* wk = wsh + k * C * TILE;
      if constexpr (V == 0) {
        const scalar_t* f = base;
        for (int c = 0; c < C; ++c, f += plane) {
          const acc_t v = bilinear_read<acc_t>(f, s);
          const acc_t* wkc = wk + c * TILE;
#pragma unroll
          for (int o = 0; o < TILE; ++o) acc[o] += wkc[o] * v;
        }
      } else {
        const scalar_t* p0 = base + int64_t(s.off[0]) * C;
        const scalar_t* p1 = base + int64_t(s.off[1]) * C;
        const scalar_t* p2 = base + int64_t(s.off[2]) * C;
        const scalar_t* p3 = base + int64_t(s.off[3]) * C;
        for (int c0 = 0; c0 < C; c0 += V) {
          scalar_t x0[V], x1[V], x2[V], x3[V];
          load_vec<scalar_t, V>(p0 + c0, x0);
          load_vec<scalar_t, V>(p1 + c0, x1);
          load_vec<scalar_t, V>(p2 + c0, x2);
          load_vec<scalar_t, V>(p3 + c0, x3);
#pragma unroll
          for (int q = 0; q < V; ++q) {
            const acc_t v = s.w[0] * static_cast<acc_t>(x0[q]) + s.w[1] * static_cast<acc_t>(x1[q]) +
                            s.w[2] * static_cast<acc_t>(x2[q]) + s.w[3] * static_cast<acc_t>(x3[q]);
            const acc_t* wkc = wk + (c0 + q) * TILE;
#pragma unroll
            for (int o = 0; o < TILE; ++o) acc[o] += wkc[o] * v;
          }
        }
      }
    }
  }
  const int o0 = tile * TILE;
  // NCHW: channel o of this pixel lies HW elements after channel o - 1; NHWC: right after it
  const int64_t ostride = V == 0 ? int64_t(HW) : 1;
  scalar_t* dst = V == 0 ? out + (int64_t(n) * Cout + o0) * HW + pix : out + (int64_t(n) * HW + pix) * Cout + o0;
#pragma unroll
  for (int o = 0; o < TILE; ++o) {
    if (o0 + o < Cout) {
      acc_t r = acc[o];
      if (bias != nullptr) r += static_cast<acc_t>(bias[o0 + o]);
      dst[int64_t(o) * ostride] = static_cast<scalar_t>(r);
    }
  }
}

//! One stage of warp_sum_many: lanes with bit OFF keep the upper HALF entries, the others the
//! lower ones, each adding its partner's copy (lane ^ OFF); then the next stage on HALF entries.
template <typename acc_t, int HALF, int OFF>
struct WarpSumStage {
  template <int N>
  static __device__ __forceinline__ void run(acc_t (&v)[N], int lane, int& which) {
    const bool upper = (lane & OFF) != 0;
#pragma unroll
    for (int q = 0; q < HALF; ++q) {
      const acc_t keep = upper ? v[q + HALF] : v[q];
      const acc_t send = upper ? v[q] : v[q + HALF];
      v[q] = keep + __shfl_xor_sync(kFullMask, send, OFF);
    }
    if (upper) which += HALF;
    WarpSumStage<acc_t, HALF / 2, OFF / 2>::run(v, lane, which);
  }
};

//! Once one entry is left: a plain butterfly over the remaining lane bits.
template <typename acc_t, int OFF>
struct WarpSumStage<acc_t, 0, OFF> {
  template <int N>
  static __device__ __forceinline__ void run(acc_t (&v)[N], int, int&) {
#pragma unroll
    for (int off = OFF; off >= 1; off /= 2) v[0] += __shfl_xor_sync(kFullMask, v[0], off);
  }
};

//! Sums v[0..TILE) over the 32 lanes of a warp with TILE - 1 + 5 - log2(TILE) shuffles. On
//! return every lane holds in v[0] the warp total of entry `which`; the lanes with
//! lane % (32 / TILE) == 0 hold distinct entries (all TILE of them).
template <typename acc_t, int TILE>
__device__ __forceinline__ void warp_sum_many(acc_t (&v)[TILE], int lane, int& which) {
  static_assert(TILE >= 1 && TILE <= 32 && (TILE & (TILE - 1)) == 0, "TILE must be a power of two <= 32");
  which = 0;
  WarpSumStage<acc_t, TILE / 2, 16>::run(v, lane, which);
}

template <typename scalar_t, typename acc_t, int TILE, bool NEED_SRC, bool NEED_W>
__global__ void __launch_bounds__(kThreads)
    backward_kernel(const scalar_t* __restrict__ grad_out,  // [N, Cout, H, W]
                    const scalar_t* __restrict__ src,       // [N, C, Hs, Ws]
                    const acc_t* __restrict__ hyp,          // [N, H * W]
                    const acc_t* __restrict__ cams,         // [N, 12]
                    const acc_t* __restrict__ wpack,        // [tiles, K, C, TILE]
                    acc_t* __restrict__ grad_src,           // [N, C, Hs, Ws] accumulated, or unused
                    acc_t* __restrict__ gw_pack,            // [tiles, K, C, TILE] accumulated, or unused
                    int C, int Hs, int Ws, int H, int W, int Cout, int K) {  // grid (persistent, tiles, N)
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int wcount = K * C * TILE;
  acc_t* wsh = reinterpret_cast<acc_t*>(smem_raw);                // [K][C][TILE] weights (NEED_SRC)
  acc_t* gwsh = wsh + (NEED_SRC ? wcount : 0);                     // [K][C][TILE] partial grad_weight
  __shared__ acc_t cam[kCamStride];
  const int tile = blockIdx.y;
  const int n = blockIdx.z;
  if (NEED_SRC) {
    const acc_t* wsrc = wpack + int64_t(tile) * wcount;
    for (int q = threadIdx.x; q < wcount; q += blockDim.x) wsh[q] = wsrc[q];
  }
  if (NEED_W) {
    for (int q = threadIdx.x; q < wcount; q += blockDim.x) gwsh[q] = acc_t(0);
  }
  if (threadIdx.x < kCamStride) cam[threadIdx.x] = cams[n * kCamStride + threadIdx.x];
  __syncthreads();

  const int lane = threadIdx.x & 31;
  const int HW = H * W;
  const int64_t plane = int64_t(Hs) * Ws;
  const int o0 = tile * TILE;
  const scalar_t* src_n = src + int64_t(n) * C * plane;
  acc_t* gsrc_n = NEED_SRC ? grad_src + int64_t(n) * C * plane : nullptr;
  const scalar_t* go_n = grad_out + (int64_t(n) * Cout + o0) * HW;
  // the loop bound is uniform over the block, so that whole warps take part in the shuffles
  for (int base = blockIdx.x * blockDim.x; base < HW; base += gridDim.x * blockDim.x) {
    const int pix = base + threadIdx.x;
    const bool valid = pix < HW;
    acc_t g[TILE];
    bool any = false;
#pragma unroll
    for (int o = 0; o < TILE; ++o) {
      g[o] = (valid && o0 + o < Cout) ? static_cast<acc_t>(go_n[int64_t(o) * HW + pix]) : acc_t(0);
      any = any || g[o] != acc_t(0);
    }
    EpipolarPoint<acc_t> geo{};
    bool active = false;
    if (valid && any) {
      const int i = pix / W;
      const int j = pix - i * W;
      geo = epipolar_point<acc_t>(cam, acc_t(j) + acc_t(0.5), acc_t(i) + acc_t(0.5), hyp[int64_t(n) * HW + pix]);
      active = geo.in_front;
    }
    if (!__any_sync(kFullMask, active)) continue;
    for (int k = 0; k < K; ++k) {
      const acc_t off = acc_t(k - kTapCenter);
      Bilinear<acc_t> s;
      const bool hit = active && bilinear_corners<acc_t>(geo.px + off * geo.ux, geo.py + off * geo.uy, Hs, Ws, s);
      if (!__any_sync(kFullMask, hit)) continue;
      if (!hit) {
#pragma unroll
        for (int q = 0; q < 4; ++q) {
          s.w[q] = acc_t(0);
          s.off[q] = 0;
        }
      }
      const scalar_t* f = src_n;
      for (int c = 0; c < C; ++c, f += plane) {
        const int wi = (k * C + c) * TILE;
        if (NEED_W) {
          const acc_t v = hit ? bilinear_read<acc_t>(f, s) : acc_t(0);
          acc_t prod[TILE];
#pragma unroll
          for (int o = 0; o < TILE; ++o) prod[o] = g[o] * v;
          int which;
          warp_sum_many<acc_t, TILE>(prod, lane, which);
          if ((lane & (32 / TILE - 1)) == 0 && prod[0] != acc_t(0)) atomicAdd(gwsh + wi + which, prod[0]);
        }
        if (NEED_SRC && hit) {
          acc_t t = 0;
#pragma unroll
          for (int o = 0; o < TILE; ++o) t += g[o] * wsh[wi + o];
          acc_t* gp = gsrc_n + int64_t(c) * plane;
#pragma unroll
          for (int q = 0; q < 4; ++q) {
            if (s.w[q] != acc_t(0)) atomicAdd(gp + s.off[q], s.w[q] * t);
          }
        }
      }
    }
  }
  if (NEED_W) {
    __syncthreads();
    acc_t* gdst = gw_pack + int64_t(tile) * wcount;
    for (int q = threadIdx.x; q < wcount; q += blockDim.x) {
      const acc_t v = gwsh[q];
      if (v != acc_t(0)) atomicAdd(gdst + q, v);
    }
  }
}

//! weight [Cout, C, K] -> [tiles, K, C, TILE] in the accumulation dtype (zero padded).
at::Tensor pack_weight(const at::Tensor& weight, int tile, at::ScalarType acc) {
  const int64_t Cout = weight.size(0), C = weight.size(1), K = weight.size(2);
  const int64_t tiles = (Cout + tile - 1) / tile;
  at::Tensor padded = at::zeros({tiles * tile, C, K}, weight.options().dtype(acc));
  padded.narrow(0, 0, Cout).copy_(weight);
  return padded.view({tiles, tile, C, K}).permute({0, 3, 2, 1}).contiguous();
}

//! Inverse of pack_weight: [tiles, K, C, TILE] -> [Cout, C, K].
at::Tensor unpack_weight(const at::Tensor& packed, int64_t Cout) {
  const int64_t tiles = packed.size(0), K = packed.size(1), C = packed.size(2), tile = packed.size(3);
  return packed.permute({0, 3, 2, 1}).reshape({tiles * tile, C, K}).narrow(0, 0, Cout);
}

//! Raises the kernel's dynamic shared-memory limit when `bytes` (plus the static camera array)
//! would not fit the default 48 KiB.
template <typename Kernel>
void allow_shared_memory(Kernel kernel, size_t bytes) {
  if (bytes + kCamStride * sizeof(double) > 48 * 1024) {
    C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, int(bytes)));
  }
}

//! Dynamic shared memory a block may use: at most 100 KiB (two resident blocks per multiprocessor
//! at least) and what the device allows.
size_t shared_limit(int device) {
  const size_t optin =
      size_t(device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin, device)) - kCamStride * sizeof(double);
  return std::min<size_t>(optin, 100 * 1024);
}

#define IBMVS_TILE_SWITCH(tile, ...)                                  \
  switch (tile) {                                                     \
    case 32: { constexpr int TILE = 32; __VA_ARGS__(); break; }       \
    case 16: { constexpr int TILE = 16; __VA_ARGS__(); break; }       \
    case 8: { constexpr int TILE = 8; __VA_ARGS__(); break; }         \
    case 4: { constexpr int TILE = 4; __VA_ARGS__(); break; }         \
    case 2: { constexpr int TILE = 2; __VA_ARGS__(); break; }         \
    default: { constexpr int TILE = 1; __VA_ARGS__(); break; }        \
  }

}  // namespace

void epipolar_conv_forward_cuda(const at::Tensor& src, const at::Tensor& hyp, const at::Tensor& cams,
                                const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out, bool nhwc) {
  const c10::cuda::CUDAGuard guard(src.device());
  const int device = src.get_device();
  const int64_t N = src.size(0), C = src.size(1), Cout = weight.size(0), K = weight.size(2);
  const int Hs = int(src.size(2)), Ws = int(src.size(3)), H = int(out.size(2)), W = int(out.size(3));
  TORCH_CHECK(N <= 65535, "epipolar_deform_conv (CUDA): at most 65535 pairs per call, got ", N);
  const size_t acc_bytes = hyp.element_size();
  const int tile = choose_tile(Cout, C, K, acc_bytes, 1, shared_limit(device));
  TORCH_CHECK(tile > 0, "epipolar_deform_conv (CUDA): C = ", C, " input channels do not fit in shared memory");
  const at::Tensor wpack = pack_weight(weight, tile, hyp.scalar_type());
  const int64_t tiles = (Cout + tile - 1) / tile;
  const size_t smem = size_t(K * C * tile) * acc_bytes;
  const dim3 grid(unsigned((int64_t(H) * W + kThreads - 1) / kThreads), unsigned(tiles), unsigned(N));
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "epipolar_conv_forward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    constexpr int kVec = int(16 / sizeof(scalar_t));  // elements per 16-byte vector
    const bool vec = C % kVec == 0 && reinterpret_cast<uintptr_t>(src.data_ptr()) % 16 == 0;
    IBMVS_TILE_SWITCH(tile, [&] {
      auto launch = [&](auto kernel) {
        allow_shared_memory(kernel, smem);
        kernel<<<grid, kThreads, smem, stream>>>(src.data_ptr<scalar_t>(), hyp.data_ptr<acc_t>(),
                                                 cams.data_ptr<acc_t>(), wpack.data_ptr<acc_t>(),
                                                 bias.defined() ? bias.data_ptr<scalar_t>() : nullptr,
                                                 out.data_ptr<scalar_t>(), int(C), Hs, Ws, H, W, int(Cout), int(K));
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      };
      if (!nhwc) launch(forward_kernel<scalar_t, acc_t, TILE, 0>);
      else if (vec) launch(forward_kernel<scalar_t, acc_t, TILE, kVec>);
      else launch(forward_kernel<scalar_t, acc_t, TILE, 1>);
    });
  });
}

void epipolar_conv_backward_cuda(const at::Tensor& grad_out, const at::Tensor& src, const at::Tensor& hyp,
                                 const at::Tensor& cams, const at::Tensor& weight, at::Tensor& grad_src,
                                 at::Tensor& grad_weight) {
  const c10::cuda::CUDAGuard guard(src.device());
  const int device = src.get_device();
  const bool need_src = grad_src.defined(), need_w = grad_weight.defined();
  if (!need_src && !need_w) return;
  const int64_t N = src.size(0), C = src.size(1), Cout = weight.size(0), K = weight.size(2);
  const int Hs = int(src.size(2)), Ws = int(src.size(3)), H = int(grad_out.size(2)), W = int(grad_out.size(3));
  TORCH_CHECK(N <= 65535, "epipolar_deform_conv (CUDA): at most 65535 pairs per call, got ", N);
  const size_t acc_bytes = hyp.element_size();
  const int buffers = int(need_src) + int(need_w);
  const int tile = choose_tile(Cout, C, K, acc_bytes, buffers, shared_limit(device));
  TORCH_CHECK(tile > 0, "epipolar_deform_conv (CUDA): C = ", C, " input channels do not fit in shared memory");
  const at::Tensor wpack = pack_weight(weight, tile, hyp.scalar_type());
  const int64_t tiles = (Cout + tile - 1) / tile;
  at::Tensor gw_pack;
  if (need_w) gw_pack = at::zeros({tiles, K, C, tile}, hyp.options());
  const size_t smem = size_t(buffers) * size_t(K * C * tile) * acc_bytes;
  // persistent blocks: about 8 resident blocks per multiprocessor over the whole grid
  const int64_t sms = device_attribute(cudaDevAttrMultiProcessorCount, device);
  const int64_t pixel_blocks = (int64_t(H) * W + kThreads - 1) / kThreads;
  const int64_t per_pair = std::max<int64_t>(1, (8 * sms + tiles * N - 1) / (tiles * N));
  const dim3 grid(unsigned(std::min(pixel_blocks, per_pair)), unsigned(tiles), unsigned(N));
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "epipolar_conv_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    IBMVS_TILE_SWITCH(tile, [&] {
      auto launch = [&](auto kernel) {
        allow_shared_memory(kernel, smem);
        kernel<<<grid, kThreads, smem, stream>>>(
            grad_out.data_ptr<scalar_t>(), src.data_ptr<scalar_t>(), hyp.data_ptr<acc_t>(), cams.data_ptr<acc_t>(),
            wpack.data_ptr<acc_t>(), need_src ? grad_src.data_ptr<acc_t>() : nullptr,
            need_w ? gw_pack.data_ptr<acc_t>() : nullptr, int(C), Hs, Ws, H, W, int(Cout), int(K));
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      };
      if (need_src && need_w) launch(backward_kernel<scalar_t, acc_t, TILE, true, true>);
      else if (need_src) launch(backward_kernel<scalar_t, acc_t, TILE, true, false>);
      else launch(backward_kernel<scalar_t, acc_t, TILE, false, true>);
    });
  });
  if (need_w) grad_weight.add_(unpack_weight(gw_pack, Cout));
}

}  // namespace ibmvs
