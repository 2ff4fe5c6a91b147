// Device dispatch and argument checks of the compiled ops (no Python here: the C++ test links it).
#include <ATen/ATen.h>
#include <c10/core/impl/LocalDispatchKeySet.h>

#include <string>

#include "epipolar_conv.h"
#include "epipolar_geometry.h"
#include "update_entropy.h"

namespace ibmvs {
namespace {

//! Whether the CUDA kernels take x. A build with IBMVS_CUDA_EMULATION (tests/cuda_emulation: the
//! CUDA sources compiled for the host) sends CPU tensors to them.
bool on_cuda_kernels(const at::Tensor& x) {
#ifdef IBMVS_CUDA_EMULATION
  return x.is_cpu();
#else
  return x.is_cuda();
#endif
}

at::ScalarType acc_dtype(at::ScalarType t) { return t == at::kDouble ? at::kDouble : at::kFloat; }

bool is_supported_float(at::ScalarType t) {
  return t == at::kFloat || t == at::kDouble || t == at::kHalf || t == at::kBFloat16;
}

void check_same_device(const at::Tensor& ref, const at::Tensor& x, const char* op, const char* name) {
  TORCH_CHECK(x.device() == ref.device(), op, ": ", name, " is on ", x.device(), " but the first input is on ",
              ref.device());
}

void check_shape(const at::Tensor& x, at::IntArrayRef shape, const char* op, const char* name) {
  TORCH_CHECK(x.sizes() == shape, op, ": ", name, " must have shape ", shape, ", got ", x.sizes());
}

struct ConvDims {
  int64_t N, C, Hs, Ws, H, W, Cout, K;
};

ConvDims check_conv_args(const at::Tensor& src, const at::Tensor& inv_depth, const at::Tensor& K_ref_inv,
                         const at::Tensor& K_src, const at::Tensor& R, const at::Tensor& t,
                         const at::Tensor& weight, const at::Tensor* bias) {
  const char* op = "epipolar_deform_conv";
  TORCH_CHECK(src.dim() == 4, op, ": src_feat must be [N, C, Hs, Ws], got ", src.sizes());
  TORCH_CHECK(is_supported_float(src.scalar_type()), op,
              ": src_feat must be float32, float64, float16 or bfloat16, got ", src.scalar_type());
  ConvDims d{};
  d.N = src.size(0);
  d.C = src.size(1);
  d.Hs = src.size(2);
  d.Ws = src.size(3);
  TORCH_CHECK(inv_depth.dim() == 4 && inv_depth.size(0) == d.N && inv_depth.size(1) == 1, op,
              ": inv_depth must be [N, 1, H, W] with N = ", d.N, ", got ", inv_depth.sizes());
  d.H = inv_depth.size(2);
  d.W = inv_depth.size(3);
  check_shape(K_ref_inv, {d.N, 3, 3}, op, "K_ref_inv");
  check_shape(K_src, {d.N, 3, 3}, op, "K_src");
  check_shape(R, {d.N, 3, 3}, op, "R");
  check_shape(t, {d.N, 3}, op, "t");
  TORCH_CHECK(weight.dim() == 3 && weight.size(1) == d.C, op, ": weight must be [Cout, C, K] with C = ", d.C,
              ", got ", weight.sizes());
  d.Cout = weight.size(0);
  d.K = weight.size(2);
  TORCH_CHECK(d.K >= 1 && d.K <= kMaxTaps, op, ": weight must have 1 to ", kMaxTaps, " taps, got ", d.K);
  TORCH_CHECK(weight.scalar_type() == src.scalar_type(), op, ": weight dtype ", weight.scalar_type(),
              " differs from src_feat dtype ", src.scalar_type());
  for (const auto& [x, name] : {std::pair<const at::Tensor&, const char*>{inv_depth, "inv_depth"},
                                {K_ref_inv, "K_ref_inv"}, {K_src, "K_src"}, {R, "R"}, {t, "t"}, {weight, "weight"}}) {
    check_same_device(src, x, op, name);
    TORCH_CHECK(at::isFloatingType(x.scalar_type()), op, ": ", name, " must be floating point, got ",
                x.scalar_type());
  }
  if (bias != nullptr) {
    check_shape(*bias, {d.Cout}, op, "bias");
    check_same_device(src, *bias, op, "bias");
    TORCH_CHECK(bias->scalar_type() == src.scalar_type(), op, ": bias dtype ", bias->scalar_type(),
                " differs from src_feat dtype ", src.scalar_type());
  }
  TORCH_CHECK(d.Hs * d.Ws < (int64_t(1) << 31) && d.H * d.W < (int64_t(1) << 31), op,
              ": image planes must have fewer than 2^31 pixels");
  return d;
}

}  // namespace

at::Tensor epipolar_cameras(const at::Tensor& K_ref_inv, const at::Tensor& K_src, const at::Tensor& R,
                            const at::Tensor& t, at::ScalarType dtype) {
  const int64_t N = K_src.size(0);
  // exact dtype whatever autocast region the op is called from (autocast would turn the matmuls
  // into bfloat16 / float16 ones)
  const c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::autocast_dispatch_keyset);
  // the same product order as the reference: (K_src R) K_ref^-1, and K_src t
  const at::Tensor Ks = K_src.to(dtype);
  const at::Tensor M = at::matmul(at::matmul(Ks, R.to(dtype)), K_ref_inv.to(dtype));
  const at::Tensor b = at::matmul(Ks, t.to(dtype).unsqueeze(-1)).squeeze(-1);
  return at::cat({M.reshape({N, 9}), b.reshape({N, 3})}, 1).contiguous();
}

