// Python bindings of the compiled ops. Built as `ibmvs._C` by setup.py or, on first use, as a
// JIT module by ibmvs/ops/_loader.py; the wrappers of ibmvs/ops/_ext.py add the argument checks
// with Python-level messages and the autograd functions.
#include <torch/extension.h>
#include <torch/version.h>

#include "epipolar_conv.h"
#include "update_entropy.h"

#ifdef IBMVS_CUDA_EMULATION  // the test build of tests/cuda_emulation: what the kernels launched
#include "cuda_emulation.h"
#endif

// setup.py defines IBMVS_SOURCE_DIGEST (x + digest of csrc/) so that ibmvs/ops/_loader.py can tell a
// stale prebuilt module from a current one; JIT builds are keyed by their cache folder instead.
#define IBMVS_STRINGIFY2(x) #x
#define IBMVS_STRINGIFY(x) IBMVS_STRINGIFY2(x)
#ifdef IBMVS_SOURCE_DIGEST
#define IBMVS_SOURCE_DIGEST_STR IBMVS_STRINGIFY(IBMVS_SOURCE_DIGEST)
#else
#define IBMVS_SOURCE_DIGEST_STR ""
#endif

namespace {
bool has_cuda() {
#ifdef IBMVS_WITH_CUDA
  return true;
#else
  return false;
#endif
}
}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "IB-MVS hot-path ops: fused epipolar deformable convolution, hypothesis update, entropy";
  m.attr("torch_version") = std::to_string(TORCH_VERSION_MAJOR) + "." + std::to_string(TORCH_VERSION_MINOR);
  m.attr("source_digest") = std::string(IBMVS_SOURCE_DIGEST_STR);
  m.def("has_cuda", &has_cuda, "Whether the CUDA kernels were compiled in");
  m.def("epipolar_deform_conv_forward", &ibmvs::epipolar_deform_conv_forward,
        "Fused epipolar deformable convolution -> [N, Cout, H, W]", py::arg("src_feat"), py::arg("inv_depth"),
        py::arg("K_ref_inv"), py::arg("K_src"), py::arg("R"), py::arg("t"), py::arg("weight"), py::arg("bias"));
  m.def("epipolar_deform_conv_backward", &ibmvs::epipolar_deform_conv_backward,
        "Gradients (src_feat, weight, bias); None where not requested", py::arg("grad_out"), py::arg("src_feat"),
        py::arg("inv_depth"), py::arg("K_ref_inv"), py::arg("K_src"), py::arg("R"), py::arg("t"), py::arg("weight"),
        py::arg("need_src"), py::arg("need_weight"), py::arg("need_bias"));
  m.def("hypothesis_update", &ibmvs::hypothesis_update, "(H_next [B,1,H,W], H_s [B,S,H,W] or None)",
        py::arg("inv_depth"), py::arg("masks"), py::arg("weights_logit"), py::arg("step"), py::arg("fusion"),
        py::arg("write_per_source"), py::arg("vectorize") = false);
  m.def("entropy_forward", &ibmvs::entropy_forward, "Binary entropy of clamped masks", py::arg("masks"),
        py::arg("eps"));
  m.def("entropy_backward", &ibmvs::entropy_backward, "grad * dE/dmasks", py::arg("grad"), py::arg("masks"),
        py::arg("eps"));
  m.def("sigmoid_entropy", &ibmvs::sigmoid_entropy, "(sigmoid(logits), entropy(sigmoid(logits)))",
        py::arg("logits"), py::arg("eps"));
#ifdef IBMVS_CUDA_EMULATION
  m.def("emulated_launches", [] {
    py::list out;
    for (const auto& r : ibmvs_emu::launches()) {
      py::dict d;
      d["grid"] = py::make_tuple(r.grid.x, r.grid.y, r.grid.z);
      d["block"] = py::make_tuple(r.block.x, r.block.y, r.block.z);
      d["shared_bytes"] = r.shared_bytes;
      d["vector_loads"] = r.vector_loads;
      d["packed_bytes"] = r.packed_bytes;
      out.append(d);
    }
    return out;
  });
  m.def("clear_emulated_launches", &ibmvs_emu::clear_launches);
#endif
}
