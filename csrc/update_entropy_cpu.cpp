// CPU kernels of the hypothesis update + fusion and of the mask entropy (see update_entropy.h).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <limits>

#include "epipolar_geometry.h"
#include "update_entropy.h"

namespace ibmvs {
namespace {

constexpr int64_t kGrain = 4096;

//! Fused hypothesis of one pixel and (optionally) the per-source hypotheses; `stride` is H*W.
//! Softmax over sources of -w_s, evaluated online (running maximum), so each input is read once.
template <typename in_t, typename acc_t>
inline acc_t update_pixel(acc_t h, acc_t step, const in_t* m, const in_t* w, int64_t S, int64_t stride,
                          acc_t* hs_out) {
  if (w == nullptr) {  // mean
    acc_t sum = 0;
    for (int64_t s = 0; s < S; ++s) {
      const acc_t hs = h - step * (acc_t(2) * acc_t(m[s * stride]) - acc_t(1));
      if (hs_out != nullptr) hs_out[s * stride] = hs;
      sum += hs;
    }
    return sum / acc_t(S);
  }
  acc_t mx = 0, z = 0, a = 0;
  for (int64_t s = 0; s < S; ++s) {
    const acc_t hs = h - step * (acc_t(2) * acc_t(m[s * stride]) - acc_t(1));
    if (hs_out != nullptr) hs_out[s * stride] = hs;
    const acc_t x = -acc_t(w[s * stride]);
    if (s == 0) {
      mx = x;
      z = 1;
      a = hs;
    } else if (x > mx) {
      const acc_t r = std::exp(mx - x);
      z = z * r + acc_t(1);
      a = a * r + hs;
      mx = x;
    } else {
      const acc_t e = std::exp(x - mx);
      z += e;
      a += e * hs;
    }
  }
  return a / z;
}

}  // namespace

void hypothesis_update_cpu(const at::Tensor& h, const at::Tensor& masks, const at::Tensor& logits,
                           const at::Tensor& step, at::Tensor& out_fused, at::Tensor& out_per_source) {
  const int64_t B = masks.size(0), S = masks.size(1), HW = masks.size(2) * masks.size(3);
  AT_DISPATCH_FLOATING_TYPES(h.scalar_type(), "hypothesis_update_cpu", [&] {
    using acc_t = scalar_t;
    const acc_t* hp = h.data_ptr<acc_t>();
    const acc_t* sp = step.data_ptr<acc_t>();
    acc_t* fp = out_fused.data_ptr<acc_t>();
    acc_t* pp = out_per_source.defined() ? out_per_source.data_ptr<acc_t>() : nullptr;
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, masks.scalar_type(), "hypothesis_update_cpu_in", [&] {
      using in_t = scalar_t;
      const in_t* mp = masks.data_ptr<in_t>();
      const in_t* wp = logits.defined() ? logits.data_ptr<in_t>() : nullptr;
      at::parallel_for(0, B * HW, kGrain, [&](int64_t begin, int64_t end) {
        for (int64_t idx = begin; idx < end; ++idx) {
          const int64_t b = idx / HW;
          const int64_t pix = idx - b * HW;
          const int64_t base = b * S * HW + pix;
          fp[idx] = update_pixel<in_t, acc_t>(hp[idx], sp[b], mp + base, wp != nullptr ? wp + base : nullptr, S, HW,
                                              pp != nullptr ? pp + base : nullptr);
        }
      });
    });
  });
}

void entropy_forward_cpu(const at::Tensor& masks, double eps, at::Tensor& out) {
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, masks.scalar_type(), "entropy_forward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* m = masks.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    const acc_t e = static_cast<acc_t>(eps);
    at::parallel_for(0, masks.numel(), kGrain, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) o[i] = static_cast<scalar_t>(binary_entropy<acc_t>(acc_t(m[i]), e));
    });
  });
}

void entropy_backward_cpu(const at::Tensor& grad, const at::Tensor& masks, double eps, at::Tensor& out) {
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, masks.scalar_type(), "entropy_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* m = masks.data_ptr<scalar_t>();
    const scalar_t* g = grad.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    const acc_t e = static_cast<acc_t>(eps);
    at::parallel_for(0, masks.numel(), kGrain, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i)
        o[i] = static_cast<scalar_t>(acc_t(g[i]) * binary_entropy_grad<acc_t>(acc_t(m[i]), e));
    });
  });
}

void sigmoid_entropy_cpu(const at::Tensor& logits, double eps, at::Tensor& masks, at::Tensor& ent) {
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, logits.scalar_type(), "sigmoid_entropy_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* z = logits.data_ptr<scalar_t>();
    scalar_t* mo = masks.data_ptr<scalar_t>();
    scalar_t* eo = ent.data_ptr<scalar_t>();
    const acc_t e = static_cast<acc_t>(eps);
    at::parallel_for(0, logits.numel(), kGrain, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const scalar_t b = static_cast<scalar_t>(acc_t(1) / (acc_t(1) + std::exp(-acc_t(z[i]))));
        mo[i] = b;
        eo[i] = static_cast<scalar_t>(binary_entropy<acc_t>(acc_t(b), e));
      }
    });
  });
}

}  // namespace ibmvs
