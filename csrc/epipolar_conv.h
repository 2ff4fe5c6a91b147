// The fused epipolar deformable convolution of IB-MVS (paper Sec. 3.3): declarations.
//
// Semantics are those of ibmvs.ops._torch_impl.epipolar_deform_conv: for every reference pixel
// (row i, col j) with inverse-depth hypothesis H, the 25 taps sample the source features
// bilinearly (zero padding, corner pixel convention) at p + (k - 12) u, k = 0 ... K-1, where p is
// the projection of the hypothesised point into the source view and u the unit epipolar direction
// there (see epipolar_geometry.h); every tap reads zero where the point lies behind the source
// camera. The samples are contracted with the weights in one pass: no [N, C*K, H, W] column
// buffer is ever written to memory.
//
// Arguments (N = pairs, C = input channels, Cout = output channels, K = taps <= 25):
//   src_feat  [N, C, Hs, Ws]  source features; float32 / float64 (CPU, CUDA), float16 /
//                             bfloat16 (CUDA; CPU computes them in float32).
//   inv_depth [N, 1, H, W]    reference inverse-depth hypothesis (gets no gradient).
//   K_ref_inv [N, 3, 3]       inverse reference intrinsics at the H x W grid.
//   K_src     [N, 3, 3]       source intrinsics at the Hs x Ws grid.
//   R, t      [N, 3, 3], [N, 3]  source-from-reference pose, X_src = R X_ref + t.
//   weight    [Cout, C, K]    tap k is offset k - 12 along the line; same dtype as src_feat.
//   bias      [Cout] or None  same dtype as src_feat.
// The cameras and the hypothesis are converted to the geometry dtype (float64 for float64
// features, float32 otherwise) on the features' device, one matrix set per batch element; every
// tensor must live on the features' device. Accumulation is in float32 (float64 for float64).
// Output: [N, Cout, H, W] in the dtype of src_feat.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <vector>

namespace ibmvs {

// ---------------------------------------------------------------------------------------------
// Device-dispatching entry points (ops.cpp). They check their arguments (TORCH_CHECK) and make
// the tensors contiguous.

//! Packed per-pair cameras [N, 12]: M = K_src R K_ref_inv (row-major) then b = K_src t, in
//! `dtype`, on the device of K_src.
at::Tensor epipolar_cameras(const at::Tensor& K_ref_inv, const at::Tensor& K_src, const at::Tensor& R,
                            const at::Tensor& t, at::ScalarType dtype);

//! Forward pass; see the file comment. Returns [N, Cout, H, W].
at::Tensor epipolar_deform_conv_forward(const at::Tensor& src_feat, const at::Tensor& inv_depth,
                                        const at::Tensor& K_ref_inv, const at::Tensor& K_src,
                                        const at::Tensor& R, const at::Tensor& t, const at::Tensor& weight,
                                        const std::optional<at::Tensor>& bias);

//! Backward pass for the cotangent grad_out [N, Cout, H, W]. Returns
//! {grad_src_feat [N, C, Hs, Ws], grad_weight [Cout, C, K], grad_bias [Cout]} in the dtypes of
//! src_feat / weight; an entry whose need_* flag is false is an undefined tensor (None in Python).
std::vector<at::Tensor> epipolar_deform_conv_backward(const at::Tensor& grad_out, const at::Tensor& src_feat,
                                                      const at::Tensor& inv_depth, const at::Tensor& K_ref_inv,
                                                      const at::Tensor& K_src, const at::Tensor& R,
                                                      const at::Tensor& t, const at::Tensor& weight,
                                                      bool need_src, bool need_weight, bool need_bias);

// ---------------------------------------------------------------------------------------------
// Per-device kernels. Preconditions (established by the entry points): every tensor contiguous
// and on one device; hyp [N, H, W] and cams [N, 12] in the accumulation dtype acc_t (float64 for
// float64 features, float32 otherwise); weight [Cout, C, K] and bias [Cout] (or undefined) in the
// dtype of src.

//! out [N, Cout, H, W] (dtype of src, preallocated; NCHW- or channels-last-contiguous, src in any
//! layout) = the convolution.
void epipolar_conv_forward_cpu(const at::Tensor& src, const at::Tensor& hyp, const at::Tensor& cams,
                               const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out);

//! Accumulates into grad_src [N, C, Hs, Ws] and grad_weight [Cout, C, K] (both acc_t, zeroed by
//! the caller; either may be undefined to skip it).
void epipolar_conv_backward_cpu(const at::Tensor& grad_out, const at::Tensor& src, const at::Tensor& hyp,
                                const at::Tensor& cams, const at::Tensor& weight, at::Tensor& grad_src,
                                at::Tensor& grad_weight);

#ifdef IBMVS_WITH_CUDA
//! nhwc: src and out are channels-last contiguous ([N, H, W, C] in memory), else contiguous.
void epipolar_conv_forward_cuda(const at::Tensor& src, const at::Tensor& hyp, const at::Tensor& cams,
                                const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out, bool nhwc);
void epipolar_conv_backward_cuda(const at::Tensor& grad_out, const at::Tensor& src, const at::Tensor& hyp,
                                 const at::Tensor& cams, const at::Tensor& weight, at::Tensor& grad_src,
                                 at::Tensor& grad_weight);
#endif

}  // namespace ibmvs
