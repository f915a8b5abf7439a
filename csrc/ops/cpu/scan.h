// Row scan primitive shared by the SAT and box-filter kernels.
//
// scan_row(x, acc, out, W) performs, for j in [0, W):
//     running += x[j];  acc[j] += running;  out[j] = acc[j];
// i.e. one row of a summed-area table: `acc` holds the column sums of all rows above (the
// previous table row) and `out` receives the new table row. The fast paths accumulate in float64
// (int64 for uint8) and do the in-register step as the paper's log-step doubling across SIMD
// lanes (shift-and-add by 1, 2, 4 lanes), then carry the last lane into the next vector; the
// runtime dispatcher picks AVX-512F, AVX2 or scalar code on first use (overridable with
// set_simd()).
#pragma once

#include <cstdint>
#include <type_traits>

#include "ops/cpu/simd.h"

namespace torchsat {
namespace cpu {

// a + b, wrapping on integer overflow (as torch.cumsum does) instead of undefined behaviour.
template <typename T>
inline T wrap_add(T a, T b) {
  if constexpr (std::is_integral_v<T>) {
    using U = std::make_unsigned_t<T>;
    return static_cast<T>(static_cast<U>(a) + static_cast<U>(b));
  } else {
    return a + b;
  }
}

template <typename in_t, typename acc_t, typename out_t>
inline void scan_row_scalar(const in_t* x, acc_t* acc, out_t* out, int64_t W) {
  acc_t running = acc_t(0);
  for (int64_t j = 0; j < W; ++j) {
    running = wrap_add(running, static_cast<acc_t>(x[j]));
    acc[j] = wrap_add(acc[j], running);
    out[j] = static_cast<out_t>(acc[j]);
  }
}

// Vectorised specialisations (defined in scan.cpp).
// stream=true writes `out` with non-temporal stores where possible (for tables larger than the
// caches; call stream_fence() before another thread reads them).
void scan_row_f64(const double* x, double* acc, double* out, int64_t W, bool stream);
void scan_row_f32_f64(const float* x, double* acc, double* out, int64_t W, bool stream);
void scan_row_f32_f64_f32(const float* x, double* acc, float* out, int64_t W, bool stream);
void scan_row_u8_i64(const uint8_t* x, int64_t* acc, int64_t* out, int64_t W, bool stream);

template <typename in_t, typename acc_t, typename out_t>
inline void scan_row(const in_t* x, acc_t* acc, out_t* out, int64_t W, bool stream = false) {
  if constexpr (std::is_same_v<in_t, double> && std::is_same_v<acc_t, double> &&
                       std::is_same_v<out_t, double>) {
    scan_row_f64(x, acc, out, W, stream);
  } else if constexpr (std::is_same_v<in_t, float> && std::is_same_v<acc_t, double> &&
                       std::is_same_v<out_t, double>) {
    scan_row_f32_f64(x, acc, out, W, stream);
  } else if constexpr (std::is_same_v<in_t, float> && std::is_same_v<acc_t, double> &&
                       std::is_same_v<out_t, float>) {
    scan_row_f32_f64_f32(x, acc, out, W, stream);
  } else if constexpr (std::is_same_v<in_t, uint8_t> && std::is_same_v<acc_t, int64_t> &&
                       std::is_same_v<out_t, int64_t>) {
    scan_row_u8_i64(x, acc, out, W, stream);
  } else {
    scan_row_scalar<in_t, acc_t, out_t>(x, acc, out, W);
  }
}

// P[0] = 0, P[u + 1] = P[u] + v[u] for u < n: log-step doubling inside each vector (four lanes,
// or two at the baseline, whose registers hold two), the running total carried from vector to
// vector.
template <Simd L>
TS_INLINE void prefix_row(const double* v, double* P, int64_t n) {
  P[0] = 0.0;
  int64_t u = 0;
  double run = 0.0;
  if constexpr (L == Simd::Scalar) {
    typedef vec<double, 2> v2d;
    typedef vec<int64_t, 2> v2i;
    const v2d z = {};
    const v2i s1 = {2, 0}, last = {1, 1};
    v2d carry = z;
    for (; u + 2 <= n; u += 2) {
      v2d s = loadu<2>(v + u);
      s += __builtin_shuffle(s, z, s1);
      storeu<2>(P + u + 1, s + carry);
      carry += __builtin_shuffle(s, last);
    }
    run = carry[0];
  } else {
    const v4d z = {};
    const v4i64 s1 = {4, 0, 1, 2}, s2 = {4, 5, 0, 1}, last = {3, 3, 3, 3};
    v4d carry = z;
    for (; u + 4 <= n; u += 4) {
      v4d s = loadu<4>(v + u);
      s += __builtin_shuffle(s, z, s1);
      s += __builtin_shuffle(s, z, s2);
      storeu<4>(P + u + 1, s + carry);
      carry += __builtin_shuffle(s, last);
    }
    run = carry[0];
  }
  for (; u < n; ++u) {
    run += v[u];
    P[u + 1] = run;
  }
}

}  // namespace cpu
}  // namespace torchsat
