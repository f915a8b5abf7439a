// SIMD row scans with runtime dispatch. See scan.h.
#include "ops/cpu/scan.h"

#include <c10/util/Exception.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <string>

#if defined(__x86_64__) || defined(_M_X64)
#define TORCHSAT_X86 1
#include <immintrin.h>
#else
#define TORCHSAT_X86 0
#endif

namespace torchsat {
namespace cpu {

namespace {

Simd detect() {
#if TORCHSAT_X86 && defined(__GNUC__)
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f")) return Simd::Avx512;
  if (__builtin_cpu_supports("avx2")) return Simd::Avx2;
#endif
  return Simd::Scalar;
}

// TORCHSAT_SIMD=scalar|avx2|avx512f caps the level below what the CPU has (and the build
// compiled), as if the CPU had no more (set_simd() then refuses the levels above it); a level
// the CPU lacks is ignored.
Simd capped_level() {
  Simd level = std::min(detect(), simd_compiled());
  if (const char* env = std::getenv("TORCHSAT_SIMD")) {
    const std::string s(env);
    Simd want = level;
    if (s == "scalar") want = Simd::Scalar;
    else if (s == "avx2") want = Simd::Avx2;
    else if (s == "avx512f") want = Simd::Avx512;
    if (static_cast<int>(want) <= static_cast<int>(level)) level = want;
  }
  return level;
}

std::atomic<int>& level_ref() {
  static std::atomic<int> level{static_cast<int>(simd_supported())};
  return level;
}

#if TORCHSAT_X86 && defined(__GNUC__)

// ---------------------------------------------------------------- AVX-512F
// Shift lanes up by K (lane i receives lane i-K, the low K lanes receive 0).
template <int K>
__attribute__((target("avx512f"))) inline __m512i shl64(__m512i v) {
  return _mm512_alignr_epi64(v, _mm512_setzero_si512(), 8 - K);
}

// Inclusive prefix sums by recursive doubling (Hillis-Steele across lanes).
__attribute__((target("avx512f"))) inline __m512d prefix_pd(__m512d s) {
  s = _mm512_add_pd(s, _mm512_castsi512_pd(shl64<1>(_mm512_castpd_si512(s))));
  s = _mm512_add_pd(s, _mm512_castsi512_pd(shl64<2>(_mm512_castpd_si512(s))));
  s = _mm512_add_pd(s, _mm512_castsi512_pd(shl64<4>(_mm512_castpd_si512(s))));
  return s;
}
__attribute__((target("avx512f"))) inline __m512i prefix_epi64(__m512i s) {
  s = _mm512_add_epi64(s, shl64<1>(s));
  s = _mm512_add_epi64(s, shl64<2>(s));
  s = _mm512_add_epi64(s, shl64<4>(s));
  return s;
}

// With kStream, the output row is written with non-temporal stores (it is not read back), after a
// scalar prologue that brings `out` to a 64-byte boundary.
template <typename T>
inline int64_t align_prologue(const T* out, int64_t W) {
  const uintptr_t mis = reinterpret_cast<uintptr_t>(out) % 64;
  if (mis % sizeof(T) != 0) return -1;  // cannot align: no streaming
  const int64_t n = mis == 0 ? 0 : static_cast<int64_t>((64 - mis) / sizeof(T));
  return std::min<int64_t>(n, W);
}

// float64 accumulation of float64 or float32 input, 8 lanes per vector.
__attribute__((target("avx512f"))) inline __m512d load8_pd(const double* x) { return _mm512_loadu_pd(x); }
__attribute__((target("avx512f"))) inline __m512d load8_pd(const float* x) {
  return _mm512_cvtps_pd(_mm256_loadu_ps(x));
}

__attribute__((target("avx512f"))) inline void store8(double* out, __m512d a) { _mm512_storeu_pd(out, a); }
__attribute__((target("avx512f"))) inline void store8(float* out, __m512d a) {
  _mm256_storeu_ps(out, _mm512_cvtpd_ps(a));
}
__attribute__((target("avx512f"))) inline void stream8(double* out, __m512d a) { _mm512_stream_pd(out, a); }
__attribute__((target("avx512f"))) inline void stream8(float* out, __m512d a) {
  _mm256_stream_ps(out, _mm512_cvtpd_ps(a));
}

template <bool kStream, typename in_t, typename out_t>
__attribute__((target("avx512f"))) void scan_pd_avx512(const in_t* x, double* acc, out_t* out, int64_t W) {
  const __m512i last = _mm512_set1_epi64(7);
  int64_t j = 0;
  int64_t pro = kStream ? align_prologue(out, W) : 0;
  if (pro < 0) return scan_pd_avx512<false, in_t, out_t>(x, acc, out, W);
  double run0 = 0.0;
  for (; j < pro; ++j) {
    run0 += static_cast<double>(x[j]);
    acc[j] += run0;
    out[j] = static_cast<out_t>(acc[j]);
  }
  __m512d carry = _mm512_set1_pd(run0);
  for (; j + 8 <= W; j += 8) {
    const __m512d pre = prefix_pd(load8_pd(x + j));
    const __m512d s = _mm512_add_pd(pre, carry);
    carry = _mm512_add_pd(carry, _mm512_permutexvar_pd(last, pre));
    const __m512d a = _mm512_add_pd(_mm512_loadu_pd(acc + j), s);
    _mm512_storeu_pd(acc + j, a);
    if constexpr (kStream) {
      stream8(out + j, a);
    } else {
      store8(out + j, a);
    }
  }
  double running = _mm512_cvtsd_f64(carry);
  for (; j < W; ++j) {
    running += static_cast<double>(x[j]);
    acc[j] += running;
    out[j] = static_cast<out_t>(acc[j]);
  }
}

template <bool kStream>
__attribute__((target("avx512f"))) void scan_u8_i64_avx512(const uint8_t* x, int64_t* acc,
                                                           int64_t* out, int64_t W) {
  const __m512i last = _mm512_set1_epi64(7);
  int64_t j = 0;
  int64_t pro = kStream ? align_prologue(out, W) : 0;
  if (pro < 0) return scan_u8_i64_avx512<false>(x, acc, out, W);
  int64_t run0 = 0;
  for (; j < pro; ++j) {
    run0 += x[j];
    acc[j] += run0;
    out[j] = acc[j];
  }
  __m512i carry = _mm512_set1_epi64(run0);
  for (; j + 8 <= W; j += 8) {
    int64_t bytes;
    std::memcpy(&bytes, x + j, 8);
    const __m512i pre = prefix_epi64(_mm512_cvtepu8_epi64(_mm_cvtsi64_si128(bytes)));
    const __m512i s = _mm512_add_epi64(pre, carry);
    carry = _mm512_add_epi64(carry, _mm512_permutexvar_epi64(last, pre));
    const __m512i a = _mm512_add_epi64(_mm512_loadu_si512(acc + j), s);
    _mm512_storeu_si512(acc + j, a);
    if constexpr (kStream) {
      _mm512_stream_si512(reinterpret_cast<__m512i*>(out + j), a);
    } else {
      _mm512_storeu_si512(out + j, a);
    }
  }
  int64_t running = _mm_cvtsi128_si64(_mm512_castsi512_si128(carry));
  for (; j < W; ++j) {
    running += x[j];
    acc[j] += running;
    out[j] = acc[j];
  }
}

// ---------------------------------------------------------------- AVX2
// float64 accumulation, 4 lanes per vector: (0, s0, s1, s2), then (0, 0, s0, s1) shifted in.
__attribute__((target("avx2"))) inline __m256d prefix_pd4(__m256d s) {
  s = _mm256_add_pd(s, _mm256_blend_pd(_mm256_permute4x64_pd(s, 0x90), _mm256_setzero_pd(), 0x1));
  s = _mm256_add_pd(s, _mm256_permute2f128_pd(s, s, 0x08));
  return s;
}
__attribute__((target("avx2"))) inline __m256d load4_pd(const double* x) { return _mm256_loadu_pd(x); }
__attribute__((target("avx2"))) inline __m256d load4_pd(const float* x) { return _mm256_cvtps_pd(_mm_loadu_ps(x)); }
__attribute__((target("avx2"))) inline void store4(double* out, __m256d a) { _mm256_storeu_pd(out, a); }
__attribute__((target("avx2"))) inline void store4(float* out, __m256d a) { _mm_storeu_ps(out, _mm256_cvtpd_ps(a)); }

__attribute__((target("avx2"))) inline void stream4(double* out, __m256d a) { _mm256_stream_pd(out, a); }
__attribute__((target("avx2"))) inline void stream4(float* out, __m256d a) { _mm_stream_ps(out, _mm256_cvtpd_ps(a)); }

template <bool kStream, typename in_t, typename out_t>
__attribute__((target("avx2"))) void scan_pd_avx2(const in_t* x, double* acc, out_t* out, int64_t W) {
  int64_t j = 0;
  const int64_t pro = kStream ? align_prologue(out, W) : 0;
  if (pro < 0) return scan_pd_avx2<false>(x, acc, out, W);
  double run0 = 0.0;
  for (; j < pro; ++j) {
    run0 += static_cast<double>(x[j]);
    acc[j] += run0;
    out[j] = static_cast<out_t>(acc[j]);
  }
  __m256d carry = _mm256_set1_pd(run0);
  for (; j + 4 <= W; j += 4) {
    const __m256d pre = prefix_pd4(load4_pd(x + j));
    const __m256d s = _mm256_add_pd(pre, carry);
    carry = _mm256_add_pd(carry, _mm256_permute4x64_pd(pre, 0xFF));
    const __m256d a = _mm256_add_pd(_mm256_loadu_pd(acc + j), s);
    _mm256_storeu_pd(acc + j, a);
    if constexpr (kStream) {
      stream4(out + j, a);
    } else {
      store4(out + j, a);
    }
  }
  double running = _mm256_cvtsd_f64(carry);
  for (; j < W; ++j) {
    running += static_cast<double>(x[j]);
    acc[j] += running;
    out[j] = static_cast<out_t>(acc[j]);
  }
}

// int64 accumulation of uint8 input, 4 lanes per vector (the same shifts as prefix_pd4).
__attribute__((target("avx2"))) inline __m256i prefix_epi64x4(__m256i s) {
  s = _mm256_add_epi64(s, _mm256_blend_epi32(_mm256_permute4x64_epi64(s, 0x90), _mm256_setzero_si256(), 0x3));
  s = _mm256_add_epi64(s, _mm256_permute2x128_si256(s, s, 0x08));
  return s;
}

template <bool kStream>
__attribute__((target("avx2"))) void scan_u8_i64_avx2(const uint8_t* x, int64_t* acc, int64_t* out, int64_t W) {
  int64_t j = 0;
  const int64_t pro = kStream ? align_prologue(out, W) : 0;
  if (pro < 0) return scan_u8_i64_avx2<false>(x, acc, out, W);
  uint64_t run0 = 0;
  for (; j < pro; ++j) {
    run0 += x[j];
    acc[j] = wrap_add(acc[j], static_cast<int64_t>(run0));
    out[j] = acc[j];
  }
  __m256i carry = _mm256_set1_epi64x(static_cast<int64_t>(run0));
  for (; j + 4 <= W; j += 4) {
    int32_t bytes;
    std::memcpy(&bytes, x + j, 4);
    const __m256i pre = prefix_epi64x4(_mm256_cvtepu8_epi64(_mm_cvtsi32_si128(bytes)));
    const __m256i s = _mm256_add_epi64(pre, carry);
    carry = _mm256_add_epi64(carry, _mm256_permute4x64_epi64(pre, 0xFF));
    const __m256i a = _mm256_add_epi64(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(acc + j)), s);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(acc + j), a);
    if constexpr (kStream) {
      _mm256_stream_si256(reinterpret_cast<__m256i*>(out + j), a);
    } else {
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + j), a);
    }
  }
  int64_t running = _mm256_extract_epi64(carry, 0);
  for (; j < W; ++j) {
    running = wrap_add(running, static_cast<int64_t>(x[j]));
    acc[j] = wrap_add(acc[j], running);
    out[j] = acc[j];
  }
}

