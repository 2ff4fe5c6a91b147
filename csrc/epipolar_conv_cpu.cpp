// CPU kernels of the fused epipolar deformable convolution (see epipolar_conv.h).
//
// Forward: at::parallel_for over blocks of kBlockPixels output pixels of one image. Each pixel
// computes its geometry once, then for each tap the four bilinear corners, and gathers the C
// channels from channels-last features (one contiguous row per corner; NCHW input is copied) into
// a column buffer cols [P, K*C]; one BLAS call then writes the block's outputs, out[n, :, block] =
// w [Cout, K*C] @ cols^T into an NCHW output, or out[n, block, :] = cols @ w^T into a channels-last
// one (weights repacked as [K][C][Cout]). The BLAS kernel is vectorised for the
// machine it runs on, while this file is compiled for the baseline ISA: against the per-tap
// multiply-add it replaced, 974 -> 562 ms at 640x480 with C = Cout = 8 and 232 -> 133 ms at
// 160x120 with C = Cout = 32 (benchmarks/bench_ops.py --device cpu, 2-core AVX2 VM, 2026-12-18).
// Backward: the same blocks and BLAS calls in reverse, over (image n, block of channels) items
// (as few channel blocks as keep every thread busy): per pixel block, grad_weight's slice
// += g [Cout, P] @ cols [P, K*cb] and the column gradients g^T @ w [P, K*cb] are scattered into the
// item's channels of a channels-last grad_src. An item owns its outputs, so there are no races.
// Common input-channel counts (4, 8, 16, 32) are compile-time constants so that the channel loops
// of gather and scatter unroll and vectorise.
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

//! The bilinear corners of every tap of pixels p0 .. p0 + P - 1 of one image (camera `cam`,
//! hypotheses `hyp` [H*W]); valid[p * K + k] is false where the pixel's point is behind the source
//! camera or the tap falls outside the image (its corners are then not written).
template <typename acc_t>
void block_taps(const acc_t* cam, const acc_t* hyp, int64_t p0, int64_t P, int W, int Hs, int Ws, int K,
                Bilinear<acc_t>* taps, uint8_t* valid) {
  for (int64_t p = 0; p < P; ++p) {
    const int64_t pix = p0 + p;
    const int i = static_cast<int>(pix / W);
    const int j = static_cast<int>(pix - int64_t(i) * W);
    const EpipolarPoint<acc_t> g = epipolar_point<acc_t>(cam, acc_t(j) + acc_t(0.5), acc_t(i) + acc_t(0.5), hyp[pix]);
    for (int k = 0; k < K; ++k) {
      const acc_t off = acc_t(k - kTapCenter);
      valid[p * K + k] =
          g.in_front && bilinear_corners<acc_t>(g.px + off * g.ux, g.py + off * g.uy, Hs, Ws, taps[p * K + k]);
    }
  }
}

//! cols [P, K, cb]: the bilinear samples of channels-last features `base` (pixel stride C, the
//! block's first channel at offset 0) at every tap, zero for invalid taps. cb == FIXED_C > 0: the
//! channel loop has that compile-time length.
template <typename acc_t, int FIXED_C>
void gather_block(acc_t* __restrict__ cols, const Bilinear<acc_t>* taps, const uint8_t* valid, int64_t P, int K,
                  const acc_t* base, int64_t C, int64_t cb) {
  const bool fixed = FIXED_C > 0 && cb == FIXED_C;
  for (int64_t t = 0; t < P * K; ++t) {
    acc_t* __restrict__ v = cols + t * cb;
    if (!valid[t]) {
      std::fill(v, v + cb, acc_t(0));
      continue;
    }
    const Bilinear<acc_t>& s = taps[t];
    const acc_t w0 = s.w[0], w1 = s.w[1], w2 = s.w[2], w3 = s.w[3];
    const acc_t* __restrict__ q0 = base + int64_t(s.off[0]) * C;
    const acc_t* __restrict__ q1 = base + int64_t(s.off[1]) * C;
    const acc_t* __restrict__ q2 = base + int64_t(s.off[2]) * C;
    const acc_t* __restrict__ q3 = base + int64_t(s.off[3]) * C;
    if constexpr (FIXED_C > 0) {
      if (fixed) {
#pragma GCC unroll 32
        for (int c = 0; c < FIXED_C; ++c) v[c] = w0 * q0[c] + w1 * q1[c] + w2 * q2[c] + w3 * q3[c];
        continue;
      }
    }
    for (int64_t c = 0; c < cb; ++c) v[c] = w0 * q0[c] + w1 * q1[c] + w2 * q2[c] + w3 * q3[c];
  }
}

