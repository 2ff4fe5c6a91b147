// Stand-alone C++ test of the CPU kernels (built by CMakeLists.txt as ibmvs_test_cpu; no Python).
//
// Checks against analytic values, independent of the Python reference:
//   * a translation-only camera pair whose epipolar line is horizontal, with features that are
//     linear in the pixel coordinate, so that each tap's bilinear sample equals its x position;
//   * points behind the source camera and outside the image give the bias only;
//   * the adjoint identities of the backward pass (the convolution is linear in the features and
//     in the weights): <g, f(x) - b> = <grad_x, x> = <grad_w, w>, and grad_b = sum g;
//   * the hypothesis update and the entropy at hand-computed values.
// Exit code 0 when every check passes.
#include <ATen/ATen.h>

#include <cmath>
#include <cstdio>
#include <string>

#include "epipolar_conv.h"
#include "update_entropy.h"

namespace {

int failures = 0;

void check(bool ok, const std::string& what) {
  std::printf("%s  %s\n", ok ? "ok  " : "FAIL", what.c_str());
  if (!ok) ++failures;
}

bool close(double a, double b, double tol) { return std::fabs(a - b) <= tol * (1.0 + std::fabs(b)); }

struct Pair {
  at::Tensor K_ref_inv, K_src, R, t;
};

//! Same pinhole camera for both views, source translated by (tx, 0, 0): the epipolar line is
//! horizontal and the projection of pixel (u, v) at inverse depth H is (u + f tx H, v).
Pair translated_pair(double f, double cx, double cy, double tx) {
  auto opts = at::TensorOptions().dtype(at::kDouble);
  at::Tensor K = at::tensor({f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0}, opts).view({1, 3, 3});
  return {at::linalg_inv(K), K, at::eye(3, opts).view({1, 3, 3}), at::tensor({tx, 0.0, 0.0}, opts).view({1, 3})};
}

void test_analytic_forward() {
  const int H = 6, W = 7, Hs = 16, Ws = 64, K = 25;
  const double f = 50.0, tx = 0.4, inv_depth = 1.0;  // shift f tx H = 20 px
  Pair cam = translated_pair(f, 3.5, 3.0, tx);
  auto opts = at::TensorOptions().dtype(at::kDouble);
  // channel 0 = x of the pixel centre, channel 1 = y of the pixel centre
  at::Tensor xs = (at::arange(Ws, opts) + 0.5).view({1, Ws}).expand({Hs, Ws});
  at::Tensor ys = (at::arange(Hs, opts) + 0.5).view({Hs, 1}).expand({Hs, Ws});
  at::Tensor src = at::stack({xs, ys}, 0).unsqueeze(0).contiguous();  // [1, 2, Hs, Ws]
  // output o < 25 reads channel 0 at tap o; output 25 reads channel 1 at the centre tap
  at::Tensor weight = at::zeros({K + 1, 2, K}, opts);
  for (int o = 0; o < K; ++o) weight[o][0][o] = 1.0;
  weight[K][1][12] = 1.0;
  at::Tensor bias = at::zeros({K + 1}, opts);
  at::Tensor hyp = at::full({1, 1, H, W}, inv_depth, opts);
  at::Tensor out = ibmvs::epipolar_deform_conv_forward(src, hyp, cam.K_ref_inv, cam.K_src, cam.R, cam.t, weight, bias);
  double worst = 0.0;
  for (int i = 0; i < H; ++i) {
    for (int j = 0; j < W; ++j) {
      const double u = j + 0.5, v = i + 0.5, px = u + f * tx * inv_depth;
      for (int o = 0; o < K; ++o) {
        // the direction is (-1, 0) (towards increasing depth the projection moves left)
        worst = std::max(worst, std::fabs(out[0][o][i][j].item<double>() - (px - (o - 12))));
      }
      worst = std::max(worst, std::fabs(out[0][K][i][j].item<double>() - v));
    }
  }
  check(worst < 1e-9, "analytic horizontal epipolar line: tap k samples x = p - (k - 12) (max err " +
                          std::to_string(worst) + ")");

  // behind the source camera (negative inverse depth gives z < 0): only the bias
  at::Tensor bias2 = at::arange(K + 1, opts);
  at::Tensor behind = ibmvs::epipolar_deform_conv_forward(src, -hyp, cam.K_ref_inv, cam.K_src, cam.R, cam.t, weight,
                                                          bias2);
  check(at::allclose(behind, bias2.view({1, K + 1, 1, 1}).expand_as(behind)), "behind the camera: bias only");
  // far outside the image (shift of 2000 px): only the bias
  Pair far = translated_pair(f, 3.5, 3.0, 40.0);
  at::Tensor outside = ibmvs::epipolar_deform_conv_forward(src, hyp, far.K_ref_inv, far.K_src, far.R, far.t, weight,
                                                           bias2);
  check(at::allclose(outside, bias2.view({1, K + 1, 1, 1}).expand_as(outside)), "outside the image: bias only");
}

void test_adjoint_backward() {
  at::manual_seed(0);
  auto opts = at::TensorOptions().dtype(at::kDouble);
  const int N = 2, C = 3, Cout = 4, K = 25, H = 9, W = 11, Hs = 12, Ws = 10;
  auto K_of = [&](double f, double cx, double cy) {
    return at::tensor({f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0}, opts).view({1, 3, 3}).repeat({N, 1, 1});
  };
  at::Tensor K_src = K_of(12.0, 5.0, 6.0);
  at::Tensor K_ref = K_of(10.0, 5.5, 4.5);
  // a small rotation about y and a baseline with a z component
  const double a = 0.1;
  at::Tensor R = at::tensor({std::cos(a), 0.0, std::sin(a), 0.0, 1.0, 0.0, -std::sin(a), 0.0, std::cos(a)}, opts)
                     .view({1, 3, 3})
                     .repeat({N, 1, 1});
  at::Tensor t = at::tensor({0.3, -0.1, 0.05, -0.2, 0.1, 0.2}, opts).view({N, 3});
  at::Tensor hyp = at::rand({N, 1, H, W}, opts) * 0.4 + 0.1;
  at::Tensor src = at::randn({N, C, Hs, Ws}, opts);
  at::Tensor weight = at::randn({Cout, C, K}, opts);
  at::Tensor bias = at::randn({Cout}, opts);
  at::Tensor g = at::randn({N, Cout, H, W}, opts);
  at::Tensor K_ref_inv = at::linalg_inv(K_ref);
  at::Tensor out = ibmvs::epipolar_deform_conv_forward(src, hyp, K_ref_inv, K_src, R, t, weight, bias);
  auto grads = ibmvs::epipolar_deform_conv_backward(g, src, hyp, K_ref_inv, K_src, R, t, weight, true, true, true);
  const double lhs = (g * (out - bias.view({1, Cout, 1, 1}))).sum().item<double>();
  const double via_src = (grads[0] * src).sum().item<double>();
  const double via_w = (grads[1] * weight).sum().item<double>();
  check(std::fabs(lhs) > 1e-3, "adjoint test is not trivial (<g, f(x)> = " + std::to_string(lhs) + ")");
  check(close(via_src, lhs, 1e-10), "<grad_src, x> = <g, f(x) - b>");
  check(close(via_w, lhs, 1e-10), "<grad_w, w> = <g, f(x) - b>");
  check(at::allclose(grads[2], g.sum({0, 2, 3})), "grad_b = sum of g");
  auto only_w = ibmvs::epipolar_deform_conv_backward(g, src, hyp, K_ref_inv, K_src, R, t, weight, false, true, false);
  check(!only_w[0].defined() && !only_w[2].defined() && at::allclose(only_w[1], grads[1]),
        "backward computes only what is asked for");
}

void test_update_and_entropy() {
  auto opts = at::TensorOptions().dtype(at::kFloat);
  at::Tensor h = at::full({1, 1, 1, 1}, 0.5, opts);
  at::Tensor masks = at::tensor({1.0f, 0.0f}, opts).view({1, 2, 1, 1});
  at::Tensor logits = at::tensor({0.0f, static_cast<float>(std::log(3.0))}, opts).view({1, 2, 1, 1});
  at::Tensor step = at::full({1}, -0.1, opts);
  auto wnet = ibmvs::hypothesis_update(h, masks, logits, step, "wnet", true);
  auto mean = ibmvs::hypothesis_update(h, masks, std::nullopt, step, "mean", true);
  check(close(wnet[1][0][0][0][0].item<double>(), 0.6, 1e-6) && close(wnet[1][0][1][0][0].item<double>(), 0.4, 1e-6),
        "H_s = H - step (2 B_s - 1)");
  check(close(wnet[0].item<double>(), 0.75 * 0.6 + 0.25 * 0.4, 1e-6), "W-Net fusion with weights exp(-w_s)");
  check(close(mean[0].item<double>(), 0.5, 1e-6), "mean fusion");
  auto no_s = ibmvs::hypothesis_update(h, masks, logits, step, "wnet", false);
  check(!no_s[1].defined() && close(no_s[0].item<double>(), wnet[0].item<double>(), 1e-7), "update without H_s");

  at::Tensor m = at::tensor({0.5, 0.0, 1.0, 0.25}, at::TensorOptions().dtype(at::kDouble));
  at::Tensor e = ibmvs::entropy_forward(m, 1e-6);
  const double e_clamped = -(1e-6 * std::log(1e-6) + (1 - 1e-6) * std::log1p(-1e-6));
  const double e_quarter = -(0.25 * std::log(0.25) + 0.75 * std::log(0.75));
  check(close(e[0].item<double>(), std::log(2.0), 1e-12) && close(e[1].item<double>(), e_clamped, 1e-9) &&
            close(e[2].item<double>(), e_clamped, 1e-6) && close(e[3].item<double>(), e_quarter, 1e-12),
        "entropy at 0.5, 0 (clamped), 1 (clamped), 0.25");
  at::Tensor ge = ibmvs::entropy_backward(at::ones_like(m), m, 1e-6);
  check(std::fabs(ge[0].item<double>()) < 1e-12 && ge[1].item<double>() == 0.0 && ge[2].item<double>() == 0.0 &&
            close(ge[3].item<double>(), std::log(3.0), 1e-12),
        "entropy gradient log((1 - m) / m), zero where clamped");
}

}  // namespace

int main() {
  test_analytic_forward();
  test_adjoint_backward();
  test_update_and_entropy();
  std::printf("%s (%d failure%s)\n", failures ? "FAILED" : "PASSED", failures, failures == 1 ? "" : "s");
  return failures ? 1 : 0;
}
