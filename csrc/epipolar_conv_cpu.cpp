// CPU kernels of the fused epipolar deformable convolution (see epipolar_conv.h).
//
// Forward: at::parallel_for over blocks of kBlockPixels output pixels of one image. Each pixel
// computes its geometry once, then for each tap the four bilinear corners, and gathers the C
// channels from a channels-last copy of the features (one contiguous row per corner) into a column
// buffer cols [P, K*C]; one BLAS call then writes the block's outputs, out[n, :, block] =
// w [Cout, K*C] @ cols^T (weights repacked as [K][C][Cout]). The BLAS kernel is vectorised for the
// machine it runs on, while this file is compiled for the baseline ISA: against the per-tap
// multiply-add it replaced, 974 -> 562 ms at 640x480 with C = Cout = 8 and 232 -> 133 ms at
// 160x120 with C = Cout = 32 (benchmarks/bench_ops.py --device cpu, 2-core AVX2 VM, 2026-12-18).
// Backward: at::parallel_for over (image n, block of channels) items, as few channel blocks as
// keep every thread busy; an item owns its grad_src planes and its slice of a [N, C, K, Cout]
// partial grad_weight buffer (summed over n at the end), so there are no races and the result
// does not depend on the thread count.
// Common channel counts (4, 8, 16, 32; the input channels of the forward, the output channels of
// the backward) are compile-time constants so that the innermost loops unroll and vectorise.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/record_function.h>

#include <algorithm>
#include <vector>

#include "epipolar_conv.h"
#include "epipolar_geometry.h"

