// Branch-free float32 exp / log / log1p for the CPU elementwise kernels, written so that the
// compiler vectorises loops that call them (std::exp / std::log are scalar library calls).
//
// The polynomials are the classic Cephes single-precision ones (about 1 ulp on the arguments
// used here: log and log1p on [1e-38, 1], exp on [-88, 88]); NaN propagates, log(0) = -inf,
// exp(-inf) = 0, exp(x > 88.37) = inf.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
// an AVX2+FMA clone of the function next to the baseline one, chosen at load time (GCC ifunc)
#define IBMVS_CPU_CLONES __attribute__((target_clones("avx2,fma", "default")))
#else
#define IBMVS_CPU_CLONES
#endif

namespace ibmvs {
namespace cpu_math {

inline float as_float(int32_t i) {
  float f;
  std::memcpy(&f, &i, sizeof f);
  return f;
}

inline int32_t as_int(float f) {
  int32_t i;
  std::memcpy(&i, &f, sizeof i);
  return i;
}

//! Natural logarithm: log(x) for x > 0 (subnormals included), -inf for 0, NaN for x < 0 or NaN.
inline float log(float x) {
  const bool sub = x < std::numeric_limits<float>::min();
  const float xs = sub ? x * 8388608.0f : x;  // 2^23 brings subnormals into the normal range
  const int32_t bits = as_int(xs);
  float e = static_cast<float>(((bits >> 23) & 0xff) - 126 - (sub ? 23 : 0));
  float m = as_float((bits & 0x007fffff) | 0x3f000000);  // xs = m 2^e, m in [0.5, 1)
  const bool small = m < 0.707106781186547524f;
  e = small ? e - 1.0f : e;
  m = small ? m + m - 1.0f : m - 1.0f;
  const float z = m * m;
  float y = 7.0376836292e-2f;
  y = y * m - 1.1514610310e-1f;
  y = y * m + 1.1676998740e-1f;
  y = y * m - 1.2420140846e-1f;
  y = y * m + 1.4249322787e-1f;
  y = y * m - 1.6668057665e-1f;
  y = y * m + 2.0000714765e-1f;
  y = y * m - 2.4999993993e-1f;
  y = y * m + 3.3333331174e-1f;
  y = y * m * z;
  y += -2.12194440e-4f * e;
  y += -0.5f * z;
  float r = m + y + 0.693359375f * e;
  r = (x == 0.0f) ? -std::numeric_limits<float>::infinity() : r;
  r = (x == std::numeric_limits<float>::infinity()) ? x : r;
  r = ((x < 0.0f) | (x != x)) ? std::numeric_limits<float>::quiet_NaN() : r;  // | not ||: no branch
  return r;
}

//! log(1 + x) for x > -1, accurate also for tiny |x| (log(u) x / (u - 1) with u = 1 + x).
inline float log1p(float x) {
  const float u = 1.0f + x;
  const float d = u - 1.0f;
  const float r = log(u) * (x / (d == 0.0f ? 1.0f : d));
  return d == 0.0f ? x : r;
}

//! e^x.
inline float exp(float x) {
  const float hi = 88.3762626647949f, lo = -87.3365447505531f;
  const float xc = std::min(std::max(x, lo), hi);  // (min/max if-convert; nested ?: do not under AVX)
  // n = round(x log2(e)) by the 1.5 * 2^23 shifter: no library call (SSE2 has no rounding
  // instruction) and no float / int conversions or selects, so the loop vectorises
  const float shifter = 12582912.0f;
  const float t = xc * 1.44269504088896341f + shifter;
  const int32_t ni = as_int(t) - as_int(shifter);
  const float fx = t - shifter;
  float r = xc - fx * 0.693359375f;
  r = r - fx * -2.12194440e-4f;
  const float z = r * r;
  float y = 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * z + r + 1.0f;
  const float p2 = as_float((ni + 127) << 23);
  float out = y * p2;
  out = x < lo ? 0.0f : out;
  out = x > hi ? std::numeric_limits<float>::infinity() : out;
  out = (x != x) ? x : out;
  return out;
}

}  // namespace cpu_math
}  // namespace ibmvs
