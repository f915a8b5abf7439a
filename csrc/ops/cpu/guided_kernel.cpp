// CPU kernels of torchsat::_guided_filter and torchsat::_guided_filter_backward.
//
// He et al.'s guided filter is two box filters with pointwise steps around them: the box means of
// S = Cg + C + Cg (Cg + 1) / 2 + Cg C statistics of the guide I and the input p, the ridge
// regression (a, b) of every window, the box means of the (Cg + 1) C coefficients and
// q = mean(a) . I + mean(b). Composed of box_filter calls (torchsat/guided.py) every statistic
// and coefficient plane is written to memory and read back: 33 image-sized planes for a colour
// guide and a colour input. Here each task streams a band of rows and writes only the output:
//
// - Statistics, vertical first (ColumnStream): a running sum over the rows of each window, the
//   statistic rows entering and leaving recomputed from the guide and input rows (cheaper than
//   keeping them), then the horizontal box of the summed row (RowBox).
// - Coefficients, horizontal first (RowRing): each coefficient row is filtered along x when it is
//   made and kept in a ring of the 2 K + 3 rows that the vertical windows read; a running sum
//   over the ring gives the output rows.
//
// The row kernels (statistics, boxes along x, window steps, the pixelwise solve and chain rule,
// the output rows) are compiled once per SIMD level and dispatched per row; the bands that drive
// them are plain code. Inlining the bands into each level's body instead compiled 9x slower
// (184 s against 20 s for this file) for 5 % of speed.
//
// A window of radius r (He et al.'s; box_filter radius r + 0.5) along an axis covers the pixels
// within K = floor(r) whole and the two pixels at K + 1 by f = r - K. Every sum is float64, and
// running sums are updated by differences: their error is that of a window, not of an image.
//
// Borders: zeros, normalize, reflect and symmetric. With floor(r) + 1 < H, every row a window
// reads through its border is a real row within K + 1 of the window's own (never folded twice),
// which is what lets a ring of 2 K + 3 real rows serve every window.
//
// Backward: the adjoint of each of these boxes is a box. Per axis the box is B = post . S . E
// (E the border extension, S the window sum, post the 1 / length); B^T = post_t . S . E . pre_t
// with, for zeros and symmetric, B^T = B; for normalize pre_t = post and post_t = 1; for reflect
// (E^T = D E D^-1 with D = 1/2 on the edge pixels) pre_t = 2 and post_t = post / 2 on the edge
// pixels. So the backward is the same two streams: the statistics with the adjoint boxes of the
// output gradient's products (g_a = B^T[grad I], g_b = B^T[grad]) in the vertical-first pass,
// then the pointwise chain rule, then the ring of the coefficient means (for the guide's direct
// term) and of the statistics' gradients through B^T.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <type_traits>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/cpu/box_common.h"
#include "ops/cpu/scan.h"
#include "ops/cpu/simd.h"
#include "ops/cpu/vec.h"

