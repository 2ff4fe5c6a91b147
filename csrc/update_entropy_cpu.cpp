// CPU kernels of the hypothesis update + fusion and of the mask entropy (see update_entropy.h).
//
// float32 runs through plain loops over pixels that the compiler vectorises (cpu_math.h's exp /
// log instead of library calls; an AVX2 clone where GCC supports target_clones); the other
// dtypes through the generic per-pixel code.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "cpu_math.h"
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

// ------------------------------------------------------------------ vectorisable float32 loops
constexpr int64_t kChunk = 256;

IBMVS_CPU_CLONES void update_f32(const float* h, float step, const float* m, const float* w, int64_t S,
                                 int64_t stride, int64_t n, float* fused, float* hs_out) {
  float mx[kChunk], z[kChunk], a[kChunk];
  for (int64_t p0 = 0; p0 < n; p0 += kChunk) {
    const int64_t len = std::min(kChunk, n - p0);
    for (int64_t p = 0; p < len; ++p) {
      z[p] = 0.0f;
      a[p] = 0.0f;
    }
    if (w != nullptr) {  // softmax over sources of -w: maximum first, then one exp per source
      for (int64_t p = 0; p < len; ++p) mx[p] = -w[p0 + p];
      for (int64_t s = 1; s < S; ++s) {
        const float* ws = w + s * stride + p0;
        for (int64_t p = 0; p < len; ++p) mx[p] = -ws[p] > mx[p] ? -ws[p] : mx[p];
      }
    }
    for (int64_t s = 0; s < S; ++s) {
      const float* ms = m + s * stride + p0;
      const float* hp = h + p0;
      float* hs_s = hs_out != nullptr ? hs_out + s * stride + p0 : nullptr;
      if (w != nullptr) {
        const float* ws = w + s * stride + p0;
        for (int64_t p = 0; p < len; ++p) {
          const float hs = hp[p] - step * (2.0f * ms[p] - 1.0f);
          const float e = cpu_math::exp(-ws[p] - mx[p]);
          z[p] += e;
          a[p] += e * hs;
        }
      } else {
        for (int64_t p = 0; p < len; ++p) a[p] += hp[p] - step * (2.0f * ms[p] - 1.0f);
      }
      if (hs_s != nullptr) {
        for (int64_t p = 0; p < len; ++p) hs_s[p] = hp[p] - step * (2.0f * ms[p] - 1.0f);
      }
    }
    const float inv_s = 1.0f / static_cast<float>(S);
    if (w != nullptr) {
      for (int64_t p = 0; p < len; ++p) fused[p0 + p] = a[p] / z[p];
    } else {
      for (int64_t p = 0; p < len; ++p) fused[p0 + p] = a[p] * inv_s;
    }
  }
}

inline float entropy_f32_one(float x, float lo, float hi) {
  const float b = x < lo ? lo : (x > hi ? hi : x);
  return -(b * cpu_math::log(b) + (1.0f - b) * cpu_math::log1p(-b));
}

IBMVS_CPU_CLONES void entropy_f32(const float* m, float* out, int64_t n, float eps) {
  const float lo = eps, hi = 1.0f - eps;
  for (int64_t i = 0; i < n; ++i) out[i] = entropy_f32_one(m[i], lo, hi);
}

IBMVS_CPU_CLONES void entropy_backward_f32(const float* g, const float* m, float* out, int64_t n, float eps) {
  const float lo = eps, hi = 1.0f - eps;
  for (int64_t i = 0; i < n; ++i) {
    const float x = m[i];
    const float gi = g[i];  // loaded unconditionally: a conditional load blocks vectorisation
    const float xc = std::min(std::max(x, lo), hi);
    const bool inside = xc == x;  // false where the clamp is active and for NaN (torch.clamp's rule)
    const float d = cpu_math::log1p(-xc) - cpu_math::log(xc);
    out[i] = inside ? gi * d : 0.0f;
  }
}

IBMVS_CPU_CLONES void sigmoid_entropy_f32(const float* z, float* masks, float* ent, int64_t n, float eps) {
  const float lo = eps, hi = 1.0f - eps;
  for (int64_t i = 0; i < n; ++i) {
    const float b = 1.0f / (1.0f + cpu_math::exp(-z[i]));
    masks[i] = b;
    ent[i] = entropy_f32_one(b, lo, hi);
  }
}

}  // namespace

void hypothesis_update_cpu(const at::Tensor& h, const at::Tensor& masks, const at::Tensor& logits,
                           const at::Tensor& step, at::Tensor& out_fused, at::Tensor& out_per_source) {
  const int64_t B = masks.size(0), S = masks.size(1), HW = masks.size(2) * masks.size(3);
  if (h.scalar_type() == at::kFloat && masks.scalar_type() == at::kFloat) {
    const float* hp = h.data_ptr<float>();
    const float* sp = step.data_ptr<float>();
    const float* mp = masks.data_ptr<float>();
    const float* wp = logits.defined() ? logits.data_ptr<float>() : nullptr;
    float* fp = out_fused.data_ptr<float>();
    float* pp = out_per_source.defined() ? out_per_source.data_ptr<float>() : nullptr;
    at::parallel_for(0, B * HW, kGrain, [&](int64_t begin, int64_t end) {
      for (int64_t idx = begin; idx < end;) {  // split the range at view boundaries
        const int64_t b = idx / HW;
        const int64_t pix = idx - b * HW;
        const int64_t len = std::min(end - idx, HW - pix);
        const int64_t base = b * S * HW + pix;
        update_f32(hp + idx, sp[b], mp + base, wp != nullptr ? wp + base : nullptr, S, HW, len, fp + idx,
                   pp != nullptr ? pp + base : nullptr);
        idx += len;
      }
    });
    return;
  }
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
  if (masks.scalar_type() == at::kFloat) {
    const float* m = masks.data_ptr<float>();
    float* o = out.data_ptr<float>();
    at::parallel_for(0, masks.numel(), kGrain, [&](int64_t begin, int64_t end) {
      entropy_f32(m + begin, o + begin, end - begin, static_cast<float>(eps));
    });
    return;
  }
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
  if (masks.scalar_type() == at::kFloat) {
    const float* m = masks.data_ptr<float>();
    const float* g = grad.data_ptr<float>();
    float* o = out.data_ptr<float>();
    at::parallel_for(0, masks.numel(), kGrain, [&](int64_t begin, int64_t end) {
      entropy_backward_f32(g + begin, m + begin, o + begin, end - begin, static_cast<float>(eps));
    });
    return;
  }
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
  if (logits.scalar_type() == at::kFloat) {
    const float* z = logits.data_ptr<float>();
    float* mo = masks.data_ptr<float>();
    float* eo = ent.data_ptr<float>();
    at::parallel_for(0, logits.numel(), kGrain, [&](int64_t begin, int64_t end) {
      sigmoid_entropy_f32(z + begin, mo + begin, eo + begin, end - begin, static_cast<float>(eps));
    });
    return;
  }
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
