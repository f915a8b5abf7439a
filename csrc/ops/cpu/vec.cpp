// See vec.h.
#include "ops/cpu/vec.h"

#include <cstring>

#include "ops/cpu/simd.h"

namespace torchsat {
namespace cpu {

namespace {

template <typename T>
TS_INLINE void axpy_impl(double* __restrict r, const T* __restrict row, double w, int64_t n, bool accumulate) {
  if (accumulate) {
    for (int64_t k = 0; k < n; ++k) r[k] += w * static_cast<double>(row[k]);
  } else {
    for (int64_t k = 0; k < n; ++k) r[k] = w * static_cast<double>(row[k]);
  }
}

template <typename T>
TS_INLINE void combine2_impl(T* __restrict out, const double* a, const double* b, double w0, double w1, double add,
                          int64_t n) {
  for (int64_t k = 0; k < n; ++k) out[k] = static_cast<T>(w0 * a[k] + w1 * b[k] + add);
}

template <typename T>
TS_INLINE void combine4_impl(T* __restrict out, const double* a, const double* b, const double* c, const double* d,
                          double w0, double w1, double w2, double w3, double add, int64_t n) {
  for (int64_t k = 0; k < n; ++k) out[k] = static_cast<T>(w0 * a[k] + w1 * b[k] + w2 * c[k] + w3 * d[k] + add);
}

TS_INLINE void accumulate_impl(double* __restrict dst, const float* src, int64_t n) {
  for (int64_t k = 0; k < n; ++k) dst[k] += static_cast<double>(src[k]);
}
TS_INLINE void accumulate_impl(double* __restrict dst, const double* src, int64_t n) {
  for (int64_t k = 0; k < n; ++k) dst[k] += src[k];
}
// integers wrap on overflow
TS_INLINE void accumulate_impl(int64_t* dst, const uint8_t* src, int64_t n) {
  uint64_t* __restrict d = reinterpret_cast<uint64_t*>(dst);
  for (int64_t k = 0; k < n; ++k) d[k] += static_cast<uint64_t>(src[k]);
}
TS_INLINE void sub_impl(double* __restrict out, const double* a, const double* b, int64_t n) {
  for (int64_t k = 0; k < n; ++k) out[k] = a[k] - b[k];
}

template <typename T>
TS_INLINE void lerp_impl(double* __restrict out, const T* a, const T* b, double f, int64_t n) {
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
TS_INLINE void scan_range_impl(const T* x, int64_t n, bool* nonfinite, bool* negative, double* max) {
  constexpr int L = 64 / sizeof(T);
  typedef vec<T, L> v;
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
  *nonfinite |= b != b;
  *negative |= l < 0;
  *max = static_cast<double>(h) > *max ? static_cast<double>(h) : *max;
}

}  // namespace

// Each function below runs its body at the SIMD level in use (simd.h).
#define TORCHSAT_VEC_KERNEL(K, IMPL)                     \
  struct K {                                             \
    template <Simd L, typename... A>                     \
    TS_INLINE static void run(A... a) {                  \
      IMPL(a...);                                        \
    }                                                    \
  };
TORCHSAT_VEC_KERNEL(ScanRange, scan_range_impl)
TORCHSAT_VEC_KERNEL(Accumulate, accumulate_impl)
TORCHSAT_VEC_KERNEL(Lerp, lerp_impl)
TORCHSAT_VEC_KERNEL(Sub, sub_impl)
TORCHSAT_VEC_KERNEL(Axpy, axpy_impl)
TORCHSAT_VEC_KERNEL(Combine2, combine2_impl)
TORCHSAT_VEC_KERNEL(Combine4, combine4_impl)
#undef TORCHSAT_VEC_KERNEL

void scan_range(const float* x, int64_t n, bool& nonfinite, bool& negative, double& max) {
  dispatch<ScanRange>(kernel_level(), x, n, &nonfinite, &negative, &max);
}
void scan_range(const double* x, int64_t n, bool& nonfinite, bool& negative, double& max) {
  dispatch<ScanRange>(kernel_level(), x, n, &nonfinite, &negative, &max);
}
void accumulate(double* dst, const float* src, int64_t n) { dispatch<Accumulate>(kernel_level(), dst, src, n); }
void accumulate(double* dst, const double* src, int64_t n) { dispatch<Accumulate>(kernel_level(), dst, src, n); }
void accumulate(int64_t* dst, const uint8_t* src, int64_t n) { dispatch<Accumulate>(kernel_level(), dst, src, n); }
void lerp(double* out, const double* a, const double* b, double f, int64_t n) {
  dispatch<Lerp>(kernel_level(), out, a, b, f, n);
}
void lerp(double* out, const float* a, const float* b, double f, int64_t n) {
  dispatch<Lerp>(kernel_level(), out, a, b, f, n);
}
void sub(double* out, const double* a, const double* b, int64_t n) { dispatch<Sub>(kernel_level(), out, a, b, n); }
void axpy(double* r, const double* row, double w, int64_t n, bool accumulate) {
  dispatch<Axpy>(kernel_level(), r, row, w, n, accumulate);
}
void axpy(double* r, const float* row, double w, int64_t n, bool accumulate) {
  dispatch<Axpy>(kernel_level(), r, row, w, n, accumulate);
}
void combine2(float* out, const double* a, const double* b, double w0, double w1, double add, int64_t n) {
  dispatch<Combine2>(kernel_level(), out, a, b, w0, w1, add, n);
}
void combine2(double* out, const double* a, const double* b, double w0, double w1, double add, int64_t n) {
  dispatch<Combine2>(kernel_level(), out, a, b, w0, w1, add, n);
}
void combine4(float* out, const double* a, const double* b, const double* c, const double* d, double w0, double w1,
              double w2, double w3, double add, int64_t n) {
  dispatch<Combine4>(kernel_level(), out, a, b, c, d, w0, w1, w2, w3, add, n);
}
void combine4(double* out, const double* a, const double* b, const double* c, const double* d, double w0,
              double w1, double w2, double w3, double add, int64_t n) {
  dispatch<Combine4>(kernel_level(), out, a, b, c, d, w0, w1, w2, w3, add, n);
}

}  // namespace cpu
}  // namespace torchsat
