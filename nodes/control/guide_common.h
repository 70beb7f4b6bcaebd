// What the guide's kernels share (native_guide.cpp includes them all, one translation unit):
// the headers, the tensor type and the threads' grain.
#pragma once

#include <ATen/Parallel.h>
#include <torch/extension.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <string>
#include <tuple>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

namespace {

using torch::Tensor;

// at::parallel_for's grain for items of ``cost`` operations each: about 32 000 operations a
// chunk, so a small grid runs on one thread and a large one is split (the kernels that use it
// write each output from its own inputs only: the result is the same at any thread count)
int64_t grain(int64_t cost) { return std::max<int64_t>(1, 32768 / std::max<int64_t>(1, cost)); }

}  // namespace