//! The adjoint of gather_block: adds the column gradients gcols [P, K, cb] into the channels-last
//! gradient `base` (pixel stride C) with the bilinear weights.
template <typename acc_t, int FIXED_C>
void scatter_block(acc_t* base, const acc_t* __restrict__ gcols, const Bilinear<acc_t>* taps, const uint8_t* valid,
                   int64_t P, int K, int64_t C, int64_t cb) {
  const bool fixed = FIXED_C > 0 && cb == FIXED_C;
  for (int64_t t = 0; t < P * K; ++t) {
    if (!valid[t]) continue;
    const Bilinear<acc_t>& s = taps[t];
    const acc_t* __restrict__ g = gcols + t * cb;
    for (int q = 0; q < 4; ++q) {
      const acc_t w = s.w[q];
      if (w == acc_t(0)) continue;
      acc_t* __restrict__ row = base + int64_t(s.off[q]) * C;
      if constexpr (FIXED_C > 0) {
        if (fixed) {
#pragma GCC unroll 32
          for (int c = 0; c < FIXED_C; ++c) row[c] += w * g[c];
          continue;
        }
      }
      for (int64_t c = 0; c < cb; ++c) row[c] += w * g[c];
    }
  }
}

//! Forward on channels-last features `src` [N, Hs, Ws, C] (acc_t) into `out` [N, Cout, H, W]
//! (NCHW- or channels-last-contiguous); `wpack` [K, C, Cout] and `bias` [Cout] (or undefined) in acc_t. FIXED_C > 0:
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
  const int64_t blocks = (HW + kBlockPixels - 1) / kBlockPixels;  // per image
  const bool direct = out.scalar_type() == wpack.scalar_type();  // else via an acc_t buffer
  // NCHW: out[n, :, block] = w [Cout, K*C] @ cols^T; channels-last: out[n, block, :] = cols @ w^T
  const bool nhwc = !out.is_contiguous();
  const at::Tensor out3 = nhwc ? out.permute({0, 2, 3, 1}).view({N, HW, Cout}) : out.view({N, Cout, HW});
  const at::Tensor w_kc = wpack.view({KC, Cout});
  const at::Tensor bias_b = bias.defined() ? (nhwc ? bias.view({1, Cout}) : bias.view({Cout, 1})) : at::Tensor();
  at::parallel_for(0, N * blocks, 1, [&](int64_t begin, int64_t end) {
    // the few ATen calls per block are this op's internals: kept out of a profiler's trace
    const at::DisableRecordFunctionGuard not_recorded;
    const at::Tensor cols = at::empty({kBlockPixels, KC}, wpack.options());
    const at::Tensor buffer = direct ? at::Tensor() : at::empty({Cout * kBlockPixels}, wpack.options());
    std::vector<Bilinear<acc_t>> taps(kBlockPixels * K);
    std::vector<uint8_t> valid(kBlockPixels * K);
    for (int64_t item = begin; item < end; ++item) {
      const int64_t n = item / blocks;
      const int64_t p0 = (item - n * blocks) * kBlockPixels;
      const int64_t P = std::min<int64_t>(HW - p0, kBlockPixels);
      block_taps<acc_t>(cams + n * kCamStride, hyp + n * HW, p0, P, W, Hs, Ws, K, taps.data(), valid.data());
      gather_block<acc_t, FIXED_C>(cols.data_ptr<acc_t>(), taps.data(), valid.data(), P, K, src + n * plane * C, C, C);
      const at::Tensor block = cols.narrow(0, 0, P);  // [P, K*C]
      // [P, Cout] rows Cout apart, or [Cout, P] rows HW apart
      at::Tensor dst = nhwc ? out3.select(0, n).narrow(0, p0, P) : out3.select(0, n).narrow(1, p0, P);
      at::Tensor acc = direct ? dst : buffer.narrow(0, 0, P * Cout).view(dst.sizes());
      // single-threaded inside the parallel region
      if (nhwc) {
        at::mm_out(acc, block, w_kc);
      } else {
        at::mm_out(acc, w_kc.t(), block.t());
      }
      if (bias_b.defined()) acc.add_(bias_b);
      if (!direct) dst.copy_(acc);
    }
  });
}

