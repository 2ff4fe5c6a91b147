// A small CUDA execution model on host threads, so that the CUDA sources of csrc/ run (slowly,
// exactly as written) on a machine without a GPU and can be tested against the PyTorch reference.
//
// tests/cuda_emulation/build.py compiles csrc/*.cu as C++ with this header in front and three
// mechanical rewrites (c10/cuda includes dropped, `k<<<grid, block, smem, stream>>>(args)` ->
// `::ibmvs_emu::launch(grid, block, smem, stream, k)(args)`, `__shared__` arrays -> per-block
// buffers); nothing else of the kernels changes.
//
// Execution: the blocks of a launch run one after another; the threads of a block run at once,
// one std::thread each (from a pool kept for the process), so that __syncthreads and the warp
// operations (__shfl_xor_sync, __any_sync: a barrier per warp of 32 lanes) behave as on the
// device. Exited threads leave the barriers, as on the device. What it checks besides the results
// (an error fails the launch with a one-line message):
// - shared memory starts filled with 0xff bytes (NaN for floats): a read before a write shows;
// - dynamic shared memory above 48 KiB needs cudaFuncSetAttribute first, and at most the
//   device's opt-in limit (an H100's 227 KiB), as the runtime demands;
// - a warp operation with the full mask whose lanes are not all at the same operation (a lane
//   exited or took another branch) is an error, not a silent read of a stale value;
// - 16-byte __ldg loads and IBMVS_EMU_CHECK_ALIGNED accesses must be aligned (both are counted
//   in the launch record: the tests tell a kernel's vector width by them);
// - a launch that does not finish in 120 s (a barrier deadlock) aborts the process.
// Not modelled: timing, memory coalescing, races between plain stores (a data race here is one on
// the device too, but it is not detected), the L1/texture path of __ldg.
#pragma once

#include <c10/core/Device.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <atomic>
#include <barrier>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

using std::exp;  // device code calls exp / log unqualified: the float overloads, as nvcc's
using std::log;
using std::log1p;

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(...)

struct uint3 {
  unsigned x, y, z;
};
struct dim3 {
  unsigned x, y, z;
  constexpr dim3(unsigned x_ = 1, unsigned y_ = 1, unsigned z_ = 1) : x(x_), y(y_), z(z_) {}
};
struct alignas(16) uint4 {
  unsigned x, y, z, w;
};

inline thread_local uint3 threadIdx{0, 0, 0};
inline thread_local uint3 blockIdx{0, 0, 0};
inline thread_local dim3 blockDim;
inline thread_local dim3 gridDim;

// ------------------------------------------------------------------------------ runtime API
using cudaStream_t = void*;
enum cudaError_t { cudaSuccess = 0, cudaErrorInvalidValue = 1 };
enum cudaDeviceAttr { cudaDevAttrMultiProcessorCount, cudaDevAttrMaxSharedMemoryPerBlockOptin };
enum cudaFuncAttribute { cudaFuncAttributeMaxDynamicSharedMemorySize };

namespace ibmvs_emu {

// the emulated device: an H100 SXM
constexpr int kMultiProcessors = 132;
constexpr size_t kSharedOptin = 232448;      // bytes per block with the opt-in
constexpr size_t kSharedDefault = 48 * 1024;  // without it
constexpr int kWarp = 32;
constexpr auto kDeadline = std::chrono::seconds(120);

//! One launch as the tests see it afterwards.
struct LaunchRecord {
  dim3 grid, block;
  size_t shared_bytes;
  int64_t vector_loads;  // 16-byte __ldg loads over all threads
  size_t packed_bytes;   // widest IBMVS_EMU_CHECK_ALIGNED access (0: none)
};

struct Registry {
  std::mutex lock;
  std::vector<LaunchRecord> launches;
  std::map<const void*, size_t> shared_optin;  // kernel -> cudaFuncAttributeMaxDynamicSharedMemorySize
};

inline Registry& registry() {
  static Registry r;
  return r;
}

inline std::vector<LaunchRecord> launches() {
  std::lock_guard<std::mutex> g(registry().lock);
  return registry().launches;
}

inline void clear_launches() {
  std::lock_guard<std::mutex> g(registry().lock);
  registry().launches.clear();
}

//! The lanes of one warp: a barrier and one exchange slot per lane, tagged with the number of
//! warp operations the lane has done so far and the kind of the current one.
struct Warp {
  explicit Warp(int lanes) : sync(lanes), lanes(lanes) {}
  std::barrier<> sync;
  int lanes;
  struct Slot {
    int64_t op = 0;
    const char* kind = nullptr;
    alignas(8) unsigned char value[8] = {};
  } slot[kWarp];
};

struct Block {
  explicit Block(int threads, size_t dynamic_bytes) : sync(threads), dynamic(dynamic_bytes + 16, 0xff) {
    for (int first = 0; first < threads; first += kWarp) warps.push_back(std::make_unique<Warp>(std::min(kWarp, threads - first)));
  }
  std::barrier<> sync;
  std::vector<std::unique_ptr<Warp>> warps;
  std::vector<unsigned char> dynamic;
  std::mutex lock;
  std::map<int, std::vector<unsigned char>> statics;  // __shared__ arrays by declaration
  std::atomic<int64_t> vector_loads{0};
  std::atomic<size_t> packed_bytes{0};
  std::mutex error_lock;
  std::string error;

