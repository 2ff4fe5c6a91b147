// Per-pixel epipolar geometry and bilinear-sampling helpers shared by the CPU and CUDA kernels.
//
// Pure C++ (no ATen), usable from host code, device code and the stand-alone compile check.
// The math is the one of ibmvs.geometry.epipolar_geometry / epipolar_sample_points:
//
//   a = M p~            with M = K_src R K_ref^-1 and p~ = (u, v, 1), (u, v) = (j + 0.5, i + 0.5)
//   b = K_src t
//   x = a + b H         (H = inverse depth; x is the source projection scaled by 1/d)
//   p = x_xy / x_z      (x_z replaced by eps where |x_z| < eps)
//   z = x_z / H         (source depth; the samples count only where z > 0)
//   u = (a_xy b_z - a_z b_xy) / |.|, or (1, 0) where |.| <= eps
//
// and the tap k (0-based) samples at p + (k - 12) u. Sampling is bilinear with zero padding in
// COLMAP's corner convention: a point (x, y) in pixel units is read at array position
// (x - 0.5, y - 0.5), exactly like grid_sample(..., align_corners=False).
#pragma once

#include <cmath>
#include <cstdint>

#if defined(__CUDACC__) || defined(__HIPCC__)
#define IBMVS_HD __host__ __device__ __forceinline__
#else
#define IBMVS_HD inline
#endif

namespace ibmvs {

//! Number of entries of the packed per-pair camera: M (row-major 3x3) followed by b (3).
constexpr int kCamStride = 12;
//! Offset of tap 0 along the epipolar line: tap k samples at p + (k - kTapCenter) u.
constexpr int kTapCenter = 12;
//! Largest number of taps (the paper's 5x5 kernel).
constexpr int kMaxTaps = 25;
//! Degeneracy threshold of ibmvs.geometry.epipolar_geometry.
constexpr double kGeomEps = 1e-12;

//! Projection, unit epipolar direction and in-front flag of one reference pixel.
template <typename T>
struct EpipolarPoint {
  T px, py;  // projection in source pixel units (corner convention)
  T ux, uy;  // unit epipolar direction (towards increasing depth)
  bool in_front;  // the hypothesised point lies in front of the source camera (z > 0)
};

//! Geometry of reference pixel centre (u, v) with inverse depth h for the packed camera `cam`.
template <typename T>
IBMVS_HD EpipolarPoint<T> epipolar_point(const T* cam, T u, T v, T h) {
  const T eps = static_cast<T>(kGeomEps);
  const T a0 = u * cam[0] + v * cam[1] + cam[2];
  const T a1 = u * cam[3] + v * cam[4] + cam[5];
  const T a2 = u * cam[6] + v * cam[7] + cam[8];
  const T b0 = cam[9], b1 = cam[10], b2 = cam[11];
  const T x0 = a0 + b0 * h;
  const T x1 = a1 + b1 * h;
  const T x2 = a2 + b2 * h;
  EpipolarPoint<T> r;
  const T z = x2 / h;
  r.in_front = z > T(0);
  const T safe = (x2 < eps && x2 > -eps) ? eps : x2;
  r.px = x0 / safe;
  r.py = x1 / safe;
  const T d0 = a0 * b2 - a2 * b0;
  const T d1 = a1 * b2 - a2 * b1;
  const T n = std::sqrt(d0 * d0 + d1 * d1);
  if (n > eps) {
    r.ux = d0 / n;
    r.uy = d1 / n;
  } else {
    r.ux = T(1);
    r.uy = T(0);
  }
  return r;
}

//! The four corners of one bilinear sample: plane offsets (y * W + x) and weights.
//! Corners outside the image get weight 0 and offset 0, so reads stay in bounds.
template <typename T>
struct Bilinear {
  int32_t off[4];  // (y0, x0), (y0, x1), (y1, x0), (y1, x1)
  T w[4];
};

//! Bilinear corners of the point (x, y) given in pixel units (corner convention) on an H x W
//! plane. Returns false when no corner is inside (also for NaN or huge coordinates); `s` is then
//! not written.
template <typename T>
IBMVS_HD bool bilinear_corners(T x, T y, int H, int W, Bilinear<T>& s) {
  const T ix = x - T(0.5);
  const T iy = y - T(0.5);
  // written so that NaN fails: only points strictly inside (-1, W) x (-1, H) touch the image
  if (!(ix > T(-1) && ix < T(W) && iy > T(-1) && iy < T(H))) return false;
  const T fx0 = std::floor(ix);
  const T fy0 = std::floor(iy);
  const int xa = static_cast<int>(fx0);
  const int ya = static_cast<int>(fy0);
  const int xb = xa + 1;
  const int yb = ya + 1;
  const T tx = ix - fx0;
  const T ty = iy - fy0;
  const bool vxa = xa >= 0, vxb = xb < W, vya = ya >= 0, vyb = yb < H;
  const T wxa = T(1) - tx, wxb = tx, wya = T(1) - ty, wyb = ty;
  s.w[0] = (vya && vxa) ? wya * wxa : T(0);
  s.w[1] = (vya && vxb) ? wya * wxb : T(0);
  s.w[2] = (vyb && vxa) ? wyb * wxa : T(0);
  s.w[3] = (vyb && vxb) ? wyb * wxb : T(0);
  s.off[0] = (vya && vxa) ? ya * W + xa : 0;
  s.off[1] = (vya && vxb) ? ya * W + xb : 0;
  s.off[2] = (vyb && vxa) ? yb * W + xa : 0;
  s.off[3] = (vyb && vxb) ? yb * W + xb : 0;
  return true;
}

//! Binary entropy -(b log b + (1 - b) log(1 - b)) of b = m clamped to [eps, 1 - eps]
//! (NaN stays NaN, as with torch.clamp).
template <typename T>
IBMVS_HD T binary_entropy(T m, T eps) {
  const T lo = eps, hi = T(1) - eps;
  const T b = m < lo ? lo : (m > hi ? hi : m);
  return -(b * std::log(b) + (T(1) - b) * std::log1p(-b));
}

//! d binary_entropy / dm = log(1 - m) - log(m) inside [eps, 1 - eps] (bounds included, like
//! torch.clamp's gradient) and 0 where the clamp is active.
template <typename T>
IBMVS_HD T binary_entropy_grad(T m, T eps) {
  if (!(m >= eps && m <= T(1) - eps)) return T(0);
  return std::log1p(-m) - std::log(m);
}

}  // namespace ibmvs