namespace ibmvs {
namespace {

//! Output pixels per block of the forward (its column buffer: kBlockPixels x K*C values).
constexpr int64_t kBlockPixels = 256;

//! Storage of Cout accumulators: a local array (kept in registers) for a compile-time count,
//! else the heap.
template <typename acc_t, int FIXED_COUT>
struct Scratch {
  acc_t local[FIXED_COUT > 0 ? FIXED_COUT : 1];
  std::vector<acc_t> heap;
  acc_t* get(int64_t n) {
    if constexpr (FIXED_COUT > 0) {
      return local;
    } else {
      heap.resize(n);
      return heap.data();
    }
  }
};

template <typename acc_t, typename scalar_t>
inline acc_t bilinear_read(const scalar_t* f, const Bilinear<acc_t>& s) {
  return s.w[0] * acc_t(f[s.off[0]]) + s.w[1] * acc_t(f[s.off[1]]) + s.w[2] * acc_t(f[s.off[2]]) +
         s.w[3] * acc_t(f[s.off[3]]);
}

//! v[c] = sum_q w_q p_q[c] for the four corner rows of an NHWC image (contiguous channels);
//! FIXED_C > 0: C is that constant.
template <typename acc_t, int FIXED_C>
inline void gather_channels(acc_t* __restrict__ v, const acc_t* __restrict__ p0, const acc_t* __restrict__ p1,
                            const acc_t* __restrict__ p2, const acc_t* __restrict__ p3, const Bilinear<acc_t>& s,
                            int64_t C) {
  const acc_t w0 = s.w[0], w1 = s.w[1], w2 = s.w[2], w3 = s.w[3];
  if constexpr (FIXED_C > 0) {
#pragma GCC unroll 32
    for (int c = 0; c < FIXED_C; ++c) v[c] = w0 * p0[c] + w1 * p1[c] + w2 * p2[c] + w3 * p3[c];
  } else {
    for (int64_t c = 0; c < C; ++c) v[c] = w0 * p0[c] + w1 * p1[c] + w2 * p2[c] + w3 * p3[c];
  }
}

//! Forward on channels-last features `src` [N, Hs, Ws, C] (acc_t) into the NCHW `out`
//! [N, Cout, H, W]; `wpack` [K, C, Cout] and `bias` [Cout] (or undefined) in acc_t. FIXED_C > 0:
//! C is that constant.
template <typename acc_t, int FIXED_C>
void forward_impl(const acc_t* src, const acc_t* hyp, const acc_t* cams, const at::Tensor& wpack,
                  const at::Tensor& bias, at::Tensor& out, int64_t N, int64_t C_rt, int Hs, int Ws, int H, int W,
                  int K) {
  const int64_t C = FIXED_C > 0 ? FIXED_C : C_rt;
  const int64_t Cout = wpack.size(2);
  const int64_t HW = int64_t(H) * W;
  const int64_t plane = int64_t(Hs) * Ws;
  const int64_t KC = int64_t(K) * C;
  const at::Tensor w_t = wpack.view({KC, Cout}).t();  // [Cout, K*C]
  const int64_t blocks = (HW + kBlockPixels - 1) / kBlockPixels;  // per image
  const bool direct = out.scalar_type() == wpack.scalar_type();  // else via an acc_t buffer
  const at::Tensor out3 = out.view({N, Cout, HW});
  const at::Tensor bias_col = bias.defined() ? bias.view({Cout, 1}) : at::Tensor();
  at::parallel_for(0, N * blocks, 1, [&](int64_t begin, int64_t end) {
    // the few ATen calls per block are this op's internals: kept out of a profiler's trace
    const at::DisableRecordFunctionGuard not_recorded;
    const at::Tensor cols = at::empty({kBlockPixels, KC}, wpack.options());
    const at::Tensor buffer = direct ? at::Tensor() : at::empty({Cout, kBlockPixels}, wpack.options());
    acc_t* const cp = cols.data_ptr<acc_t>();
    for (int64_t item = begin; item < end; ++item) {
      const int64_t n = item / blocks;
      const int64_t p0 = (item - n * blocks) * kBlockPixels;
      const int64_t P = std::min<int64_t>(HW - p0, kBlockPixels);
      const acc_t* base = src + n * plane * C;
      const acc_t* cam = cams + n * kCamStride;
      for (int64_t p = 0; p < P; ++p) {
        acc_t* row = cp + p * KC;
        const int64_t pix = p0 + p;
        const int i = static_cast<int>(pix / W);
        const int j = static_cast<int>(pix - int64_t(i) * W);
        const EpipolarPoint<acc_t> g =
            epipolar_point<acc_t>(cam, acc_t(j) + acc_t(0.5), acc_t(i) + acc_t(0.5), hyp[n * HW + pix]);
        if (!g.in_front) {
          std::fill(row, row + KC, acc_t(0));
          continue;
        }
        for (int k = 0; k < K; ++k) {
          const acc_t off = acc_t(k - kTapCenter);
          acc_t* v = row + int64_t(k) * C;
          Bilinear<acc_t> s;
          if (!bilinear_corners<acc_t>(g.px + off * g.ux, g.py + off * g.uy, Hs, Ws, s)) {
            std::fill(v, v + C, acc_t(0));
            continue;
          }
          gather_channels<acc_t, FIXED_C>(v, base + int64_t(s.off[0]) * C, base + int64_t(s.off[1]) * C,
                                          base + int64_t(s.off[2]) * C, base + int64_t(s.off[3]) * C, s, C);
        }
      }
      const at::Tensor cols_t = cols.narrow(0, 0, P).t();  // [K*C, P]
      at::Tensor dst = out3.select(0, n).narrow(1, p0, P);  // [Cout, P], rows HW apart
      at::Tensor acc = direct ? dst : buffer.narrow(1, 0, P);
      at::mm_out(acc, w_t, cols_t);  // single-threaded inside the parallel region
      if (bias_col.defined()) acc.add_(bias_col);
      if (!direct) dst.copy_(acc);
    }
  });
}

template <typename scalar_t, typename acc_t, int FIXED_COUT>
void backward_impl(const scalar_t* grad_out, const scalar_t* src, const acc_t* hyp, const acc_t* cams,
                   const acc_t* wpack, acc_t* grad_src, acc_t* gw_part, int64_t N, int64_t C, int Hs, int Ws, int H,
                   int W, int64_t Cout_rt, int K) {
  const int64_t Cout = FIXED_COUT > 0 ? FIXED_COUT : Cout_rt;
  const int64_t HW = int64_t(H) * W;
  const int64_t plane = int64_t(Hs) * Ws;
  // channel blocks per image: enough items for every thread, as few as possible (each block
  // recomputes the geometry and the bilinear corners)
  const int64_t threads = std::max<int64_t>(1, at::get_num_threads());
  const int64_t blocks = std::min<int64_t>(C, (threads + N - 1) / N);
  const int64_t per_block = (C + blocks - 1) / blocks;
  at::parallel_for(0, N * blocks, 1, [&](int64_t begin, int64_t end) {
    Scratch<acc_t, FIXED_COUT> scratch;
    acc_t* g = scratch.get(Cout);
    for (int64_t item = begin; item < end; ++item) {
      const int64_t n = item / blocks;
      const int64_t c0 = (item - n * blocks) * per_block;
      const int64_t c1 = std::min<int64_t>(C, c0 + per_block);
      if (c0 >= c1) continue;
      const scalar_t* go = grad_out + n * Cout * HW;
      const acc_t* cam = cams + n * kCamStride;
      for (int64_t pix = 0; pix < HW; ++pix) {
        bool any = false;
        for (int64_t o = 0; o < Cout; ++o) {
          g[o] = acc_t(go[o * HW + pix]);
          any = any || g[o] != acc_t(0);
        }
        if (!any) continue;
        const int i = static_cast<int>(pix / W);
        const int j = static_cast<int>(pix - int64_t(i) * W);
        const EpipolarPoint<acc_t> geo =
            epipolar_point<acc_t>(cam, acc_t(j) + acc_t(0.5), acc_t(i) + acc_t(0.5), hyp[n * HW + pix]);
        if (!geo.in_front) continue;
        for (int k = 0; k < K; ++k) {
          const acc_t off = acc_t(k - kTapCenter);
          Bilinear<acc_t> s;
          if (!bilinear_corners<acc_t>(geo.px + off * geo.ux, geo.py + off * geo.uy, Hs, Ws, s)) continue;
          for (int64_t c = c0; c < c1; ++c) {
            const int64_t nc = n * C + c;
            if (gw_part != nullptr) {
              const acc_t v = bilinear_read<acc_t>(src + nc * plane, s);
              acc_t* gwk = gw_part + (nc * K + k) * Cout;  // [N, C, K, Cout]
              for (int64_t o = 0; o < Cout; ++o) gwk[o] += g[o] * v;
            }
            if (grad_src != nullptr) {
              const acc_t* wkc = wpack + (int64_t(k) * C + c) * Cout;
              acc_t tsum = 0;
              for (int64_t o = 0; o < Cout; ++o) tsum += g[o] * wkc[o];
              acc_t* gs = grad_src + nc * plane;
              for (int q = 0; q < 4; ++q) {
                if (s.w[q] != acc_t(0)) gs[s.off[q]] += s.w[q] * tsum;
              }
            }
          }
        }
      }
    }
  });
}

//! weight [Cout, C, K] -> [K, C, Cout] in the accumulation dtype.
at::Tensor pack_weight(const at::Tensor& weight, at::ScalarType acc) {
  return weight.to(acc).permute({2, 1, 0}).contiguous();
}

#define IBMVS_SIZE_SWITCH(size, ...)                                     \
  switch (size) {                                                        \
    case 4: { constexpr int FIXED = 4; __VA_ARGS__(); break; }           \
    case 8: { constexpr int FIXED = 8; __VA_ARGS__(); break; }           \
    case 16: { constexpr int FIXED = 16; __VA_ARGS__(); break; }         \
    case 32: { constexpr int FIXED = 32; __VA_ARGS__(); break; }         \
    default: { constexpr int FIXED = 0; __VA_ARGS__(); break; }          \
  }

}  // namespace

void epipolar_conv_forward_cpu(const at::Tensor& src, const at::Tensor& hyp, const at::Tensor& cams,
                               const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out) {
  const int64_t N = src.size(0), C = src.size(1);
  const int Hs = static_cast<int>(src.size(2)), Ws = static_cast<int>(src.size(3));
  const int H = static_cast<int>(out.size(2)), W = static_cast<int>(out.size(3));
  const int K = static_cast<int>(weight.size(2));
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "epipolar_conv_forward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const at::Tensor wpack = pack_weight(weight, hyp.scalar_type());
    // channels-last copy in the accumulation dtype: each bilinear corner is one contiguous row
    const at::Tensor src_nhwc = src.permute({0, 2, 3, 1}).to(hyp.scalar_type()).contiguous();
    const at::Tensor bias_acc = bias.defined() ? bias.to(hyp.scalar_type()) : at::Tensor();
    IBMVS_SIZE_SWITCH(C, [&] {
      forward_impl<acc_t, FIXED>(src_nhwc.data_ptr<acc_t>(), hyp.data_ptr<acc_t>(), cams.data_ptr<acc_t>(), wpack,
                                 bias_acc, out, N, C, Hs, Ws, H, W, K);
    });
  });
}