namespace torchsat {
namespace cpu {

namespace {

// One axis of the guided filter's windows.
struct BoxAxis {
  int64_t n = 0, K = 0;
  double f = 0.0;
  std::vector<int64_t> map;           // map[v + K + 1]: the real index of virtual index v (-1: zero)
  std::vector<double> post;           // the box: post[y] * (window sum at y)
  std::vector<double> pre_t, post_t;  // its adjoint: post_t[y] * (window sum at y of pre_t * input)
  bool plain_t = true;                // pre_t is all ones
  int64_t src(int64_t v) const { return map[v + K + 1]; }
};

BoxAxis box_axis(int64_t n, double r, Border b) {
  BoxAxis a;
  a.n = n;
  a.K = static_cast<int64_t>(std::floor(r));
  a.f = r - static_cast<double>(a.K);
  const int64_t K = a.K;
  a.map.resize(n + 2 * K + 2);
  for (int64_t v = -K - 1; v < n + K + 1; ++v) a.map[v + K + 1] = border_index(v, n, b);
  const double full = 2.0 * r + 1.0;
  a.post.assign(n, 1.0 / full);
  a.pre_t.assign(n, 1.0);
  a.post_t.assign(n, 1.0 / full);
  if (b == Border::Normalize) {
    for (int64_t y = 0; y < n; ++y) {
      const double inside = static_cast<double>(std::min(y + K, n - 1) - std::max<int64_t>(y - K, 0) + 1) +
                            a.f * (static_cast<double>(y - K - 1 >= 0) + static_cast<double>(y + K + 1 < n));
      a.post[y] = a.pre_t[y] = 1.0 / inside;
      a.post_t[y] = 1.0;
    }
    a.plain_t = false;
  } else if (b == Border::Reflect && n > 1) {
    a.pre_t[0] = a.pre_t[n - 1] = 2.0;
    a.post_t[0] = a.post_t[n - 1] = 0.5 / full;
    a.plain_t = false;
  }
  return a;
}

// Loads and stores of one pixel (V = double) or of a vector of pixels (V = vec<double, N>).
template <typename V>
TS_INLINE V ld(const double* p) {
  if constexpr (std::is_same_v<V, double>)
    return *p;
  else
    return loadu<static_cast<int>(sizeof(V) / sizeof(double))>(p);
}
template <typename V>
TS_INLINE void st(double* p, V v) {
  if constexpr (std::is_same_v<V, double>)
    *p = v;
  else
    storeu<static_cast<int>(sizeof(V) / sizeof(double))>(p, v);
}
template <typename V>
TS_INLINE double lane_sum(V v) {
  if constexpr (std::is_same_v<V, double>) {
    return v;
  } else {
    double s = 0.0;
    for (int l = 0; l < static_cast<int>(sizeof(V) / sizeof(double)); ++l) s += v[l];
    return s;
  }
}

// The box of one row along x: out[x] = scale * post[x] * (window sum at x of pre * row); pad, d
// and cum are scratch of n + 2 K + 2, n and n + 1 values.
struct RowBoxKernel {
  template <Simd L>
  TS_INLINE static void run(const BoxAxis& a, double* p, double* d, double* cum, const double* row, const double* pre,
                            const double* post, double scale, double* out) {
    const int64_t n = a.n, K = a.K, L2 = n + 2 * K + 2;
    const int64_t* map = a.map.data();
    // the border cells through the map, the image itself as a copy
    for (int64_t j = 0; j < K + 1; ++j) p[j] = map[j] < 0 ? 0.0 : pre ? row[map[j]] * pre[map[j]] : row[map[j]];
    for (int64_t j = n + K + 1; j < L2; ++j) p[j] = map[j] < 0 ? 0.0 : pre ? row[map[j]] * pre[map[j]] : row[map[j]];
    double* mid = p + K + 1;
    if (pre)
      for (int64_t x = 0; x < n; ++x) mid[x] = row[x] * pre[x];
    else
      for (int64_t x = 0; x < n; ++x) mid[x] = row[x];
    double acc0 = 0.0;
    for (int64_t j = 1; j <= 2 * K + 1; ++j) acc0 += p[j];
    // the window sum at x + 1 is that at x plus d[x]; cum[x] = d[0] + ... + d[x - 1]
    for (int64_t x = 0; x + 1 < n; ++x) d[x] = p[x + 2 * K + 2] - p[x + 1];
    prefix_row<L>(d, cum, n - 1);
    const double f = a.f;
    const double* hi = p + 2 * K + 2;
    for (int64_t x = 0; x < n; ++x) out[x] = scale * post[x] * (acc0 + cum[x] + f * (p[x] + hi[x]));
  }
};

class RowBox {
 public:
  explicit RowBox(const BoxAxis& a) : a_(a), pad_(a.n + 2 * a.K + 2), d_(a.n), cum_(a.n + 1) {}

  void run(const double* row, const double* pre, const double* post, double scale, double* out) {
    dispatch<RowBoxKernel>(level_, a_, pad_.data(), d_.data(), cum_.data(), row, pre, post, scale, out);
  }

 private:
  const BoxAxis& a_;
  std::vector<double> pad_, d_, cum_;
  Simd level_ = kernel_level();
};

// out[k] = sum[k] + f * (a[k] + c[k]); sum[k] += a[k] - b[k].
struct WindowStep {
  template <Simd L>
  TS_INLINE static void run(double* out, double* sum, const double* a, const double* b, const double* c, double f,
                            int64_t m) {
    for (int64_t k = 0; k < m; ++k) {
      out[k] = sum[k] + f * (a[k] + c[k]);
      sum[k] += a[k] - b[k];
    }
  }
};
inline void window_step(double* out, double* sum, const double* a, const double* b, const double* c, double f,
                        int64_t m) {
  dispatch<WindowStep>(kernel_level(), out, sum, a, b, c, f, m);
}

// Window sums along y of P planes of rows made on demand: make(r, out) writes the P planes (row
// length W, plane stride W) of real row r. next() gives the unscaled window sum of the row the
// stream is at and moves it one row down. A step reads the rows entering (r + K + 1) and leaving
// (r - K) the window and, for fractional windows, the one before (r - K - 1): the row that left
// at the step before, kept rather than made again.
template <typename Make>
class ColumnStream {
 public:
  ColumnStream(const BoxAxis& ay, int64_t P, int64_t W, Make& make)
      : ay_(ay), m_(P * W), make_(make), sum_(m_), a_(m_), b_(m_), c_(m_), zero_(m_, 0.0) {}

