// Compiling a kernel for several x86 targets in one file: a TS_INLINE body called from wrappers
// marked TS_AVX2 / TS_AVX512 (and one without a target), picked at run time by clone_level().
// GCC inlines the body into each wrapper and generates code for the wrapper's target.
#pragma once

#include "ops/cpu/scan.h"

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
#define TORCHSAT_X86_CLONES 1
#define TS_AVX2 __attribute__((target("avx2,fma")))
#define TS_AVX512 __attribute__((target("avx512f,avx2,fma")))
#else
#define TORCHSAT_X86_CLONES 0
#define TS_AVX2
#define TS_AVX512
#endif
#define TS_INLINE inline __attribute__((always_inline))
#define TS_INLINE_LAMBDA __attribute__((always_inline))

namespace torchsat {
namespace cpu {

// The SIMD level the wrappers should use (the scalar baseline where there are no clones).
inline Simd clone_level() { return TORCHSAT_X86_CLONES ? simd_level() : Simd::Scalar; }

}  // namespace cpu
}  // namespace torchsat
