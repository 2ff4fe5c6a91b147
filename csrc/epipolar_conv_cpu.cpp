// CPU kernels of the fused epipolar deformable convolution (see epipolar_conv.h).
//
// Forward: at::parallel_for over the N*H*W output pixels; each pixel computes its geometry once,
// then for each tap the four bilinear corners, gathers the C channels and accumulates all Cout
// outputs (weights repacked as [K][C][Cout] so that the innermost loop is contiguous).
// Backward: at::parallel_for over (n, c) pairs; each pair owns its grad_src plane and a private
// slice of a [N, C, K, Cout] partial grad_weight buffer (summed over n at the end), so there are no
// races and the result does not depend on the thread count.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <vector>

#include "epipolar_conv.h"
#include "epipolar_geometry.h"

namespace ibmvs {
namespace {

constexpr int64_t kGrainPixels = 512;

template <typename scalar_t, typename acc_t>
void forward_impl(const scalar_t* src, const acc_t* hyp, const acc_t* cams, const acc_t* wpack, const scalar_t* bias,
                  scalar_t* out, int64_t N, int64_t C, int Hs, int Ws, int H, int W, int64_t Cout, int K) {
  const int64_t HW = int64_t(H) * W;
  const int64_t plane = int64_t(Hs) * Ws;
  at::parallel_for(0, N * HW, kGrainPixels, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc(Cout);
    for (int64_t idx = begin; idx < end; ++idx) {
      const int64_t n = idx / HW;
      const int64_t pix = idx - n * HW;
      const int i = static_cast<int>(pix / W);
      const int j = static_cast<int>(pix - int64_t(i) * W);
      std::fill(acc.begin(), acc.end(), acc_t(0));
      const EpipolarPoint<acc_t> g =
          epipolar_point<acc_t>(cams + n * kCamStride, acc_t(j) + acc_t(0.5), acc_t(i) + acc_t(0.5), hyp[idx]);
      if (g.in_front) {
        const scalar_t* base = src + n * C * plane;
        for (int k = 0; k < K; ++k) {
          const acc_t off = acc_t(k - kTapCenter);
          Bilinear<acc_t> s;
          if (!bilinear_corners<acc_t>(g.px + off * g.ux, g.py + off * g.uy, Hs, Ws, s)) continue;
          const acc_t* wk = wpack + int64_t(k) * C * Cout;
          const scalar_t* f = base;
          for (int64_t c = 0; c < C; ++c, f += plane) {
            const acc_t v = s.w[0] * acc_t(f[s.off[0]]) + s.w[1] * acc_t(f[s.off[1]]) +
                            s.w[2] * acc_t(f[s.off[2]]) + s.w[3] * acc_t(f[s.off[3]]);
            const acc_t* wkc = wk + c * Cout;
            acc_t* a = acc.data();
            for (int64_t o = 0; o < Cout; ++o) a[o] += wkc[o] * v;
          }
        }
      }
      scalar_t* o_ptr = out + n * Cout * HW + pix;
      for (int64_t o = 0; o < Cout; ++o) {
        acc_t r = acc[o];
        if (bias != nullptr) r += acc_t(bias[o]);
        o_ptr[o * HW] = static_cast<scalar_t>(r);
      }
    }
  });
}

template <typename scalar_t, typename acc_t>
void backward_impl(const scalar_t* grad_out, const scalar_t* src, const acc_t* hyp, const acc_t* cams,
                   const acc_t* wpack, acc_t* grad_src, acc_t* gw_part, int64_t N, int64_t C, int Hs, int Ws, int H,
                   int W, int64_t Cout, int K) {
  const int64_t HW = int64_t(H) * W;
  const int64_t plane = int64_t(Hs) * Ws;
  at::parallel_for(0, N * C, 1, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> g(Cout);
    for (int64_t item = begin; item < end; ++item) {
      const int64_t n = item / C;
      const int64_t c = item - n * C;
      const scalar_t* f = src + item * plane;  // (n, c) plane
      acc_t* gs = grad_src != nullptr ? grad_src + item * plane : nullptr;
      acc_t* gw = gw_part != nullptr ? gw_part + item * K * Cout : nullptr;  // [K][Cout] of (n, c)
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
          if (gw != nullptr) {
            const acc_t v = s.w[0] * acc_t(f[s.off[0]]) + s.w[1] * acc_t(f[s.off[1]]) +
                            s.w[2] * acc_t(f[s.off[2]]) + s.w[3] * acc_t(f[s.off[3]]);
            acc_t* gwk = gw + int64_t(k) * Cout;
            for (int64_t o = 0; o < Cout; ++o) gwk[o] += g[o] * v;
          }
          if (gs != nullptr) {
            const acc_t* wkc = wpack + (int64_t(k) * C + c) * Cout;
            acc_t tsum = 0;
            for (int64_t o = 0; o < Cout; ++o) tsum += g[o] * wkc[o];
            for (int q = 0; q < 4; ++q) {
              if (s.w[q] != acc_t(0)) gs[s.off[q]] += s.w[q] * tsum;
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

}  // namespace

void epipolar_conv_forward_cpu(const at::Tensor& src, const at::Tensor& hyp, const at::Tensor& cams,
                               const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out) {
  const int64_t N = src.size(0), C = src.size(1), Cout = weight.size(0);
  const int Hs = static_cast<int>(src.size(2)), Ws = static_cast<int>(src.size(3));
  const int H = static_cast<int>(out.size(2)), W = static_cast<int>(out.size(3));
  const int K = static_cast<int>(weight.size(2));
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "epipolar_conv_forward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const at::Tensor wpack = pack_weight(weight, hyp.scalar_type());
    forward_impl<scalar_t, acc_t>(src.data_ptr<scalar_t>(), hyp.data_ptr<acc_t>(), cams.data_ptr<acc_t>(),
                                  wpack.data_ptr<acc_t>(), bias.defined() ? bias.data_ptr<scalar_t>() : nullptr,
                                  out.data_ptr<scalar_t>(), N, C, Hs, Ws, H, W, Cout, K);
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
    backward_impl<scalar_t, acc_t>(grad_out.data_ptr<scalar_t>(), src.data_ptr<scalar_t>(), hyp.data_ptr<acc_t>(),
                                   cams.data_ptr<acc_t>(), wpack.data_ptr<acc_t>(),
                                   grad_src.defined() ? grad_src.data_ptr<acc_t>() : nullptr,
                                   gw_part.defined() ? gw_part.data_ptr<acc_t>() : nullptr, N, C, Hs, Ws, H, W,
                                   Cout, K);
    if (grad_weight.defined()) grad_weight.add_(gw_part.sum(0).permute({2, 0, 1}));  // [C,K,Cout] -> [Cout,C,K]
  });
}

}  // namespace ibmvs