#endif  // TORCHSAT_X86

}  // namespace

Simd simd_cpu() {
  static const Simd s = detect();
  return s;
}

Simd simd_supported() {
  static const Simd s = capped_level();
  return s;
}

Simd simd_level() { return static_cast<Simd>(level_ref().load(std::memory_order_relaxed)); }

Simd set_simd(Simd level) {
  TORCH_CHECK(static_cast<int>(level) <= static_cast<int>(simd_supported()),
              "set_simd(): this CPU and build support at most '", simd_name(simd_supported()),
              "', but got '", simd_name(level), "'");
  return static_cast<Simd>(level_ref().exchange(static_cast<int>(level)));
}

const char* simd_name(Simd level) {
  switch (level) {
    case Simd::Avx512: return "avx512f";
    case Simd::Avx2: return "avx2";
    default: return "scalar";
  }
}

namespace {

// float64-accumulating scans: AVX-512F, AVX2 or scalar.
template <typename in_t, typename out_t>
void scan_pd(const in_t* x, double* acc, out_t* out, int64_t W, bool stream) {
#if TORCHSAT_X86 && defined(__GNUC__)
  const Simd l = simd_level();
  if (l == Simd::Avx512) return stream ? scan_pd_avx512<true>(x, acc, out, W) : scan_pd_avx512<false>(x, acc, out, W);
  if (l == Simd::Avx2) return stream ? scan_pd_avx2<true>(x, acc, out, W) : scan_pd_avx2<false>(x, acc, out, W);
#endif
  scan_row_scalar<in_t, double, out_t>(x, acc, out, W);
}

}  // namespace

void scan_row_f64(const double* x, double* acc, double* out, int64_t W, bool stream) {
  scan_pd(x, acc, out, W, stream);
}

void scan_row_f32_f64(const float* x, double* acc, double* out, int64_t W, bool stream) {
  scan_pd(x, acc, out, W, stream);
}

void scan_row_f32_f64_f32(const float* x, double* acc, float* out, int64_t W, bool stream) {
  scan_pd(x, acc, out, W, stream);
}

void scan_row_u8_i64(const uint8_t* x, int64_t* acc, int64_t* out, int64_t W, bool stream) {
#if TORCHSAT_X86 && defined(__GNUC__)
  const Simd l = simd_level();
  if (l == Simd::Avx512) return stream ? scan_u8_i64_avx512<true>(x, acc, out, W) : scan_u8_i64_avx512<false>(x, acc, out, W);
  if (l == Simd::Avx2) return stream ? scan_u8_i64_avx2<true>(x, acc, out, W) : scan_u8_i64_avx2<false>(x, acc, out, W);
#endif
  scan_row_scalar<uint8_t, int64_t, int64_t>(x, acc, out, W);
}

}  // namespace cpu
}  // namespace torchsat
