// Kernels with known faults (and correct twins) for the self-test of cuda_emulation.h: each
// fault must fail its launch, each twin must give the right values. Built by build.load_selftest.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/extension.h>

#include <vector>

namespace {

constexpr unsigned kFull = 0xffffffffu;

__global__ void shuffle(int* out, int exit_lane) {
  if (int(threadIdx.x) == exit_lane) return;
  out[threadIdx.x] = __shfl_xor_sync(kFull, int(threadIdx.x), 5);
}

__global__ void diverged(int* out) {
  if (threadIdx.x % 2 == 0) out[threadIdx.x] = __any_sync(kFull, 1);
  else out[threadIdx.x] = __shfl_xor_sync(kFull, 1, 1);
}

__global__ void block_reverse(float* out, int sync) {
  __shared__ float s[256];
  s[threadIdx.x] = float(threadIdx.x);
  if (sync) __syncthreads();
  out[threadIdx.x] = s[255 - threadIdx.x];
}

template <int OPTS_IN>  // 1: launched after cudaFuncSetAttribute, 0: never (the attribute sticks)
__global__ void dynamic_read(float* out) {
  extern __shared__ __align__(16) unsigned char raw[];
  out[threadIdx.x] = reinterpret_cast<float*>(raw)[threadIdx.x];
}

__global__ void vector_load(const float* p, float* out) {
  const uint4 v = __ldg(reinterpret_cast<const uint4*>(p + 4 * threadIdx.x));
  out[threadIdx.x] = __uint_as_float(v.x);
}

__global__ void count(int* total) { atomicAdd(total, 1); }

std::vector<int64_t> run_shuffle(int exit_lane) {
  std::vector<int> out(32, -1);
  shuffle<<<1, 32, 0, c10::cuda::getCurrentCUDAStream()>>>(out.data(), exit_lane);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {out.begin(), out.end()};
}

void run_diverged() {
  std::vector<int> out(32);
  diverged<<<1, 32, 0, c10::cuda::getCurrentCUDAStream()>>>(out.data());
}

std::vector<float> run_block_reverse(bool sync) {
  std::vector<float> out(256);
  block_reverse<<<1, 256, 0, c10::cuda::getCurrentCUDAStream()>>>(out.data(), int(sync));
  return out;
}

std::vector<float> run_dynamic_read(int64_t bytes, bool opt_in) {
  std::vector<float> out(32);
  if (opt_in) {
    C10_CUDA_CHECK(cudaFuncSetAttribute(dynamic_read<1>, cudaFuncAttributeMaxDynamicSharedMemorySize, int(bytes)));
    dynamic_read<1><<<1, 32, size_t(bytes), c10::cuda::getCurrentCUDAStream()>>>(out.data());
  } else {
    dynamic_read<0><<<1, 32, size_t(bytes), c10::cuda::getCurrentCUDAStream()>>>(out.data());
  }
  return out;
}

std::vector<float> run_vector_load(int64_t offset) {
  alignas(16) static float data[4 * 32 + 4];
  for (int i = 0; i < 4 * 32 + 4; ++i) data[i] = float(i);
  std::vector<float> out(32);
  vector_load<<<1, 32, 0, c10::cuda::getCurrentCUDAStream()>>>(data + offset, out.data());
  return out;
}

int run_count(int blocks, int threads) {
  int total = 0;
  count<<<blocks, threads, 0, c10::cuda::getCurrentCUDAStream()>>>(&total);
  return total;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("shuffle", &run_shuffle);
  m.def("diverged", &run_diverged);
  m.def("block_reverse", &run_block_reverse);
  m.def("dynamic_read", &run_dynamic_read);
  m.def("vector_load", &run_vector_load);
  m.def("count", &run_count);
}