at::Tensor epipolar_deform_conv_forward(const at::Tensor& src_feat, const at::Tensor& inv_depth,
                                        const at::Tensor& K_ref_inv, const at::Tensor& K_src,
                                        const at::Tensor& R, const at::Tensor& t, const at::Tensor& weight,
                                        const std::optional<at::Tensor>& bias) {
  const bool has_bias = bias.has_value() && bias->defined();
  const ConvDims d = check_conv_args(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, has_bias ? &*bias : nullptr);
  // the CPU and the CUDA kernels read channels-last features as they are (and write a
  // channels-last output); every other layout is made contiguous (NCHW) first
  const bool nhwc = (on_cuda_kernels(src_feat) || src_feat.is_cpu()) && !src_feat.is_contiguous() &&
                    src_feat.is_contiguous(at::MemoryFormat::ChannelsLast);
  at::Tensor out = at::empty({d.N, d.Cout, d.H, d.W},
                             src_feat.options().memory_format(nhwc ? at::MemoryFormat::ChannelsLast
                                                                   : at::MemoryFormat::Contiguous));
  if (d.N == 0 || d.H * d.W == 0 || d.Cout == 0) return out;
  if (d.Hs * d.Ws == 0 || d.C == 0) {  // nothing to sample: only the bias
    out.zero_();
    if (has_bias) out.add_(bias->view({1, d.Cout, 1, 1}));
    return out;
  }
  const at::ScalarType acc = acc_dtype(src_feat.scalar_type());
  const at::Tensor hyp = inv_depth.to(acc).reshape({d.N, d.H * d.W}).contiguous();
  const at::Tensor cams = epipolar_cameras(K_ref_inv, K_src, R, t, acc);
  const at::Tensor src = nhwc ? src_feat : src_feat.contiguous();
  const at::Tensor w = weight.contiguous();
  const at::Tensor b = has_bias ? bias->contiguous() : at::Tensor();
  if (on_cuda_kernels(src)) {
#ifdef IBMVS_WITH_CUDA
    epipolar_conv_forward_cuda(src, hyp, cams, w, b, out, nhwc);
#else
    TORCH_CHECK(false, "epipolar_deform_conv: the ibmvs extension was built without CUDA support");
#endif
  } else {
    TORCH_CHECK(src.is_cpu(), "epipolar_deform_conv: unsupported device ", src.device());
    epipolar_conv_forward_cpu(src, hyp, cams, w, b, out);
  }
  return out;
}