  void start(int64_t r) {
    r_ = r;
    left_ = nullptr;
    std::fill(sum_.begin(), sum_.end(), 0.0);
    for (int64_t v = r - ay_.K; v <= r + ay_.K; ++v) {
      accumulate(sum_.data(), make(ay_.src(v), a_.data()), m_);
    }
  }

  void next(double* out) {
    const int64_t K = ay_.K;
    const double* a = make(ay_.src(r_ + K + 1), a_.data());
    const double* b = make(ay_.src(r_ - K), b_.data());
    const double* c = ay_.f == 0.0 ? zero_.data() : left_ ? left_ : make(ay_.src(r_ - K - 1), c_.data());
    window_step(out, sum_.data(), a, b, c, ay_.f, m_);
    if (ay_.f != 0.0) {  // row r - K is the next step's r - K - 1: its buffer becomes c_
      std::swap(b_, c_);
      left_ = b == zero_.data() ? b : c_.data();
    }
    ++r_;
  }

 private:
  const double* make(int64_t s, double* buf) {
    if (s < 0) return zero_.data();
    make_(s, buf);
    return buf;
  }
  const BoxAxis& ay_;
  int64_t m_;
  Make& make_;
  std::vector<double> sum_, a_, b_, c_, zero_;
  const double* left_ = nullptr;  // the row that left the window at the step before
  int64_t r_ = 0;
};

// The rows of P planes (already filtered along x) that the vertical windows read, by real row,
// and the running window sum over them.
class RowRing {
 public:
  RowRing(const BoxAxis& ay, int64_t P, int64_t W)
      : ay_(ay), m_(P * W), slots_(2 * ay.K + 3), rows_(slots_ * m_), sum_(m_), zero_(m_, 0.0) {}

  double* slot(int64_t r) { return rows_.data() + (r % slots_) * m_; }

  void start(int64_t y) {
    std::fill(sum_.begin(), sum_.end(), 0.0);
    for (int64_t v = y - ay_.K; v <= y + ay_.K; ++v) {
      accumulate(sum_.data(), at(v), m_);
    }
  }

  // The unscaled window sum at y (the row after the last one asked for, or the one of start()).
  void next(int64_t y, double* out) {
    const int64_t K = ay_.K;
    window_step(out, sum_.data(), at(y + K + 1), at(y - K), ay_.f != 0.0 ? at(y - K - 1) : zero_.data(), ay_.f, m_);
  }

 private:
  const double* at(int64_t v) {
    const int64_t s = ay_.src(v);
    return s < 0 ? zero_.data() : slot(s);
  }
  const BoxAxis& ay_;
  int64_t m_, slots_;
  std::vector<double> rows_, sum_, zero_;
};

constexpr int pairs_of(int CG) { return CG * (CG + 1) / 2; }

// The upper-triangle slot of (i, j) in the statistics of I I^T.
template <int CG>
constexpr int pair_slot(int i, int j) {
  if (i > j) std::swap(i, j);
  return i * CG - i * (i - 1) / 2 + (j - i);
}

// The problem: contiguous (N, Cg, H, W) guide, (N, C, H, W) input, the two axes, eps per sample.
template <typename scalar_t, int CG>
struct Guided {
  static constexpr int kGuide = CG;
  const scalar_t* guide;
  const scalar_t* input;
  int64_t N, C, H, W;
  BoxAxis ay, ax;
  std::vector<double> eps;
  int64_t S() const { return CG + C + pairs_of(CG) + CG * C; }
  int64_t coefs() const { return (CG + 1) * C; }
  const scalar_t* guide_row(int64_t n, int64_t i, int64_t r) const { return guide + ((n * CG + i) * H + r) * W; }
  const scalar_t* input_row(int64_t n, int64_t c, int64_t r) const { return input + ((n * C + c) * H + r) * W; }