template <typename acc_t, int FIXED_C>
void backward_impl(const at::Tensor& grad_out, const acc_t* src, const acc_t* hyp, const acc_t* cams,
                   const at::Tensor& weight, acc_t* grad_src, acc_t* gw_part, int64_t N, int64_t C_rt, int Hs,
                   int Ws, int H, int W, int K, int64_t blocks, int64_t per_block) {
  const int64_t C = FIXED_C > 0 ? FIXED_C : C_rt;
  const int64_t Cout = weight.size(0);
  const int64_t HW = int64_t(H) * W;
  const int64_t plane = int64_t(Hs) * Ws;
  const int64_t pixel_blocks = (HW + kBlockPixels - 1) / kBlockPixels;
  const at::Tensor w_kc = weight.permute({0, 2, 1}).contiguous();  // [Cout, K, C]
  at::parallel_for(0, N * blocks, 1, [&](int64_t begin, int64_t end) {
    const at::DisableRecordFunctionGuard not_recorded;
    std::vector<Bilinear<acc_t>> taps(kBlockPixels * K);
    std::vector<uint8_t> valid(kBlockPixels * K);
    for (int64_t item = begin; item < end; ++item) {
      const int64_t n = item / blocks;
      const int64_t c0 = (item - n * blocks) * per_block;
      const int64_t cb = std::min<int64_t>(C - c0, per_block);
      const int64_t KB = int64_t(K) * cb;
      const at::Tensor w_blk = w_kc.narrow(2, c0, cb).reshape({Cout, KB});  // [Cout, K*cb]
      const at::Tensor cols = at::empty({kBlockPixels, KB}, weight.options());
      acc_t* const cp = cols.data_ptr<acc_t>();
      // this item's [Cout, K*cb] slice of the partial weight gradient (see epipolar_conv_backward_cpu)
      at::Tensor gw_blk;
      if (gw_part != nullptr) gw_blk = at::from_blob(gw_part + (n * C + c0) * K * Cout, {Cout, KB}, weight.options());
      const at::Tensor go_n = grad_out.select(0, n);  // [Cout, HW]
      for (int64_t pb = 0; pb < pixel_blocks; ++pb) {
        const int64_t p0 = pb * kBlockPixels;
        const int64_t P = std::min<int64_t>(HW - p0, kBlockPixels);
        block_taps<acc_t>(cams + n * kCamStride, hyp + n * HW, p0, P, W, Hs, Ws, K, taps.data(), valid.data());
        const at::Tensor go = go_n.narrow(1, p0, P);  // [Cout, P], rows HW apart
        const at::Tensor block = cols.narrow(0, 0, P);  // [P, K*cb]
        if (gw_part != nullptr) {
          gather_block<acc_t, FIXED_C>(cp, taps.data(), valid.data(), P, K, src + n * plane * C + c0, C, cb);
          gw_blk.addmm_(go, block);
        }
        if (grad_src != nullptr) {
          at::Tensor gcols = block;
          at::mm_out(gcols, go.t(), w_blk);  // the column gradients, in the same buffer
          scatter_block<acc_t, FIXED_C>(grad_src + n * plane * C + c0, cp, taps.data(), valid.data(), P, K, C, cb);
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
  // channel blocks per image: enough items for every thread, as few as possible (each block
  // recomputes the geometry and the bilinear corners)
  const int64_t threads = std::max<int64_t>(1, at::get_num_threads());
  const int64_t blocks_wanted = std::min<int64_t>(C, (threads + N - 1) / N);
  const int64_t per_block = (C + blocks_wanted - 1) / blocks_wanted;
  const int64_t blocks = (C + per_block - 1) / per_block;  // none empty
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "epipolar_conv_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const at::ScalarType acc = hyp.scalar_type();
    const at::Tensor w_acc = weight.to(acc);
    const at::Tensor go = grad_out.to(acc).contiguous().view({N, Cout, int64_t(H) * W});
    const at::Tensor src_nhwc = src.permute({0, 2, 3, 1}).to(acc).contiguous();
    at::Tensor gs_nhwc;
    if (grad_src.defined()) gs_nhwc = at::zeros({N, Hs, Ws, C}, hyp.options());
    // per image, the blocks' [Cout, K, cb] weight-gradient slices one after another
    at::Tensor gw_part;
    if (grad_weight.defined()) gw_part = at::zeros({N, C * K * Cout}, hyp.options());
    IBMVS_SIZE_SWITCH(C, [&] {
      backward_impl<acc_t, FIXED>(go, src_nhwc.data_ptr<acc_t>(), hyp.data_ptr<acc_t>(), cams.data_ptr<acc_t>(),
                                  w_acc, gs_nhwc.defined() ? gs_nhwc.data_ptr<acc_t>() : nullptr,
                                  gw_part.defined() ? gw_part.data_ptr<acc_t>() : nullptr, N, C, Hs, Ws, H, W, K,
                                  blocks, per_block);
    });
    if (grad_src.defined()) grad_src.add_(gs_nhwc.permute({0, 3, 1, 2}));
    if (grad_weight.defined()) {
      const at::Tensor total = gw_part.sum(0);
      for (int64_t c0 = 0; c0 < C; c0 += per_block) {
        const int64_t cb = std::min<int64_t>(C - c0, per_block);
        const at::Tensor slice = total.narrow(0, c0 * K * Cout, cb * K * Cout).view({Cout, K, cb});
        grad_weight.narrow(1, c0, cb).add_(slice.permute({0, 2, 1}));  // -> [Cout, cb, K]
      }
    }
  });
}

}  // namespace ibmvs