void epipolar_conv_backward_cpu(const at::Tensor& grad_out, const at::Tensor& src, const at::Tensor& hyp,
                                const at::Tensor& cams, const at::Tensor& weight, at::Tensor& grad_src,
                                at::Tensor& grad_weight) {
  const int64_t N = src.size(0), C = src.size(1), Cout = weight.size(0);
  const int Hs = static_cast<int>(src.size(2)), Ws = static_cast<int>(src.size(3));
  const int H = static_cast<int>(grad_out.size(2)), W = static_cast<int>(grad_out.size(3));
  const int K = static_cast<int>(weight.size(2));
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "epipolar_conv_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const at::Tensor wpack = pack_weight(weight, hyp.scalar_type());
    at::Tensor gw_part;
    if (grad_weight.defined()) gw_part = at::zeros({N, C, K, Cout}, hyp.options());
    IBMVS_SIZE_SWITCH(Cout, [&] {
      backward_impl<scalar_t, acc_t, FIXED>(grad_out.data_ptr<scalar_t>(), src.data_ptr<scalar_t>(),
                                            hyp.data_ptr<acc_t>(), cams.data_ptr<acc_t>(), wpack.data_ptr<acc_t>(),
                                            grad_src.defined() ? grad_src.data_ptr<acc_t>() : nullptr,
                                            gw_part.defined() ? gw_part.data_ptr<acc_t>() : nullptr, N, C, Hs, Ws,
                                            H, W, Cout, K);
    });
    if (grad_weight.defined()) grad_weight.add_(gw_part.sum(0).permute({2, 0, 1}));  // [C,K,Cout] -> [Cout,C,K]
  });
}

}  // namespace ibmvs