std::vector<at::Tensor> epipolar_deform_conv_backward(const at::Tensor& grad_out, const at::Tensor& src_feat,
                                                      const at::Tensor& inv_depth, const at::Tensor& K_ref_inv,
                                                      const at::Tensor& K_src, const at::Tensor& R,
                                                      const at::Tensor& t, const at::Tensor& weight,
                                                      bool need_src, bool need_weight, bool need_bias) {
  const ConvDims d = check_conv_args(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, nullptr);
  check_shape(grad_out, {d.N, d.Cout, d.H, d.W}, "epipolar_deform_conv backward", "grad_out");
  check_same_device(src_feat, grad_out, "epipolar_deform_conv backward", "grad_out");
  const at::ScalarType acc = acc_dtype(src_feat.scalar_type());
  const auto acc_opts = src_feat.options().dtype(acc);
  at::Tensor grad_src = need_src ? at::zeros({d.N, d.C, d.Hs, d.Ws}, acc_opts) : at::Tensor();
  at::Tensor grad_weight = need_weight ? at::zeros({d.Cout, d.C, d.K}, acc_opts) : at::Tensor();
  at::Tensor grad_bias;
  if (need_bias) grad_bias = grad_out.to(acc).sum({0, 2, 3}).to(weight.scalar_type());
  const bool work = (need_src || need_weight) && d.N > 0 && d.H * d.W > 0 && d.Cout > 0 && d.C > 0 && d.Hs * d.Ws > 0;
  if (work) {
    const at::Tensor g = grad_out.to(src_feat.scalar_type()).contiguous();
    const at::Tensor hyp = inv_depth.to(acc).reshape({d.N, d.H * d.W}).contiguous();
    const at::Tensor cams = epipolar_cameras(K_ref_inv, K_src, R, t, acc);
    // the CPU kernel takes any layout (it makes its own channels-last copy)
    const at::Tensor src = on_cuda_kernels(src_feat) ? src_feat.contiguous() : src_feat;
    const at::Tensor w = weight.contiguous();
    if (on_cuda_kernels(src)) {
#ifdef IBMVS_WITH_CUDA
      epipolar_conv_backward_cuda(g, src, hyp, cams, w, grad_src, grad_weight);
#else
      TORCH_CHECK(false, "epipolar_deform_conv: the ibmvs extension was built without CUDA support");
#endif
    } else {
      TORCH_CHECK(src.is_cpu(), "epipolar_deform_conv: unsupported device ", src.device());
      epipolar_conv_backward_cpu(g, src, hyp, cams, w, grad_src, grad_weight);
    }
  }
  if (need_src) grad_src = grad_src.to(src_feat.scalar_type());
  if (need_weight) grad_weight = grad_weight.to(weight.scalar_type());
  return {grad_src, grad_weight, grad_bias};
}

// ------------------------------------------------------------------------------------------------

