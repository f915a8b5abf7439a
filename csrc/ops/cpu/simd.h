// torchsat's one SIMD layer: the instruction-set levels, the dispatch that runs one kernel body
// compiled for each of them, and the vector types, loads, stores and lane shuffles the kernels use.
//
// Levels. `Simd::Scalar` is the portable baseline (GCC/Clang vector extensions, which become SSE2
// on x86-64 and NEON on ARM64); `Avx2` (AVX2 + FMA) and `Avx512` (AVX-512F) exist on x86-64 only.
// simd_level() is the level in use: the best the CPU has (simd_cpu()), capped by the environment
// variable TORCHSAT_SIMD=scalar|avx2|avx512f (simd_supported()), changed with set_simd().
//
// One body, one target per level (ATen's native/cpu compiles one file per instruction set; GCC
// lets one file do it with target attributes). A kernel is a struct with a static, always-inlined
// member template `run<L>`; dispatch<K>(level, args...) calls one of three wrappers, each marked
// with its level's target, into which GCC inlines the body and generates code for that target.
// The body sees its level as the template argument L, for the few choices that depend on the
// vector width (lanes8<L>()). Everything the body calls in its hot loops must be TS_INLINE too
// (a function compiled for the baseline target takes 32-byte vectors through memory).
//
//     struct AddOne {
//       template <Simd L>
//       TS_INLINE static void run(double* x, int64_t n) { for (int64_t k = 0; k < n; ++k) x[k] += 1; }
//     };
//     dispatch<AddOne>(kernel_level(), x, n);
#pragma once

#include <cstdint>
#include <cstring>
#include <type_traits>
#include <utility>

#if defined(__x86_64__)
#include <immintrin.h>
#endif

#define TS_INLINE inline __attribute__((always_inline))
#define TS_INLINE_LAMBDA __attribute__((always_inline))

// How many levels are compiled in (setup.py's TORCHSAT_SIMD_LEVELS): 1 scalar, 2 up to avx2,
// 3 up to avx512f. A sanitizer build compiles only those its machine can run.
#ifndef TORCHSAT_SIMD_LEVELS
#define TORCHSAT_SIMD_LEVELS 3
#endif

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
#define TORCHSAT_X86_LEVELS 1
#define TS_TARGET_AVX2 __attribute__((target("avx2,fma")))
#define TS_TARGET_AVX512 __attribute__((target("avx512f,avx2,fma")))
#else
#define TORCHSAT_X86_LEVELS 0
#define TS_TARGET_AVX2
#define TS_TARGET_AVX512
#endif

// Kernels pass vectors wider than the baseline's registers to always-inlined helpers, so the ABI
// GCC warns about (-Wpsabi, reported where a template is instantiated) is never used: the warning
// is off for every file that includes this header.
#pragma GCC diagnostic ignored "-Wpsabi"