  void fail(const std::string& what) {
    std::lock_guard<std::mutex> g(error_lock);
    if (error.empty()) error = what;
  }
};

struct ThreadState {
  Block* block = nullptr;
  Warp* warp = nullptr;
  int lane = 0;
  int64_t warp_ops = 0;
  int64_t vector_loads = 0;
  size_t packed_bytes = 0;
};

inline thread_local ThreadState t_state;

inline void fail(const std::string& what) {
  if (t_state.block != nullptr) t_state.block->fail(what);
}

//! `extern __shared__` memory of the running block (16-byte aligned).
inline unsigned char* dynamic_shared() {
  auto& d = t_state.block->dynamic;
  const auto p = reinterpret_cast<uintptr_t>(d.data());
  return d.data() + ((16 - p % 16) % 16);
}

//! A `__shared__ T name[count]` of the running block: one buffer per declaration and block.
template <typename T>
T* block_shared(int declaration, size_t count) {
  Block& b = *t_state.block;
  std::lock_guard<std::mutex> g(b.lock);
  auto it = b.statics.find(declaration);
  if (it == b.statics.end()) it = b.statics.emplace(declaration, std::vector<unsigned char>(count * sizeof(T) + 16, 0xff)).first;
  const auto p = reinterpret_cast<uintptr_t>(it->second.data());
  return reinterpret_cast<T*>(it->second.data() + ((16 - p % 16) % 16));
}

inline void check_aligned(const void* p, size_t bytes, const char* what) {
  if (reinterpret_cast<uintptr_t>(p) % bytes != 0) {
    fail(std::string(what) + ": address not aligned to " + std::to_string(bytes) + " bytes");
  }
}

//! A load or store of `bytes` at once (IBMVS_EMU_CHECK_ALIGNED): must be aligned to its size.
inline void packed_access(const void* p, size_t bytes) {
  t_state.packed_bytes = std::max(t_state.packed_bytes, bytes);
  check_aligned(p, bytes, "packed access");
}

//! Stores `value` in this lane's slot, waits for the warp, returns the lane's view of the slots
//! (valid until the closing barrier of warp_exchange_end).
template <typename T>
Warp::Slot* warp_exchange_begin(unsigned mask, const T& value, const char* op) {
  static_assert(sizeof(T) <= 8, "warp exchange of at most 8 bytes");
  ThreadState& s = t_state;
  if (mask != 0xffffffffu || s.warp->lanes != kWarp) fail(std::string(op) + ": only full warps with the full mask are modelled");
  ++s.warp_ops;
  Warp::Slot& mine = s.warp->slot[s.lane];
  mine.op = s.warp_ops;
  mine.kind = op;
  std::memcpy(mine.value, &value, sizeof(T));
  s.warp->sync.arrive_and_wait();
  return s.warp->slot;
}

inline void warp_exchange_end() { t_state.warp->sync.arrive_and_wait(); }

inline bool same_op(const Warp::Slot& other, const char* op) {
  if (other.op == t_state.warp_ops && other.kind != nullptr && std::strcmp(other.kind, op) == 0) return true;
  fail(std::string(op) + ": lanes of a warp met at different warp operations (a lane exited or diverged)");
  return false;
}

//! The host threads that play the CUDA threads of a block: started when first needed and kept for
//! the life of the process, since starting and joining one thread per CUDA thread and block was
//! most of the emulation's run time (more so under AddressSanitizer).
class ThreadPool {
 public:
  //! Runs job(t) for t in [0, n) on n threads at once and returns when every call has returned;
  //! a call that has not returned after kDeadline (a barrier deadlock) aborts the process.
  void run(int n, const std::function<void(int)>& job) {
    std::lock_guard<std::mutex> one_at_a_time(launch_lock_);
    std::unique_lock<std::mutex> g(lock_);
    while (workers_ < n) {
      std::thread([this, t = workers_] { loop(t); }).detach();
      ++workers_;
    }
    job_ = &job;
    active_ = n;
    done_ = 0;
    ++generation_;
    start_cv_.notify_all();
    if (!done_cv_.wait_for(g, kDeadline, [&] { return done_ == active_; })) {
      std::fprintf(stderr, "cuda_emulation: a block did not finish in %lld s (barrier deadlock?)\n",
                   static_cast<long long>(kDeadline.count()));
      std::abort();
    }
    job_ = nullptr;
  }

