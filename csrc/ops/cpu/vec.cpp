// See vec.h.
#include "ops/cpu/vec.h"

#include <cstring>

#if defined(__GNUC__) && (defined(__x86_64__) || defined(_M_X64)) && !defined(__clang__)
#define TORCHSAT_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define TORCHSAT_CLONES
#endif

namespace torchsat {
namespace cpu {

namespace {

template <typename T>
inline void axpy_impl(double* __restrict r, const T* __restrict row, double w, int64_t n, bool accumulate) {
  if (accumulate) {
    for (int64_t k = 0; k < n; ++k) r[k] += w * static_cast<double>(row[k]);
  } else {
    for (int64_t k = 0; k < n; ++k) r[k] = w * static_cast<double>(row[k]);
  }
}

template <typename T>
inline void combine2_impl(T* __restrict out, const double* a, const double* b, double w0, double w1, double add,
                          int64_t n) {
  for (int64_t k = 0; k < n; ++k) out[k] = static_cast<T>(w0 * a[k] + w1 * b[k] + add);
}

template <typename T>
inline void combine4_impl(T* __restrict out, const double* a, const double* b, const double* c, const double* d,
                          double w0, double w1, double w2, double w3, double add, int64_t n) {
  for (int64_t k = 0; k < n; ++k) out[k] = static_cast<T>(w0 * a[k] + w1 * b[k] + w2 * c[k] + w3 * d[k] + add);
}

template <typename T>
inline void lerp_impl(double* __restrict out, const T* a, const T* b, double f, int64_t n) {
  if (f == 0.0) {
    for (int64_t k = 0; k < n; ++k) out[k] = static_cast<double>(a[k]);
  } else {
    const double g = 1.0 - f;
    for (int64_t k = 0; k < n; ++k) out[k] = g * static_cast<double>(a[k]) + f * static_cast<double>(b[k]);
  }
}

// One cache line of values a step, in vector accumulators (a - a is 0 exactly for finite a, so
// their sum is NaN exactly when a value is not finite).
template <typename T>
inline void scan_range_impl(const T* x, int64_t n, bool& nonfinite, bool& negative, double& max) {
  constexpr int L = 64 / sizeof(T);
  typedef T v __attribute__((vector_size(64)));
  v bad = {}, lo = {}, hi = {};
  int64_t k = 0;
  for (; k + L <= n; k += L) {
    v a;
    std::memcpy(&a, x + k, sizeof(a));
    bad += a - a;
    lo = a < lo ? a : lo;
    hi = a > hi ? a : hi;
  }
  T b = 0, l = 0, h = 0;
  for (int i = 0; i < L; ++i) {
    b += bad[i];
    l = lo[i] < l ? lo[i] : l;
    h = hi[i] > h ? hi[i] : h;
  }
  for (; k < n; ++k) {
    b += x[k] - x[k];
    l = x[k] < l ? x[k] : l;
    h = x[k] > h ? x[k] : h;
  }
  nonfinite |= b != b;
  negative |= l < 0;
  max = static_cast<double>(h) > max ? static_cast<double>(h) : max;
}

}  // namespace

TORCHSAT_CLONES void scan_range(const float* x, int64_t n, bool& nonfinite, bool& negative, double& max) {
  scan_range_impl(x, n, nonfinite, negative, max);
}
TORCHSAT_CLONES void scan_range(const double* x, int64_t n, bool& nonfinite, bool& negative, double& max) {
  scan_range_impl(x, n, nonfinite, negative, max);
}

TORCHSAT_CLONES void accumulate(double* __restrict dst, const float* src, int64_t n) {
  for (int64_t k = 0; k < n; ++k) dst[k] += static_cast<double>(src[k]);
}
TORCHSAT_CLONES void accumulate(double* __restrict dst, const double* src, int64_t n) {
  for (int64_t k = 0; k < n; ++k) dst[k] += src[k];
}
TORCHSAT_CLONES void accumulate(int64_t* __restrict dst, const uint8_t* src, int64_t n) {
  uint64_t* d = reinterpret_cast<uint64_t*>(dst);
  for (int64_t k = 0; k < n; ++k) d[k] += static_cast<uint64_t>(src[k]);
}

TORCHSAT_CLONES void lerp(double* out, const double* a, const double* b, double f, int64_t n) {
  lerp_impl(out, a, b, f, n);
}
TORCHSAT_CLONES void lerp(double* out, const float* a, const float* b, double f, int64_t n) {
  lerp_impl(out, a, b, f, n);
}
TORCHSAT_CLONES void sub(double* __restrict out, const double* a, const double* b, int64_t n) {
  for (int64_t k = 0; k < n; ++k) out[k] = a[k] - b[k];
}

TORCHSAT_CLONES void axpy(double* r, const double* row, double w, int64_t n, bool accumulate) {
  axpy_impl(r, row, w, n, accumulate);
}
TORCHSAT_CLONES void axpy(double* r, const float* row, double w, int64_t n, bool accumulate) {
  axpy_impl(r, row, w, n, accumulate);
}
TORCHSAT_CLONES void combine2(float* out, const double* a, const double* b, double w0, double w1, double add,
                              int64_t n) {
  combine2_impl(out, a, b, w0, w1, add, n);
}
TORCHSAT_CLONES void combine2(double* out, const double* a, const double* b, double w0, double w1, double add,
                              int64_t n) {
  combine2_impl(out, a, b, w0, w1, add, n);
}
TORCHSAT_CLONES void combine4(float* out, const double* a, const double* b, const double* c, const double* d,
                              double w0, double w1, double w2, double w3, double add, int64_t n) {
  combine4_impl(out, a, b, c, d, w0, w1, w2, w3, add, n);
}
TORCHSAT_CLONES void combine4(double* out, const double* a, const double* b, const double* c, const double* d,
                              double w0, double w1, double w2, double w3, double add, int64_t n) {
  combine4_impl(out, a, b, c, d, w0, w1, w2, w3, add, n);
}

}  // namespace cpu
}  // namespace torchsat