namespace torchsat {
namespace cpu {

enum class Simd : int { Scalar = 0, Avx2 = 1, Avx512 = 2 };

// The best level this CPU has.
Simd simd_cpu();
// The best level compiled in (TORCHSAT_SIMD_LEVELS).
constexpr Simd simd_compiled() {
  return static_cast<Simd>(TORCHSAT_X86_LEVELS ? (TORCHSAT_SIMD_LEVELS < 3 ? TORCHSAT_SIMD_LEVELS - 1 : 2) : 0);
}
// The best level torchsat may use: simd_cpu() capped by simd_compiled() and by TORCHSAT_SIMD.
Simd simd_supported();
// The level in use (simd_supported() unless changed with set_simd()).
Simd simd_level();
// Use `level` (at most simd_supported(), else a RuntimeError); returns the previous level.
Simd set_simd(Simd level);
const char* simd_name(Simd level);

// The level dispatch<> runs: simd_level() where the levels are compiled in, else Scalar.
inline Simd kernel_level() { return TORCHSAT_X86_LEVELS ? simd_level() : Simd::Scalar; }

// True where the level's natural double vector has 8 lanes (AVX-512), false where 4 do best.
template <Simd L>
constexpr bool lanes8() {
  return L == Simd::Avx512;
}

template <typename K, typename... A>
TS_TARGET_AVX512 decltype(auto) run_avx512(A&&... a) {
  return K::template run<Simd::Avx512>(std::forward<A>(a)...);
}
template <typename K, typename... A>
TS_TARGET_AVX2 decltype(auto) run_avx2(A&&... a) {
  return K::template run<Simd::Avx2>(std::forward<A>(a)...);
}
template <typename K, typename... A>
decltype(auto) run_scalar(A&&... a) {
  return K::template run<Simd::Scalar>(std::forward<A>(a)...);
}

// K::run<level>(a...), compiled for `level`'s target.
template <typename K, typename... A>
decltype(auto) dispatch(Simd level, A&&... a) {
#if TORCHSAT_X86_LEVELS
  if constexpr (simd_compiled() >= Simd::Avx512)
    if (level == Simd::Avx512) return run_avx512<K>(std::forward<A>(a)...);
  if constexpr (simd_compiled() >= Simd::Avx2)
    if (level == Simd::Avx2) return run_avx2<K>(std::forward<A>(a)...);
#endif
  (void)level;
  return run_scalar<K>(std::forward<A>(a)...);
}

// ---------------------------------------------------------------------------------------------
// Vector types: vec<T, N> is N lanes of T (GCC/Clang vector extensions; a vector wider than the
// target's registers is split into several). Loads and stores take any alignment of T.

template <typename T, int N>
struct VecOf {
  typedef T type __attribute__((vector_size(sizeof(T) * N)));
  typedef T unaligned __attribute__((vector_size(sizeof(T) * N), aligned(alignof(T)), may_alias));
};
template <typename T, int N>
using vec = typename VecOf<T, N>::type;

typedef vec<double, 4> v4d;
typedef vec<double, 8> v8d;
typedef vec<float, 4> v4f;
typedef vec<float, 8> v8f;
typedef vec<int64_t, 4> v4i64;
typedef vec<int64_t, 8> v8i64;

template <int N, typename T>
TS_INLINE vec<T, N> loadu(const T* p) {
  return *reinterpret_cast<const typename VecOf<T, N>::unaligned*>(p);
}
template <int N, typename T>
TS_INLINE void storeu(T* p, vec<T, N> v) {
  *reinterpret_cast<typename VecOf<T, N>::unaligned*>(p) = v;
}

// N values of T as N doubles, any alignment. Built lane by lane, which GCC turns into one
// widening load (vcvtps2pd from memory); __builtin_convertvector of a loaded float vector is split
// by GCC 12 into halves under the levels' target attributes (five instructions for one).
template <int N, typename T, size_t... I>
TS_INLINE vec<double, N> loadu_f64_of(const T* p, std::index_sequence<I...>) {
  return vec<double, N>{static_cast<double>(p[I])...};
}
template <int N, typename T>
TS_INLINE vec<double, N> loadu_f64(const T* p) {
  if constexpr (std::is_same_v<T, double>)
    return loadu<N>(p);
  else
    return loadu_f64_of<N>(p, std::make_index_sequence<N>{});
}

// Four floats to p, bypassing the caches where p is 16-byte aligned (x86-64): for outputs that
// are written once and not read back soon. Call stream_fence() before another thread reads them.
TS_INLINE void stream4(float* p, v4f v) {
#if defined(__x86_64__)
  if ((reinterpret_cast<uintptr_t>(p) & 15) == 0) {
    __m128 m;
    std::memcpy(&m, &v, sizeof(m));
    _mm_stream_ps(p, m);
    return;
  }
#endif
  storeu<4>(p, v);
}
TS_INLINE void stream8(float* p, v8f v) {
  v4f h[2];
  std::memcpy(h, &v, sizeof(v));
  stream4(p, h[0]);
  stream4(p + 4, h[1]);
}
inline void stream_fence() {
#if defined(__x86_64__)
  _mm_sfence();
#endif
}

// ---------------------------------------------------------------------------------------------
// Lane shuffles with masks fixed at compile time. lane_mask<T, N>(f) is the shuffle mask whose
// lane l is f(l) (a constexpr function of l); f runs in the compiler, never at run time.

template <typename T>
using lane_index_t = std::conditional_t<sizeof(T) == 8, int64_t, int32_t>;

template <typename T, int N, typename F, size_t... I>
constexpr vec<lane_index_t<T>, N> lane_mask_of(F f, std::index_sequence<I...>) {
  return vec<lane_index_t<T>, N>{static_cast<lane_index_t<T>>(f(static_cast<int>(I)))...};
}
template <typename T, int N, typename F>
constexpr vec<lane_index_t<T>, N> lane_mask(F f) {
  return lane_mask_of<T, N>(f, std::make_index_sequence<N>{});
}

// Lanes [O, O + N) of the 2N lanes a ++ b (0 <= O < N): a shift across two vectors, one
// two-input shuffle (valignq on AVX-512; a lane permute and a blend on AVX2).
template <int O, typename V>
TS_INLINE V lanes_window(V a, V b) {
  typedef std::remove_cv_t<std::remove_reference_t<decltype(a[0])>> T;
  constexpr int N = static_cast<int>(sizeof(V) / sizeof(T));
  static_assert(O >= 0 && O < N);
  if constexpr (O == 0) {
    return a;
  } else {
    constexpr auto m = lane_mask<T, N>([](int l) { return O + l; });
    return __builtin_shuffle(a, b, m);
  }
}

// f(std::integral_constant<int, 0>{}) ... f(std::integral_constant<int, N - 1>{}): a loop whose
// index is a compile-time constant (for masks that depend on it).
template <int N, typename F, int... I>
TS_INLINE void static_for_impl(F&& f, std::integer_sequence<int, I...>) {
  (f(std::integral_constant<int, I>{}), ...);
}
template <int N, typename F>
TS_INLINE void static_for(F&& f) {
  static_for_impl<N>(f, std::make_integer_sequence<int, N>{});
}

// ---------------------------------------------------------------------------------------------
// Lane shuffles between cells of four channels (cell k = values[4k .. 4k + 3]) and channel rows.

// The 4x4 transpose of rows a, b, c, d (a becomes a0 b0 c0 d0, ...): two unpacks and two lane
// permutes on AVX2, unpacks on SSE2 / NEON.
TS_INLINE void transpose4(v4d& a, v4d& b, v4d& c, v4d& d) {
  const v4i64 lo = {0, 4, 2, 6}, hi = {1, 5, 3, 7}, l2 = {0, 1, 4, 5}, h2 = {2, 3, 6, 7};
  const v4d t0 = __builtin_shuffle(a, b, lo), t1 = __builtin_shuffle(a, b, hi);
  const v4d t2 = __builtin_shuffle(c, d, lo), t3 = __builtin_shuffle(c, d, hi);
  a = __builtin_shuffle(t0, t2, l2);
  b = __builtin_shuffle(t1, t3, l2);
  c = __builtin_shuffle(t0, t2, h2);
  d = __builtin_shuffle(t1, t3, h2);
}

// ch[c][m] = cells[m * 4 + c]: the four channels of four cells.
TS_INLINE void deinterleave4(const double* cells, v4d ch[4]) {
  for (int q = 0; q < 4; ++q) ch[q] = loadu<4>(cells + 4 * q);
  transpose4(ch[0], ch[1], ch[2], ch[3]);
}

// ch[c][m] = cells[m * 4 + c]: the four channels of eight cells (AVX-512: four zmm shuffles a pair).
TS_INLINE void deinterleave8(const double* cells, v8d ch[4]) {
  const v8i64 ev = {0, 4, 8, 12, 2, 6, 10, 14}, od = {1, 5, 9, 13, 3, 7, 11, 15};
  const v8i64 lo = {0, 1, 2, 3, 8, 9, 10, 11}, hi = {4, 5, 6, 7, 12, 13, 14, 15};
  const v8d q0 = loadu<8>(cells), q1 = loadu<8>(cells + 8), q2 = loadu<8>(cells + 16), q3 = loadu<8>(cells + 24);
  // channels 0/2 and 1/3 of cells 0..3, then of 4..7
  const v8d e01 = __builtin_shuffle(q0, q1, ev), o01 = __builtin_shuffle(q0, q1, od);
  const v8d e23 = __builtin_shuffle(q2, q3, ev), o23 = __builtin_shuffle(q2, q3, od);
  ch[0] = __builtin_shuffle(e01, e23, lo);
  ch[2] = __builtin_shuffle(e01, e23, hi);
  ch[1] = __builtin_shuffle(o01, o23, lo);
  ch[3] = __builtin_shuffle(o01, o23, hi);
}

// cells[m * 4 + c] = ch[c][m] for eight cells: the inverse of deinterleave8.
TS_INLINE void interleave8(const v8d ch[4], double* cells) {
  const v8i64 lo = {0, 8, 1, 9, 2, 10, 3, 11}, hi = {4, 12, 5, 13, 6, 14, 7, 15};
  const v8i64 c01 = {0, 1, 8, 9, 2, 3, 10, 11}, c23 = {4, 5, 12, 13, 6, 7, 14, 15};
  const v8d ab0 = __builtin_shuffle(ch[0], ch[1], lo), ab1 = __builtin_shuffle(ch[0], ch[1], hi);
  const v8d cd0 = __builtin_shuffle(ch[2], ch[3], lo), cd1 = __builtin_shuffle(ch[2], ch[3], hi);
  storeu<8>(cells, __builtin_shuffle(ab0, cd0, c01));
  storeu<8>(cells + 8, __builtin_shuffle(ab0, cd0, c23));
  storeu<8>(cells + 16, __builtin_shuffle(ab1, cd1, c01));
  storeu<8>(cells + 24, __builtin_shuffle(ab1, cd1, c23));
}

// Two cells of four channels as one 8-lane vector (AVX-512): {a, a, a, a, b, b, b, b} (a scalar
// per cell), a ++ b, and the sum of the two cells.
TS_INLINE v8d halves(double a, double b) { return v8d{a, a, a, a, b, b, b, b}; }
TS_INLINE v8d concat4(v4d a, v4d b) { return __builtin_shufflevector(a, b, 0, 1, 2, 3, 4, 5, 6, 7); }
TS_INLINE v4d add_halves(v8d v) {
  return __builtin_shufflevector(v, v, 0, 1, 2, 3) + __builtin_shufflevector(v, v, 4, 5, 6, 7);
}

// cells[m * 4 + c] = ch[c][m] for four cells: the inverse of deinterleave4.
TS_INLINE void interleave4(v4d ch[4], double* cells) {
  transpose4(ch[0], ch[1], ch[2], ch[3]);
  for (int q = 0; q < 4; ++q) storeu<4>(cells + 4 * q, ch[q]);
}

}  // namespace cpu
}  // namespace torchsat