std::vector<at::Tensor> hypothesis_update(const at::Tensor& inv_depth, const at::Tensor& masks,
                                          const std::optional<at::Tensor>& weights_logit, const at::Tensor& step,
                                          const std::string& fusion, bool write_per_source, bool vectorize) {
  const char* op = "hypothesis_update";
  TORCH_CHECK(fusion == "wnet" || fusion == "mean", op, ": unknown fusion mode '", fusion,
              "' (expected 'wnet' or 'mean')");
  const bool mean = fusion == "mean";
  TORCH_CHECK(inv_depth.dim() == 4 && inv_depth.size(1) == 1, op, ": inv_depth must be [B, 1, H, W], got ",
              inv_depth.sizes());
  const int64_t B = inv_depth.size(0), H = inv_depth.size(2), W = inv_depth.size(3);
  TORCH_CHECK(masks.dim() == 4 && masks.size(0) == B && masks.size(2) == H && masks.size(3) == W &&
                  masks.size(1) >= 1,
              op, ": masks must be [B, S, H, W] with S >= 1 matching inv_depth ", inv_depth.sizes(), ", got ",
              masks.sizes());
  const int64_t S = masks.size(1);
  TORCH_CHECK(is_supported_float(masks.scalar_type()), op, ": masks must be a float tensor, got ",
              masks.scalar_type());
  TORCH_CHECK(at::isFloatingType(inv_depth.scalar_type()), op, ": inv_depth must be floating point");
  check_same_device(inv_depth, masks, op, "masks");
  at::Tensor logits;
  if (!mean) {
    TORCH_CHECK(weights_logit.has_value() && weights_logit->defined(), op,
                ": weights_logit is required for fusion 'wnet'");
    logits = *weights_logit;
    check_shape(logits, masks.sizes(), op, "weights_logit");
    check_same_device(inv_depth, logits, op, "weights_logit");
    TORCH_CHECK(is_supported_float(logits.scalar_type()), op, ": weights_logit must be a float tensor, got ",
                logits.scalar_type());
  }
  const at::ScalarType dtype = acc_dtype(inv_depth.scalar_type());
  at::Tensor m = masks;
  if (!mean && logits.scalar_type() != masks.scalar_type()) {
    m = masks.to(dtype);
    logits = logits.to(dtype);
  }
  m = m.contiguous();
  if (!mean) logits = logits.contiguous();
  TORCH_CHECK(step.numel() == B || step.numel() == 1, op, ": step must have B = ", B, " entries, got ",
              step.sizes());
  at::Tensor st = step.to(inv_depth.device(), dtype).reshape({-1});
  if (st.numel() != B) st = st.expand({B});
  st = st.contiguous();
  const auto opts = inv_depth.options().dtype(dtype);
  const at::Tensor h = inv_depth.to(dtype).contiguous();
  at::Tensor fused = at::empty({B, 1, H, W}, opts);
  at::Tensor per_source = write_per_source ? at::empty({B, S, H, W}, opts) : at::Tensor();
  if (B * H * W > 0) {
    if (on_cuda_kernels(h)) {
#ifdef IBMVS_WITH_CUDA
      hypothesis_update_cuda(h, m, logits, st, fused, per_source, vectorize);
#else
      TORCH_CHECK(false, op, ": the ibmvs extension was built without CUDA support");
#endif
    } else {
      hypothesis_update_cpu(h, m, logits, st, fused, per_source);
    }
  }
  return {fused, per_source};
}

namespace {
void check_masks(const at::Tensor& masks, const char* op) {
  TORCH_CHECK(is_supported_float(masks.scalar_type()), op,
              ": masks must be float32, float64, float16 or bfloat16, got ", masks.scalar_type());
}
}  // namespace

at::Tensor entropy_forward(const at::Tensor& masks, double eps) {
  check_masks(masks, "entropy");
  const at::Tensor m = masks.contiguous();
  at::Tensor out = at::empty_like(m);
  if (m.numel() == 0) return out;
  if (on_cuda_kernels(m)) {
#ifdef IBMVS_WITH_CUDA
    entropy_forward_cuda(m, eps, out);
#else
    TORCH_CHECK(false, "entropy: the ibmvs extension was built without CUDA support");
#endif
  } else {
    entropy_forward_cpu(m, eps, out);
  }
  return out;
}

at::Tensor entropy_backward(const at::Tensor& grad, const at::Tensor& masks, double eps) {
  check_masks(masks, "entropy backward");
  check_shape(grad, masks.sizes(), "entropy backward", "grad");
  check_same_device(masks, grad, "entropy backward", "grad");
  const at::Tensor m = masks.contiguous();
  const at::Tensor g = grad.to(masks.scalar_type()).contiguous();
  at::Tensor out = at::empty_like(m);
  if (m.numel() == 0) return out;
  if (on_cuda_kernels(m)) {
#ifdef IBMVS_WITH_CUDA
    entropy_backward_cuda(g, m, eps, out);
#else
    TORCH_CHECK(false, "entropy: the ibmvs extension was built without CUDA support");
#endif
  } else {
    entropy_backward_cpu(g, m, eps, out);
  }
  return out;
}

std::vector<at::Tensor> sigmoid_entropy(const at::Tensor& logits, double eps) {
  check_masks(logits, "sigmoid_entropy");
  const at::Tensor z = logits.contiguous();
  at::Tensor masks = at::empty_like(z);
  at::Tensor ent = at::empty_like(z);
  if (z.numel() == 0) return {masks, ent};
  if (on_cuda_kernels(z)) {
#ifdef IBMVS_WITH_CUDA
    sigmoid_entropy_cuda(z, eps, masks, ent);
#else
    TORCH_CHECK(false, "sigmoid_entropy: the ibmvs extension was built without CUDA support");
#endif
  } else {
    sigmoid_entropy_cpu(z, eps, masks, ent);
  }
  return {masks, ent};
}

}  // namespace ibmvs