 private:
  void loop(int t) {
    for (int64_t seen = 0;;) {
      std::unique_lock<std::mutex> g(lock_);
      start_cv_.wait(g, [&] { return generation_ != seen && t < active_; });
      seen = generation_;
      const std::function<void(int)>& job = *job_;
      g.unlock();
      job(t);
      g.lock();
      if (++done_ == active_) done_cv_.notify_one();
    }
  }

  std::mutex launch_lock_, lock_;  // lock_ guards the fields below
  std::condition_variable start_cv_, done_cv_;
  const std::function<void(int)>* job_ = nullptr;
  int workers_ = 0, active_ = 0, done_ = 0;
  int64_t generation_ = 0;
};

inline ThreadPool& thread_pool() {
  static ThreadPool* pool = new ThreadPool;  // never destroyed: its threads wait until the process ends
  return *pool;
}

//! Runs `body` as the threads of `block` in every block of `grid`.
template <typename Body>
void run_grid(dim3 grid, dim3 block, size_t dynamic_bytes, const Body& body) {
  const int threads = int(block.x * block.y * block.z);
  int64_t vector_loads = 0;
  size_t packed_bytes = 0;
  for (unsigned bz = 0; bz < grid.z; ++bz) {
    for (unsigned by = 0; by < grid.y; ++by) {
      for (unsigned bx = 0; bx < grid.x; ++bx) {
        Block b(threads, dynamic_bytes);
        thread_pool().run(threads, [&](int t) {
          threadIdx = uint3{unsigned(t) % block.x, (unsigned(t) / block.x) % block.y, unsigned(t) / (block.x * block.y)};
          blockIdx = uint3{bx, by, bz};
          blockDim = block;
          gridDim = grid;
          t_state = ThreadState{&b, b.warps[t / kWarp].get(), t % kWarp, 0, 0};
          try {
            body();
          } catch (const std::exception& e) {
            b.fail(std::string("exception in a kernel thread: ") + e.what());
          }
          b.vector_loads += t_state.vector_loads;
          for (size_t seen = b.packed_bytes; seen < t_state.packed_bytes && !b.packed_bytes.compare_exchange_weak(seen, t_state.packed_bytes);) {
          }
          t_state.warp->sync.arrive_and_drop();  // an exited thread no longer holds back barriers
          b.sync.arrive_and_drop();
          t_state = ThreadState{};
        });
        TORCH_CHECK(b.error.empty(), "emulated CUDA launch (block ", bx, ",", by, ",", bz, "): ", b.error);
        vector_loads += b.vector_loads;
        packed_bytes = std::max<size_t>(packed_bytes, b.packed_bytes);
      }
    }
  }
  std::lock_guard<std::mutex> g(registry().lock);
  registry().launches.push_back(LaunchRecord{grid, block, dynamic_bytes, vector_loads, packed_bytes});
}

template <typename... P>
struct Launch {
  dim3 grid, block;
  size_t shared_bytes;
  void (*kernel)(P...);

  template <typename... A>
  void operator()(A&&... args) const {
    static_assert(sizeof...(A) == sizeof...(P), "kernel launched with the wrong number of arguments");
    size_t limit = kSharedDefault;
    {
      std::lock_guard<std::mutex> g(registry().lock);
      auto it = registry().shared_optin.find(reinterpret_cast<const void*>(kernel));
      if (it != registry().shared_optin.end()) limit = std::max(limit, it->second);
    }
    TORCH_CHECK(shared_bytes <= limit, "emulated CUDA launch: ", shared_bytes,
                " bytes of dynamic shared memory exceed the kernel's limit of ", limit,
                " (cudaFuncSetAttribute missing?)");
    TORCH_CHECK(block.x * block.y * block.z >= 1 && block.x * block.y * block.z <= 1024, "emulated CUDA launch: bad block");
    TORCH_CHECK(grid.x >= 1 && grid.y >= 1 && grid.z >= 1 && grid.y <= 65535 && grid.z <= 65535,
                "emulated CUDA launch: bad grid (", grid.x, ", ", grid.y, ", ", grid.z, ")");
    void (*k)(P...) = kernel;
    run_grid(grid, block, shared_bytes, [&] { k(static_cast<P>(args)...); });
  }
};

template <typename... P>
Launch<P...> launch(dim3 grid, dim3 block, size_t shared_bytes, cudaStream_t, void (*kernel)(P...)) {
  return Launch<P...>{grid, block, shared_bytes, kernel};
}

}  // namespace ibmvs_emu

