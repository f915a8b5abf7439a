// Small contiguous loops, each run at the SIMD level in use (simd.h's dispatch): the build stays
// portable while AVX2 and AVX-512 machines get their full vector width.
#pragma once

#include <cstdint>

namespace torchsat {
namespace cpu {

// dst[k] += src[k] (integers wrap on overflow)
void accumulate(double* dst, const float* src, int64_t n);
void accumulate(double* dst, const double* src, int64_t n);
void accumulate(int64_t* dst, const uint8_t* src, int64_t n);

// r[k] = w * row[k]  (accumulate=false)  or  r[k] += w * row[k]  (accumulate=true)
void axpy(double* r, const double* row, double w, int64_t n, bool accumulate);
void axpy(double* r, const float* row, double w, int64_t n, bool accumulate);

// out[k] = (1 - f) * a[k] + f * b[k]  (b is not read when f == 0)
void lerp(double* out, const double* a, const double* b, double f, int64_t n);
void lerp(double* out, const float* a, const float* b, double f, int64_t n);
// out[k] = a[k] - b[k]
void sub(double* out, const double* a, const double* b, int64_t n);

// out[k] = w0 * a[k] + w1 * b[k] (+ w2 * c[k] + w3 * d[k]) + add
void combine2(float* out, const double* a, const double* b, double w0, double w1, double add, int64_t n);
void combine2(double* out, const double* a, const double* b, double w0, double w1, double add, int64_t n);
void combine4(float* out, const double* a, const double* b, const double* c, const double* d, double w0, double w1,
              double w2, double w3, double add, int64_t n);
void combine4(double* out, const double* a, const double* b, const double* c, const double* d, double w0,
              double w1, double w2, double w3, double add, int64_t n);

// Over x[0 .. n): nonfinite |= any NaN or +-Inf, negative |= any value < 0, max = the largest of
// max and the values (meaningful when none is NaN).
void scan_range(const float* x, int64_t n, bool& nonfinite, bool& negative, double& max);
void scan_range(const double* x, int64_t n, bool& nonfinite, bool& negative, double& max);

}  // namespace cpu
}  // namespace torchsat