  // The S statistic planes of row r: I_i, p_c, I_i I_j (i <= j), I_i p_c (plane i * C + c).
  TS_INLINE void statistics(int64_t n, int64_t r, double* out) const {
    for (int i = 0; i < CG; ++i) {
      const scalar_t* gi = guide_row(n, i, r);
      double* o = out + i * W;
      for (int64_t x = 0; x < W; ++x) o[x] = static_cast<double>(gi[x]);
    }
    for (int64_t c = 0; c < C; ++c) {
      const scalar_t* p = input_row(n, c, r);
      double* o = out + (CG + c) * W;
      for (int64_t x = 0; x < W; ++x) o[x] = static_cast<double>(p[x]);
    }
    const double* gd = out;  // the guide planes as float64
    double* o = out + (CG + C) * W;
    for (int i = 0; i < CG; ++i)
      for (int j = i; j < CG; ++j, o += W)
        for (int64_t x = 0; x < W; ++x) o[x] = gd[i * W + x] * gd[j * W + x];
    for (int i = 0; i < CG; ++i)
      for (int64_t c = 0; c < C; ++c, o += W) {
        const double* p = out + (CG + c) * W;
        for (int64_t x = 0; x < W; ++x) o[x] = gd[i * W + x] * p[x];
      }
  }
};

// (Sigma + eps U)^-1 from the window means of pixels (m: plane stride W), symmetric, as inv[i][j];
// and the means of the guide.
template <int CG, typename V>
TS_INLINE void inverse_at(const double* m, int64_t W, int64_t C, double eps, V inv[CG][CG], V mI[CG]) {
  for (int i = 0; i < CG; ++i) mI[i] = ld<V>(m + i * W);
  const double* mII = m + (CG + C) * W;
  V s[CG][CG];
  for (int i = 0; i < CG; ++i)
    for (int j = i; j < CG; ++j)
      s[i][j] = s[j][i] = ld<V>(mII + pair_slot<CG>(i, j) * W) - mI[i] * mI[j] + (i == j ? eps : 0.0);
  if constexpr (CG == 1) {
    inv[0][0] = 1.0 / s[0][0];
  } else {  // the adjugate of the matrix over its mean diagonal t, as torchsat/guided.py's _solve
    const V t = (s[0][0] + s[1][1] + s[2][2]) * (1.0 / 3.0), u = 1.0 / t;
    const V a = s[0][0] * u, b = s[0][1] * u, c = s[0][2] * u, d = s[1][1] * u, e = s[1][2] * u, f = s[2][2] * u;
    const V i00 = d * f - e * e, i01 = c * e - b * f, i02 = b * e - c * d;
    const V i11 = a * f - c * c, i12 = b * c - a * e, i22 = a * d - b * b;
    const V rdet = 1.0 / (t * (a * i00 + b * i01 + c * i02));
    inv[0][0] = i00 * rdet, inv[0][1] = inv[1][0] = i01 * rdet, inv[0][2] = inv[2][0] = i02 * rdet;
    inv[1][1] = i11 * rdet, inv[1][2] = inv[2][1] = i12 * rdet, inv[2][2] = i22 * rdet;
  }
}

// The coefficients of pixels from their window means: a (plane i * C + c) and b (plane Cg C + c).
template <int CG, typename V>
TS_INLINE void coefficients_at(const double* m, int64_t W, int64_t C, double eps, double* coef) {
  V inv[CG][CG], mI[CG];
  inverse_at<CG, V>(m, W, C, eps, inv, mI);
  const double* mIp = m + (CG + C + pairs_of(CG)) * W;
  for (int64_t c = 0; c < C; ++c) {
    const V mp = ld<V>(m + (CG + c) * W);
    V cov[CG];
    for (int i = 0; i < CG; ++i) cov[i] = ld<V>(mIp + (i * C + c) * W) - mI[i] * mp;
    V b = mp;
    for (int i = 0; i < CG; ++i) {
      V a = inv[i][0] * cov[0];
      for (int j = 1; j < CG; ++j) a += inv[i][j] * cov[j];
      st<V>(coef + (i * C + c) * W, a);
      b -= a * mI[i];
    }
    st<V>(coef + (CG * C + c) * W, b);
  }
}

// The chain rule through the regression of pixels: from their window means m and the adjoint
// boxes of the output gradient (ga: g_a plane i * C + c, g_b plane Cg C + c), the gradients of
// their statistics' means (gm, S planes), their coefficients a (plane i * C + c, where a_out is
// given) and d(loss)/d(eps) (the return value).
template <int CG, typename V>
TS_INLINE V chain_at(const double* m, const double* ga, int64_t W, int64_t C, double eps, double* gm, double* a_out) {
  V inv[CG][CG], mI[CG], g_mI[CG], g_m[CG][CG];
  inverse_at<CG, V>(m, W, C, eps, inv, mI);
  for (int i = 0; i < CG; ++i) {
    g_mI[i] = V{} + 0.0;
    for (int j = 0; j < CG; ++j) g_m[i][j] = V{} + 0.0;
  }
  const int64_t ip = CG + C + pairs_of(CG);
  for (int64_t c = 0; c < C; ++c) {
    const V mp = ld<V>(m + (CG + c) * W), gb = ld<V>(ga + (CG * C + c) * W);
    V cov[CG], a[CG], g_a[CG];
    for (int i = 0; i < CG; ++i) cov[i] = ld<V>(m + (ip + i * C + c) * W) - mI[i] * mp;
    for (int i = 0; i < CG; ++i) {
      a[i] = inv[i][0] * cov[0];
      for (int j = 1; j < CG; ++j) a[i] += inv[i][j] * cov[j];
      g_a[i] = ld<V>(ga + (i * C + c) * W) - gb * mI[i];  // b = mp - a . mI
      g_mI[i] -= gb * a[i];
    }
    V g_mp = gb;
    for (int i = 0; i < CG; ++i) {
      V gcov = inv[i][0] * g_a[0];
      for (int j = 1; j < CG; ++j) gcov += inv[i][j] * g_a[j];  // a = inv cov, inv symmetric
      for (int j = 0; j < CG; ++j) g_m[i][j] -= gcov * a[j];
      g_mI[i] -= gcov * mp;  // cov = mIp - mI mp
      g_mp -= gcov * mI[i];
      st<V>(gm + (ip + i * C + c) * W, gcov);
      if (a_out) st<V>(a_out + (i * C + c) * W, a[i]);
    }
    st<V>(gm + (CG + c) * W, g_mp);
  }
  V g_eps = V{} + 0.0;
  for (int i = 0; i < CG; ++i) {
    g_eps += g_m[i][i];
    for (int j = 0; j < CG; ++j) g_mI[i] -= (g_m[i][j] + g_m[j][i]) * mI[j];  // Sigma = mII - mI mI^T
    for (int j = i; j < CG; ++j)
      st<V>(gm + (CG + C + pair_slot<CG>(i, j)) * W, i == j ? g_m[i][i] : g_m[i][j] + g_m[j][i]);
    st<V>(gm + i * W, g_mI[i]);
  }
  return g_eps;
}

// The row kernels of the bands, one body per SIMD level (the bands themselves only orchestrate).

// The S statistic planes of row r (Guided::statistics).
struct StatisticsRow {
  template <Simd L, typename G>
  TS_INLINE static void run(const G& g, int64_t n, int64_t r, double* out) {
    g.statistics(n, r, out);
  }
};

// The P = (Cg + 1) C products of row r of the output gradient, pre-scaled by the adjoint boxes'
// pre_t, after the S statistics in out: grad_c I_i (plane i * C + c), grad_c (plane Cg C + c).
struct GradientRow {
  template <Simd L, typename G, typename scalar_t>
  TS_INLINE static void run(const G& g, const scalar_t* grad, int64_t n, int64_t r, double* out) {
    constexpr int CG = G::kGuide;
    const int64_t W = g.W, C = g.C;
    g.statistics(n, r, out);
    double* o = out + g.S() * W;
    const double w = g.ay.pre_t[r];
    for (int64_t c = 0; c < C; ++c) {
      const scalar_t* gq = grad + ((n * C + c) * g.H + r) * W;
      double* gb = o + (CG * C + c) * W;
      if (g.ax.plain_t)
        for (int64_t x = 0; x < W; ++x) gb[x] = w * static_cast<double>(gq[x]);
      else
        for (int64_t x = 0; x < W; ++x) gb[x] = w * g.ax.pre_t[x] * static_cast<double>(gq[x]);
      for (int i = 0; i < CG; ++i) {
        double* ga = o + (i * C + c) * W;
        for (int64_t x = 0; x < W; ++x) ga[x] = gb[x] * out[i * W + x];
      }
    }
  }
};

// coefficients_at over a row of W pixels.
template <int CG>
struct CoefficientRow {
  template <Simd L>
  TS_INLINE static void run(const double* m, int64_t W, int64_t C, double eps, double* coef) {
    constexpr int N = lanes8<L>() ? 8 : 4;
    int64_t x = 0;
    for (; x + N <= W; x += N) coefficients_at<CG, vec<double, N>>(m + x, W, C, eps, coef + x);
    for (; x < W; ++x) coefficients_at<CG, double>(m + x, W, C, eps, coef + x);
  }
};

// chain_at over a row of W pixels; returns the row's d(loss)/d(eps).
template <int CG>
struct ChainRow {
  template <Simd L>
  TS_INLINE static double run(const double* m, const double* ga, int64_t W, int64_t C, double eps, double* gm,
                              double* a_out) {
    constexpr int N = lanes8<L>() ? 8 : 4;
    vec<double, N> acc = vec<double, N>{} + 0.0;
    double tail = 0.0;
    int64_t x = 0;
    for (; x + N <= W; x += N)
      acc += chain_at<CG, vec<double, N>>(m + x, ga + x, W, C, eps, gm + x, a_out ? a_out + x : nullptr);
    for (; x < W; ++x) tail += chain_at<CG, double>(m + x, ga + x, W, C, eps, gm + x, a_out ? a_out + x : nullptr);
    return tail + lane_sum(acc);
  }
};

// Output row y of a band: q_c = (mean(a) . I + mean(b))_c from the ring's window sums o.
struct OutputRow {
  template <Simd L, typename G, typename scalar_t>
  TS_INLINE static void run(const G& g, int64_t n, int64_t y, const double* o, scalar_t* out) {
    constexpr int CG = G::kGuide;
    const int64_t W = g.W, C = g.C, H = g.H;
    const double sy = g.ay.post[y];
    const scalar_t* I[CG];
    for (int i = 0; i < CG; ++i) I[i] = g.guide_row(n, i, y);
    for (int64_t c = 0; c < C; ++c) {
      scalar_t* q = out + ((n * C + c) * H + y) * W;
      const double* mb = o + (CG * C + c) * W;
      const double* ma[CG];
      for (int i = 0; i < CG; ++i) ma[i] = o + (i * C + c) * W;
      for (int64_t x = 0; x < W; ++x) {
        double acc = mb[x];
        for (int i = 0; i < CG; ++i) acc += ma[i][x] * static_cast<double>(I[i][x]);
        q[x] = static_cast<scalar_t>(sy * acc);
      }
    }
  }
};

// Gradient row y of a band from the ring's window sums o: the A = Cg C coefficient means (where
// the guide's gradient is asked for), then B^T of the statistics' gradients; acc: W scratch.
struct GradientOutputRow {
  template <Simd L, typename G, typename scalar_t>
  TS_INLINE static void run(const G& g, const scalar_t* grad, int64_t n, int64_t y, const double* o, int64_t A,
                            double* acc, scalar_t* out_g, scalar_t* out_p) {
    constexpr int CG = G::kGuide;
    const int64_t W = g.W, C = g.C, H = g.H, ip = CG + C + pairs_of(CG);
    auto grad_row = [&](int64_t c, int64_t r) TS_INLINE_LAMBDA { return grad + ((n * C + c) * H + r) * W; };
    const double sa = g.ay.post[y], sg = g.ay.post_t[y];
    const double* gs = o + A * W;  // B^T of the statistics' gradients (unscaled along y)
    const scalar_t* I[CG];
    for (int i = 0; i < CG; ++i) I[i] = g.guide_row(n, i, y);
    if (out_p) {
      for (int64_t c = 0; c < C; ++c) {
        scalar_t* gp = out_p + ((n * C + c) * H + y) * W;
        const double* gmp = gs + (CG + c) * W;
        const double* gip[CG];
        for (int i = 0; i < CG; ++i) gip[i] = gs + (ip + i * C + c) * W;
        for (int64_t x = 0; x < W; ++x) {
          double s = gmp[x];
          for (int i = 0; i < CG; ++i) s += gip[i][x] * static_cast<double>(I[i][x]);
          gp[x] = static_cast<scalar_t>(sg * s);
        }
      }
    }
    if (out_g) {
      for (int i = 0; i < CG; ++i) {
        const double* gii[CG];
        for (int j = 0; j < CG; ++j) gii[j] = gs + (CG + C + pair_slot<CG>(i, j)) * W;
        const double* gmi = gs + i * W;
        for (int64_t x = 0; x < W; ++x) {
          double s = gmi[x];
          for (int j = 0; j < CG; ++j) s += gii[j][x] * static_cast<double>(I[j][x]) * (i == j ? 2.0 : 1.0);
          acc[x] = sg * s;
        }
        for (int64_t c = 0; c < C; ++c) {
          const double* gip = gs + (ip + i * C + c) * W;
          const double* ma = o + (i * C + c) * W;
          const scalar_t* p = g.input_row(n, c, y);
          const scalar_t* gq = grad_row(c, y);
          for (int64_t x = 0; x < W; ++x)
            acc[x] += sg * gip[x] * static_cast<double>(p[x]) + sa * ma[x] * static_cast<double>(gq[x]);
        }
        scalar_t* gI = out_g + ((n * CG + i) * H + y) * W;
        for (int64_t x = 0; x < W; ++x) gI[x] = static_cast<scalar_t>(acc[x]);
      }
    }
  }
};

// Bands of rows per sample: enough tasks for the threads, each band at least a few windows high
// (the rows above and below a band are made twice).
int64_t bands_of(int64_t N, int64_t H, int64_t K) {
  const int64_t threads = at::get_num_threads();
  const int64_t want = (threads + N - 1) / std::max<int64_t>(N, 1);
  return std::max<int64_t>(1, std::min(want, H / std::max<int64_t>(64, 4 * (K + 1))));
}

template <typename scalar_t, int CG>
void forward_band(const Guided<scalar_t, CG>& g, int64_t n, int64_t y0, int64_t y1, scalar_t* out) {
  const Simd level = kernel_level();
  const int64_t W = g.W, H = g.H, C = g.C, S = g.S(), P = g.coefs(), K = g.ay.K;
  const BoxAxis &ay = g.ay, &ax = g.ax;
  const double eps = g.eps[n];
  auto make = [&](int64_t r, double* buf) { dispatch<StatisticsRow>(level, g, n, r, buf); };
  ColumnStream<decltype(make)> column(ay, S, W, make);
  RowRing ring(ay, P, W);
  RowBox box(ax);
  std::vector<double> v(S * W), m(S * W), coef(P * W), o(P * W);
  const int64_t lo = std::max<int64_t>(0, y0 - K - 1);
  column.start(lo);
  int64_t next = lo;
  auto upto = [&](int64_t y) {
    for (const int64_t last = std::min(H - 1, y + K + 1); next <= last; ++next) {
      column.next(v.data());
      for (int64_t s = 0; s < S; ++s)
        box.run(v.data() + s * W, nullptr, ax.post.data(), ay.post[next], m.data() + s * W);
      dispatch<CoefficientRow<CG>>(level, m.data(), W, C, eps, coef.data());
      double* dst = ring.slot(next);
      for (int64_t q = 0; q < P; ++q) box.run(coef.data() + q * W, nullptr, ax.post.data(), 1.0, dst + q * W);
    }
  };
  upto(y0);
  ring.start(y0);
  for (int64_t y = y0; y < y1; ++y) {
    upto(y);
    ring.next(y, o.data());
    dispatch<OutputRow>(level, g, n, y, o.data(), out);
  }
}

// The gradients of one band: guide and input (where out_g / out_p are given) and the band's
// share of d(loss)/d(eps) (the return value).
template <typename scalar_t, int CG>
double backward_band(const Guided<scalar_t, CG>& g, const scalar_t* grad, int64_t n, int64_t y0, int64_t y1,
                     scalar_t* out_g, scalar_t* out_p) {
  const Simd level = kernel_level();
  const int64_t W = g.W, H = g.H, C = g.C, S = g.S(), P = g.coefs(), K = g.ay.K;
  const BoxAxis &ay = g.ay, &ax = g.ax;
  const double eps = g.eps[n];
  const bool ring_needed = out_g || out_p;
  const int64_t A = out_g ? CG * C : 0;  // the coefficient planes of the ring (the guide's direct term)
  // rows of the vertical-first pass: the S statistics, then the P products of the gradient
  auto make = [&](int64_t r, double* buf) { dispatch<GradientRow>(level, g, grad, n, r, buf); };
  ColumnStream<decltype(make)> column(ay, S + P, W, make);
  RowRing ring(ay, ring_needed ? A + S : 0, W);
  RowBox box(ax);
  std::vector<double> v((S + P) * W), m((S + P) * W), gm(S * W), a(A * W), o((A + S) * W), acc(W);
  const int64_t lo = ring_needed ? std::max<int64_t>(0, y0 - K - 1) : y0;
  column.start(lo);
  int64_t next = lo;
  double g_eps = 0.0;
  auto upto = [&](int64_t y) {
    for (const int64_t last = ring_needed ? std::min(H - 1, y + K + 1) : y; next <= last; ++next) {
      column.next(v.data());
      for (int64_t s = 0; s < S; ++s)
        box.run(v.data() + s * W, nullptr, ax.post.data(), ay.post[next], m.data() + s * W);
      for (int64_t s = S; s < S + P; ++s)
        box.run(v.data() + s * W, nullptr, ax.post_t.data(), ay.post_t[next], m.data() + s * W);
      const double row_eps = dispatch<ChainRow<CG>>(level, m.data(), m.data() + S * W, W, C, eps, gm.data(),
                                                    A ? a.data() : nullptr);
      if (next >= y0 && next < y1) g_eps += row_eps;
      if (!ring_needed) continue;
      double* dst = ring.slot(next);
      for (int64_t q = 0; q < A; ++q) box.run(a.data() + q * W, nullptr, ax.post.data(), 1.0, dst + q * W);
      const double* pre = ax.plain_t ? nullptr : ax.pre_t.data();
      for (int64_t s = 0; s < S; ++s)
        box.run(gm.data() + s * W, pre, ax.post_t.data(), ay.pre_t[next], dst + (A + s) * W);
    }
  };
  if (!ring_needed) {
    upto(y1 - 1);
    return g_eps;
  }
  upto(y0);
  ring.start(y0);
  for (int64_t y = y0; y < y1; ++y) {
    upto(y);
    ring.next(y, o.data());
    dispatch<GradientOutputRow>(level, g, grad, n, y, o.data(), A, acc.data(), out_g, out_p);
  }
  return g_eps;
}

template <typename scalar_t, int CG>
Guided<scalar_t, CG> make_guided(const at::Tensor& guide, const at::Tensor& input, double radius,
                                 const at::Tensor& eps, Border border) {
  Guided<scalar_t, CG> g{guide.const_data_ptr<scalar_t>(),
                         input.const_data_ptr<scalar_t>(),
                         input.size(0),
                         input.size(1),
                         input.size(2),
                         input.size(3),
                         box_axis(input.size(2), radius, border),
                         box_axis(input.size(3), radius, border),
                         {}};
  const at::Tensor e = eps.to(at::kDouble).contiguous();
  g.eps.assign(e.const_data_ptr<double>(), e.const_data_ptr<double>() + e.numel());
  for (const double v : g.eps)
    TORCH_CHECK(std::isfinite(v) && v > 0.0, "_guided_filter(): expected eps to be finite and > 0, but got ", v);
  return g;
}

template <typename F>
void for_guide(int64_t cg, F&& f) {
  if (cg == 1)
    f(std::integral_constant<int, 1>{});
  else
    f(std::integral_constant<int, 3>{});
}

at::Tensor guided_filter_cpu(const at::Tensor& guide_in, const at::Tensor& input_in, double radius,
                             const at::Tensor& eps, c10::string_view border_name) {
  const char* fn = "_guided_filter";
  const Border border = parse_border(border_name, fn);
  check_guided_args(guide_in, input_in, radius, eps, border, fn);
  const at::Tensor guide = guide_in.contiguous(), input = input_in.contiguous();
  at::Tensor out = at::empty(input.sizes(), input.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "guided_filter_cpu", [&] {
    for_guide(guide.size(1), [&](auto cg) {
      const auto g = make_guided<scalar_t, decltype(cg)::value>(guide, input, radius, eps, border);
      const int64_t bands = bands_of(g.N, g.H, g.ay.K);
      scalar_t* o = out.data_ptr<scalar_t>();
      at::parallel_for(0, g.N * bands, 1, [&](int64_t t0, int64_t t1) {
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t n = t / bands, b = t % bands;
          forward_band(g, n, g.H * b / bands, g.H * (b + 1) / bands, o);
        }
      });
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> guided_filter_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& guide_in, const at::Tensor& input_in, double radius,
    const at::Tensor& eps, c10::string_view border_name, std::array<bool, 3> mask) {
  const char* fn = "_guided_filter_backward";
  const Border border = parse_border(border_name, fn);
  check_guided_args(guide_in, input_in, radius, eps, border, fn);
  TORCH_CHECK(grad_in.sizes() == input_in.sizes() && grad_in.scalar_type() == input_in.scalar_type(), fn,
              "(): expected grad of the input's shape and dtype, but got ", dtype_name(grad_in.scalar_type()),
              " of shape ", grad_in.sizes());
  const at::Tensor guide = guide_in.contiguous(), input = input_in.contiguous(), grad = grad_in.contiguous();
  // every row of a band is written once (zeros where there is no input channel to write them)
  auto result = [&](const at::Tensor& t) {
    return input.numel() ? at::empty(t.sizes(), t.options()) : at::zeros_like(t);
  };
  at::Tensor g_guide = mask[0] ? result(guide) : at::Tensor();
  at::Tensor g_input = mask[1] ? result(input) : at::Tensor();
  at::Tensor g_eps = mask[2] ? at::zeros(eps.sizes(), eps.options().dtype(at::kDouble)) : at::Tensor();
  if (input.numel() > 0 && (mask[0] || mask[1] || mask[2])) {
    AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "guided_filter_cpu", [&] {
      for_guide(guide.size(1), [&](auto cg) {
        const auto g = make_guided<scalar_t, decltype(cg)::value>(guide, input, radius, eps, border);
        const int64_t bands = bands_of(g.N, g.H, g.ay.K);
        std::vector<double> shares(g.N * bands, 0.0);
        scalar_t* og = mask[0] ? g_guide.data_ptr<scalar_t>() : nullptr;
        scalar_t* op = mask[1] ? g_input.data_ptr<scalar_t>() : nullptr;
        at::parallel_for(0, g.N * bands, 1, [&](int64_t t0, int64_t t1) {
          for (int64_t t = t0; t < t1; ++t) {
            const int64_t n = t / bands, b = t % bands;
            shares[t] = backward_band(g, grad.const_data_ptr<scalar_t>(), n, g.H * b / bands,
                                      g.H * (b + 1) / bands, og, op);
          }
        });
        if (mask[2]) {
          double* ge = g_eps.data_ptr<double>();
          for (int64_t t = 0; t < g.N * bands; ++t) ge[t / bands] += shares[t];  // in order: deterministic
        }
      });
    });
  }
  if (mask[2]) g_eps = g_eps.to(eps.scalar_type());
  if (!mask[0]) g_guide = at::empty({0}, guide.options());
  if (!mask[1]) g_input = at::empty({0}, input.options());
  if (!mask[2]) g_eps = at::empty({0}, eps.options());
  return {g_guide, g_input, g_eps};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchsat, CPU, m) {
  m.impl("_guided_filter", &guided_filter_cpu);
  m.impl("_guided_filter_backward", &guided_filter_backward_cpu);
}

}  // namespace cpu
}  // namespace torchsat
