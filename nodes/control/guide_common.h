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

// A per-cell loop compiled twice, for AVX2 and the baseline, the CPU picking at load time
// (GCC's target_clones, through an ifunc: glibc on ELF): twice the values an instruction
// where the CPU has AVX2. Each value takes the same IEEE operations either way (no fused
// multiply-add: the builds take -ffp-contract=off, and FMA is not in the AVX2 clone; no sum
// is reordered), so both clones give the same bits on any machine, a NaN's payload and sign
// apart (the operands' order can pick another NaN).
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__ELF__) && \
    defined(__GLIBC__)
#define GUIDE_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define GUIDE_CLONES
#endif

namespace {

using torch::Tensor;

// at::parallel_for's grain for items of ``cost`` operations each: about 32 000 operations a
// chunk, so a small grid runs on one thread and a large one is split (the kernels that use it
// write each output from its own inputs only: the result is the same at any thread count)
int64_t grain(int64_t cost) { return std::max<int64_t>(1, 32768 / std::max<int64_t>(1, cost)); }

}  // namespace
