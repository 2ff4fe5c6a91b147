# CMake build of the ibmvs kernels (csrc/) for IDEs and the stand-alone C++ test.
#
# The Python module itself is built by setup.py (`pip install .`) or JIT-compiled on first use by
# ibmvs/ops/_loader.py; this builds the same kernel sources as a library plus `ibmvs_test_cpu`:
#
#   cmake -S . -B build/cmake -DCMAKE_PREFIX_PATH="$(python -c 'import torch;print(torch.utils.cmake_prefix_path)')"
#   cmake --build build/cmake -j2 && ctest --test-dir build/cmake --output-on-failure
#
# -DIBMVS_WITH_CUDA=ON adds the CUDA kernels (needs nvcc and a CUDA build of torch).
cmake_minimum_required(VERSION 3.18)
project(ibmvs_ops LANGUAGES CXX)

option(IBMVS_WITH_CUDA "Build the CUDA kernels too" OFF)
if(IBMVS_WITH_CUDA)
  enable_language(CUDA)
  if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
    set(CMAKE_CUDA_ARCHITECTURES 90)
  endif()
endif()

if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Torch REQUIRED)

# torch >= 2.13 headers need C++20 (older ones C++17); C++20 suits both
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CUDA_STANDARD 20)

set(IBMVS_SOURCES
  csrc/ops.cpp
  csrc/epipolar_conv_cpu.cpp
  csrc/update_entropy_cpu.cpp)
if(IBMVS_WITH_CUDA)
  list(APPEND IBMVS_SOURCES csrc/epipolar_conv_cuda.cu csrc/update_entropy_cuda.cu)
endif()

add_library(ibmvs_ops SHARED ${IBMVS_SOURCES})
target_include_directories(ibmvs_ops PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
target_link_libraries(ibmvs_ops PUBLIC ${TORCH_LIBRARIES})
target_compile_options(ibmvs_ops PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-O3 -fno-trapping-math -Wall -Wno-unknown-pragmas>)
if(IBMVS_WITH_CUDA)
  target_compile_definitions(ibmvs_ops PUBLIC IBMVS_WITH_CUDA)
  target_compile_options(ibmvs_ops PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -O3>)
endif()

add_executable(ibmvs_test_cpu csrc/test_cpu.cpp)
target_link_libraries(ibmvs_test_cpu PRIVATE ibmvs_ops)

enable_testing()
add_test(NAME ibmvs_test_cpu COMMAND ibmvs_test_cpu)
