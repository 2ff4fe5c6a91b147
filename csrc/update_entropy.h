// Hypothesis update + fusion (paper Eq. 2 and 3) and the binary entropy of the masks (Sec. 3.4).
//
// hypothesis_update (semantics of ibmvs.ops._torch_impl.hypothesis_update), one pass per pixel:
//   H_s  = H - step (2 B_s - 1)                                    for s = 0 ... S-1
//   H'   = sum_s softmax_s(-w_s) H_s     (fusion "wnet"; an online softmax, no second pass)
//   H'   = mean_s H_s                    (fusion "mean"; weights_logit ignored)
// Arguments:
//   inv_depth      [B, 1, H, W]  current hypothesis H^t (any float dtype).
//   masks          [B, S, H, W]  decisions B_s (float32 / float64 / float16 / bfloat16).
//   weights_logit  [B, S, H, W]  W-Net outputs w_s, or None for "mean".
//   step           [B]           R / 2^(t+1) per view.
//   fusion         "wnet" or "mean".
//   write_per_source  whether to also write H_s (else the second result is undefined / None).
//   vectorize      CUDA, float32 results from 32/16-bit masks: 4 pixels per thread with 8/16-byte
//                  loads and stores where H*W % 4 == 0 and the tensors are aligned (same results;
//                  ignored on the CPU and for float64).
// Returns {H' [B, 1, H, W], H_s [B, S, H, W]} in float32 (float64 when inv_depth is float64).
//
// entropy: E = -(b log b + (1 - b) log(1 - b)) with b = clamp(m, eps, 1 - eps), elementwise, in
// the dtype of the masks (computed in float32, float64 for float64). entropy_backward gives
// grad * dE/dm with torch.clamp's gradient convention (zero where the clamp is active).
// sigmoid_entropy: the fused neighbour {B = sigmoid(logits), E = entropy(B)} in one pass.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <string>
#include <vector>

namespace ibmvs {

// Device-dispatching entry points (ops.cpp).
std::vector<at::Tensor> hypothesis_update(const at::Tensor& inv_depth, const at::Tensor& masks,
                                          const std::optional<at::Tensor>& weights_logit, const at::Tensor& step,
                                          const std::string& fusion, bool write_per_source, bool vectorize = false);
at::Tensor entropy_forward(const at::Tensor& masks, double eps);
at::Tensor entropy_backward(const at::Tensor& grad, const at::Tensor& masks, double eps);
std::vector<at::Tensor> sigmoid_entropy(const at::Tensor& logits, double eps);

// Per-device kernels. Preconditions: contiguous; h [B, HW] and step [B] in the result dtype;
// masks and logits (undefined for "mean") of one dtype; out_fused [B, HW], out_per_source
// [B, S, HW] (or undefined) preallocated in the result dtype.
void hypothesis_update_cpu(const at::Tensor& h, const at::Tensor& masks, const at::Tensor& logits,
                           const at::Tensor& step, at::Tensor& out_fused, at::Tensor& out_per_source);
void entropy_forward_cpu(const at::Tensor& masks, double eps, at::Tensor& out);
void entropy_backward_cpu(const at::Tensor& grad, const at::Tensor& masks, double eps, at::Tensor& out);
void sigmoid_entropy_cpu(const at::Tensor& logits, double eps, at::Tensor& masks, at::Tensor& ent);

#ifdef IBMVS_WITH_CUDA
void hypothesis_update_cuda(const at::Tensor& h, const at::Tensor& masks, const at::Tensor& logits,
                            const at::Tensor& step, at::Tensor& out_fused, at::Tensor& out_per_source,
                            bool vectorize);
void entropy_forward_cuda(const at::Tensor& masks, double eps, at::Tensor& out);
void entropy_backward_cuda(const at::Tensor& grad, const at::Tensor& masks, double eps, at::Tensor& out);
void sigmoid_entropy_cuda(const at::Tensor& logits, double eps, at::Tensor& masks, at::Tensor& ent);
#endif

}  // namespace ibmvs