inline cudaError_t cudaDeviceGetAttribute(int* value, cudaDeviceAttr attr, int /*device*/) {
  switch (attr) {
    case cudaDevAttrMultiProcessorCount: *value = ibmvs_emu::kMultiProcessors; return cudaSuccess;
    case cudaDevAttrMaxSharedMemoryPerBlockOptin: *value = int(ibmvs_emu::kSharedOptin); return cudaSuccess;
  }
  return cudaErrorInvalidValue;
}

template <typename... P>
cudaError_t cudaFuncSetAttribute(void (*kernel)(P...), cudaFuncAttribute attr, int value) {
  if (attr != cudaFuncAttributeMaxDynamicSharedMemorySize || value < 0 || size_t(value) > ibmvs_emu::kSharedOptin) {
    return cudaErrorInvalidValue;
  }
  std::lock_guard<std::mutex> g(ibmvs_emu::registry().lock);
  ibmvs_emu::registry().shared_optin[reinterpret_cast<const void*>(kernel)] = size_t(value);
  return cudaSuccess;
}

#define C10_CUDA_CHECK(expr)                                                                \
  do {                                                                                      \
    const cudaError_t ibmvs_emu_err = (expr);                                               \
    TORCH_CHECK(ibmvs_emu_err == cudaSuccess, "emulated CUDA call failed: ", #expr);        \
  } while (0)
#define C10_CUDA_KERNEL_LAUNCH_CHECK() \
  do {                                 \
  } while (0)

namespace c10::cuda {
struct CUDAGuard {
  explicit CUDAGuard(c10::Device) {}
};
struct CUDAStream {
  operator cudaStream_t() const { return nullptr; }
};
inline CUDAStream getCurrentCUDAStream(c10::DeviceIndex = -1) { return {}; }
}  // namespace c10::cuda

// ------------------------------------------------------------------------------ device functions
inline void __syncthreads() { ibmvs_emu::t_state.block->sync.arrive_and_wait(); }

template <typename T>
T __shfl_xor_sync(unsigned mask, T value, int lane_mask, int width = ibmvs_emu::kWarp) {
  using namespace ibmvs_emu;
  if (width != kWarp) fail("__shfl_xor_sync: only width 32 is modelled");
  Warp::Slot* slots = warp_exchange_begin(mask, value, "__shfl_xor_sync");
  const Warp::Slot& other = slots[(t_state.lane ^ lane_mask) & (kWarp - 1)];
  T result = value;
  if (same_op(other, "__shfl_xor_sync")) std::memcpy(&result, other.value, sizeof(T));
  warp_exchange_end();
  return result;
}

inline int __any_sync(unsigned mask, int predicate) {
  using namespace ibmvs_emu;
  const int32_t mine = predicate != 0;
  Warp::Slot* slots = warp_exchange_begin(mask, mine, "__any_sync");
  int any = 0;
  for (int lane = 0; lane < kWarp; ++lane) {
    int32_t v = 0;
    if (same_op(slots[lane], "__any_sync")) std::memcpy(&v, slots[lane].value, sizeof(v));
    any |= v;
  }
  warp_exchange_end();
  return any;
}

template <typename T>
T __ldg(const T* p) {
  if constexpr (sizeof(T) == 16) {
    ibmvs_emu::check_aligned(p, 16, "__ldg");
    ++ibmvs_emu::t_state.vector_loads;
  }
  return *p;
}

inline float __uint_as_float(unsigned x) {
  float f;
  std::memcpy(&f, &x, sizeof(f));
  return f;
}

template <typename T>
T atomicAdd(T* address, T value) {
  return std::atomic_ref<T>(*address).fetch_add(value);
}

#define IBMVS_EMU_CHECK_ALIGNED(p, bytes) ::ibmvs_emu::packed_access((p), (bytes))
