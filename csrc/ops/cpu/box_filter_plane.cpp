// box_filter with one radius per plane: separable float64 running sums (see box_filter_local.h).
//
// With the same box for every pixel of a plane, the table differences of a box reduce to weights
// on the rows and columns of the border-extended image: along y, rows b0 + 1 .. b1 - 1 of the box
// count fully, the edge rows b0 and b1 by the fractions the box covers (axis_cell_weights's cells
// b0 and b1). A task (one plane, a strip of columns, a band of rows) keeps the sum of the fully
// covered rows for every extended column of its strip, moving it down by one row per output row
// (add the row that enters, subtract the row that leaves); the weighted edge rows complete the
// vertical box sums, whose prefix sum along the row gives each pixel's box by the same four
// cells (two for integer edges) as the table path. Everything is float64; the input is read
// twice per row it enters (on entering and on leaving), the output written once, no table exists.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <vector>

#include "ops/cpu/box_common.h"
#include "ops/cpu/box_filter_local.h"
#include "ops/cpu/scan.h"
#include "ops/cpu/simd.h"

namespace torchsat {
namespace cpu {

namespace {

constexpr int64_t kPlaneStrip = 512;  // columns per task, before the widening for one radius a task
constexpr int64_t kWideStrip = 2048;  // cells per task with one radius (plane_task)

struct PlaneScratch {
  std::vector<double> colsum, vrow, ext, prefix, inv_x;
  std::vector<int64_t> cols;
};

// The pixels a task reads and writes: K channels of one item that share their radius, pixel
// (i, j) channel c at base[i * sy + j * sx + c * sc]. Contiguous: K = 1, sx = 1. Channels-last
// with a radius shared by the channels: K channels adjacent in memory (sc = 1, sx = C), so that a
// row of the strip, all K channels, is one run and the task's buffers hold K lanes per column.
struct PlaneIo {
  int64_t K = 1, sy = 0, sx = 1, sc = 0;
  bool packed() const { return sx == K && (K == 1 || sc == 1); }  // a row of the strip is one run
};

// The box of one plane radius in a task's local frame (extended column ox + u, extended row
// oy + r): along x the four prefix cells of column 0 and their weights (column jj reads them
// shifted by jj); along y, for the task's first output row, the cells b0, b1 of the edge rows,
// their weights, and the fully covered rows [lo, hi] (perhaps empty). Row k of the task shifts
// every row by k.
//
// Under zeros a box past both ends of an axis from every pixel (half size >= n) sums the whole
// axis, as the half size n does, and divides by its own length: the cells come from the half size
// capped at the axis's length (f's plane_caps), the length from the radius.
struct PlaneBox {
  // len_x, len_y: the box's length along an axis whose half size was capped, else 0 (the
  // length is then the cells' x1 - x0)
  double x0 = 0, x1 = 0, y0 = 0, y1 = 0, wx[4] = {0, 0, 0, 0}, w_lo = 0, w_hi = 0, len_x = 0, len_y = 0;
  int32_t a0 = 0, a1 = 0;
  int64_t b0 = 0, b1 = 0, lo = 0, hi = 0;
  bool taps2 = true, part_lo = false, part_hi = false;
  PlaneBox() = default;
  // r_local: the first output row in the local frame (i0 - oy); cap_x, cap_y: the half sizes'
  // caps (the axes' lengths under zeros, else infinite)
  PlaneBox(double rx, double ry, int64_t Rx, int64_t npx, int64_t r_local, double cap_x, double cap_y) {
    const double dx = std::min(pixel_half(rx), cap_x), dy = std::min(pixel_half(ry), cap_y);  // r < 0.5: the pixel
    if (dx < pixel_half(rx)) len_x = 2.0 * pixel_half(rx);
    if (dy < pixel_half(ry)) len_y = 2.0 * pixel_half(ry);
    x0 = static_cast<double>(Rx) + 0.5 - dx;
    x1 = static_cast<double>(Rx) + 0.5 + dx;
    axis_cell_weights(x0, x1, static_cast<int32_t>(npx), a0, a1, wx[0], wx[1], wx[2], wx[3]);
    taps2 = wx[1] == 0.0 && wx[3] == 0.0;
    y0 = static_cast<double>(r_local) + 0.5 - dy;
    y1 = static_cast<double>(r_local) + 0.5 + dy;
    b0 = static_cast<int64_t>(y0);
    b1 = static_cast<int64_t>(y1);
    const double f0 = y0 - static_cast<double>(b0), f1 = y1 - static_cast<double>(b1);
    const bool same = b0 == b1;
    w_lo = same ? y1 - y0 : 1.0 - f0;  // weights of rows b0, b1
    w_hi = same ? 0.0 : f1;
    part_lo = same || f0 > 0.0;
    part_hi = w_hi != 0.0;
    lo = same ? b1 : (part_lo ? b0 + 1 : b0);
    hi = b1 - 1;
  }
  // 1 / the box's height at output row k of the task (normalize: the part inside the H rows)
  double inv_height(int64_t k, bool norm, int64_t H, int64_t oy) const {
    const double ya = y0 + static_cast<double>(k), yb = y1 + static_cast<double>(k);
    return 1.0 / (norm ? std::min(yb, static_cast<double>(H - oy)) - std::max(ya, static_cast<double>(-oy)) : (len_y > 0.0 ? len_y : yb - ya));
  }
};

// il[jj] = 1 / the box's width at column jj of the strip (normalize: the part inside the W columns).
TS_INLINE void inv_lengths(const PlaneBox& bx, int64_t S, int64_t W, int64_t ox, bool norm, double* il) {
  for (int64_t jj = 0; jj < S; ++jj) {
    const double xa = bx.x0 + static_cast<double>(jj), xb = bx.x1 + static_cast<double>(jj);
    il[jj] = 1.0 / (norm ? std::min(xb, static_cast<double>(W - ox)) - std::max(xa, static_cast<double>(-ox)) : (bx.len_x > 0.0 ? bx.len_x : xb - xa));
  }
}

// The same for lanes [c0, c0 + V) of cells of K lanes (cell u at v[u * K]): V running sums in
// registers, independent chains.
template <int V>
TS_INLINE void prefix_lanes(const double* v, double* P, int64_t n, int64_t K, int64_t c0) {
  double run[V];
  for (int c = 0; c < V; ++c) run[c] = P[c0 + c] = 0.0;
  for (int64_t u = 0; u < n; ++u)
    for (int c = 0; c < V; ++c) {
      run[c] += v[u * K + c0 + c];
      P[(u + 1) * K + c0 + c] = run[c];
    }
}

// Cells of K lanes: P[u + 1] = P[u] + v[u] lane by lane (K = 1: prefix_row; the lanes as chains
// in registers where the cells are not vectorised, see prefix_cells_v).
template <Simd L>
TS_INLINE void prefix_cells(const double* v, double* P, int64_t n, int64_t K) {
  if (K == 1) return prefix_row<L>(v, P, n);
  for (int64_t c0 = 0; c0 < K; c0 += 4) {
    switch (std::min<int64_t>(4, K - c0)) {
      case 1: prefix_lanes<1>(v, P, n, K, c0); break;
      case 2: prefix_lanes<2>(v, P, n, K, c0); break;
      case 3: prefix_lanes<3>(v, P, n, K, c0); break;
      default: prefix_lanes<4>(v, P, n, K, c0); break;
    }
  }
}

// The same with NV vectors of VW lanes per cell (VW = 4, or 2 at the baseline, whose registers
// hold two doubles: wider vectors would go through the stack): cell u of v (K lanes, read VW at a
// time, so v needs VW - 1 values of slack at its end) into cell u of P padded to VW NV lanes. Two
// chains, over the two halves of the row, run interleaved; the second half then adds the first
// half's total.
template <int VW, int NV>
TS_INLINE void prefix_cells_v(const double* v, double* P, int64_t n, int64_t K) {
  typedef vec<double, VW> vd;
  constexpr int64_t Kp = VW * NV;
  const vd z = {};
  vd a0[NV], a1[NV];
  for (int q = 0; q < NV; ++q) {
    a0[q] = a1[q] = z;
    storeu<VW>(P + VW * q, z);
  }
  const int64_t h = n / 2;
  for (int64_t u = 0; u < h; ++u)
    for (int q = 0; q < NV; ++q) {
      a0[q] += loadu<VW>(v + u * K + VW * q);
      a1[q] += loadu<VW>(v + (h + u) * K + VW * q);
      storeu<VW>(P + (u + 1) * Kp + VW * q, a0[q]);
      storeu<VW>(P + (h + u + 1) * Kp + VW * q, a1[q]);
    }
  if (n % 2)
    for (int q = 0; q < NV; ++q) {
      a1[q] += loadu<VW>(v + (n - 1) * K + VW * q);
      storeu<VW>(P + n * Kp + VW * q, a1[q]);
    }
  for (int64_t u = h + 1; u <= n; ++u)
    for (int q = 0; q < NV; ++q)
      storeu<VW>(P + u * Kp + VW * q, loadu<VW>(P + u * Kp + VW * q) + a0[q]);
}

// VW lanes of an output cell (float and double as one vector store).
template <int VW, typename T>
TS_INLINE void store_v(T* o, vec<double, VW> r) {
  if constexpr (std::is_same_v<T, double>) {
    storeu<VW>(o, r);
  } else if constexpr (std::is_same_v<T, float>) {
    storeu<VW>(o, __builtin_convertvector(r, vec<float, VW>));
  } else {
    for (int l = 0; l < VW; ++l) o[l] = static_cast<T>(r[l]);
  }
}

// Four pixels of KK = 2 or 3 channels, cells of four lanes (r[p] for pixel p), stored as the 4 KK
// values they are in the row: two-input shuffles of four-lane vectors of T.
template <int KK, typename T>
TS_INLINE void store_packed4(T* o, const vec<double, 4> r[4]) {
  typedef vec<T, 4> vt;
  typedef vec<std::conditional_t<sizeof(T) == 8, int64_t, int32_t>, 4> vi;
  vt c[4];
  for (int p = 0; p < 4; ++p) c[p] = __builtin_convertvector(r[p], vt);
  if constexpr (KK == 2) {
    const vi m = {0, 1, 4, 5};
    storeu<4>(o, __builtin_shuffle(c[0], c[1], m));
    storeu<4>(o + 4, __builtin_shuffle(c[2], c[3], m));
  } else {
    const vi m0 = {0, 1, 2, 4}, m1 = {1, 2, 4, 5}, m2 = {2, 4, 5, 6};
    storeu<4>(o, __builtin_shuffle(c[0], c[1], m0));
    storeu<4>(o + 4, __builtin_shuffle(c[1], c[2], m1));
    storeu<4>(o + 8, __builtin_shuffle(c[2], c[3], m2));
  }
}

// One output row of a channels-last task from the prefix sums P (cells of Kp lanes): pixel jj's
// lanes [VW q, VW q + VW) at o + jj sx + VW q. A vector may reach past the K channels into the
// next pixel's, which that pixel then overwrites; the strip's last pixel is written lane by lane.
// Pixels of 2 or 3 channels side by side (sx = K) go four at a time, packed (store_packed4).
template <int VW, int NV, bool Taps2, typename T>
TS_INLINE void emit_cells_v(T* o, const double* Pa, const double* Pb, const double* wx, const double* il, double iy,
                            int64_t S, int64_t K, int64_t sx) {
  typedef vec<double, VW> vd;
  constexpr int64_t Kp = VW * NV;
  int64_t jj = 0;
  if constexpr (VW == 4 && NV == 1 && (std::is_same_v<T, float> || std::is_same_v<T, double>)) {
    auto packed = [&](auto kk) TS_INLINE_LAMBDA {
      constexpr int KK = decltype(kk)::value;
      for (; jj + 4 <= S; jj += 4) {
        vd r[4];
        for (int p = 0; p < 4; ++p) {
          const int64_t q = (jj + p) * Kp;
          r[p] = wx[0] * loadu<VW>(Pa + q) + wx[2] * loadu<VW>(Pb + q);
          if constexpr (!Taps2) r[p] += wx[1] * loadu<VW>(Pa + q + Kp) + wx[3] * loadu<VW>(Pb + q + Kp);
          r[p] *= il[jj + p] * iy;
        }
        store_packed4<KK, T>(o + jj * KK, r);
      }
    };
    if (sx == K && K == 2) packed(std::integral_constant<int, 2>{});
    if (sx == K && K == 3) packed(std::integral_constant<int, 3>{});
  }
  for (; jj < S; ++jj) {
    const double sc = il[jj] * iy;
    for (int q = 0; q < NV; ++q) {
      const int64_t p = jj * Kp + VW * q;
      vd r = wx[0] * loadu<VW>(Pa + p) + wx[2] * loadu<VW>(Pb + p);
      if constexpr (!Taps2) r += wx[1] * loadu<VW>(Pa + p + Kp) + wx[3] * loadu<VW>(Pb + p + Kp);
      r *= sc;
      if (jj + 1 < S || VW * q + VW <= K) {
        store_v<VW, T>(o + jj * sx + VW * q, r);
      } else {
        for (int64_t l = 0; l < K - VW * q; ++l) o[jj * sx + VW * q + l] = static_cast<T>(r[l]);
      }
    }
  }
}

// acc[u] += add[u] - sub[u] over the extended columns u < npx of a task's strip, K lanes a cell
// (a null row is zeros): interior columns [ua, ub) are pixels ox + u of the row, the others
// pixels cols[u] (0 where cols[u] < 0).
template <typename T>
TS_INLINE void update_cols(double* __restrict acc, const T* add, const T* sub, int64_t ox, int64_t ua, int64_t ub,
                           int64_t npx, const int64_t* cols, const PlaneIo& io) {
  const int64_t K = io.K, sx = io.sx, sc = io.sc;
  if (io.packed()) {
    // the interior of the strip is one run of the row: a flat loop
    const int64_t qa = ua * K, qb = ub * K;
    if (add && sub) {
      const T* a = add + ox * K;
      const T* s = sub + ox * K;
      for (int64_t q = qa; q < qb; ++q) acc[q] += static_cast<double>(a[q]) - static_cast<double>(s[q]);
    } else if (add) {
      const T* a = add + ox * K;
      for (int64_t q = qa; q < qb; ++q) acc[q] += static_cast<double>(a[q]);
    } else if (sub) {
      const T* s = sub + ox * K;
      for (int64_t q = qa; q < qb; ++q) acc[q] -= static_cast<double>(s[q]);
    }
  } else {
    for (int64_t u = ua; u < ub; ++u)
      for (int64_t c = 0; c < K; ++c) {
        const int64_t m = (ox + u) * sx + c * sc;
        acc[u * K + c] += (add ? static_cast<double>(add[m]) : 0.0) - (sub ? static_cast<double>(sub[m]) : 0.0);
      }
  }
  for (const auto& [lo, hi] : {std::pair<int64_t, int64_t>{0, ua}, std::pair<int64_t, int64_t>{ub, npx}}) {
    for (int64_t u = lo; u < hi; ++u) {
      if (cols[u] < 0) continue;
      for (int64_t c = 0; c < K; ++c) {
        const int64_t m = cols[u] * sx + c * sc;
        acc[u * K + c] += (add ? static_cast<double>(add[m]) : 0.0) - (sub ? static_cast<double>(sub[m]) : 0.0);
      }
    }
  }
}

// dst[u] = src[u] + w * row[u] over the extended columns (as update_cols; a null row: dst = src).
template <typename T>
TS_INLINE void add_scaled(double* __restrict dst, const double* src, const T* row, double w, int64_t ox, int64_t ua,
                          int64_t ub, int64_t npx, const int64_t* cols, const PlaneIo& io) {
  const int64_t K = io.K, sx = io.sx, sc = io.sc;
  if (!row) {
    if (dst != src) std::copy(src, src + npx * K, dst);
    return;
  }
  if (io.packed()) {
    const T* r = row + ox * K;
    for (int64_t q = ua * K; q < ub * K; ++q) dst[q] = src[q] + w * static_cast<double>(r[q]);
  } else {
    for (int64_t u = ua; u < ub; ++u)
      for (int64_t c = 0; c < K; ++c)
        dst[u * K + c] = src[u * K + c] + w * static_cast<double>(row[(ox + u) * sx + c * sc]);
  }
  for (const auto& [lo, hi] : {std::pair<int64_t, int64_t>{0, ua}, std::pair<int64_t, int64_t>{ub, npx}}) {
    for (int64_t u = lo; u < hi; ++u) {
      const int64_t m = cols[u];
      for (int64_t c = 0; c < K; ++c)
        dst[u * K + c] = src[u * K + c] + (m < 0 ? 0.0 : w * static_cast<double>(row[m * sx + c * sc]));
    }
  }
}

// Cells of Kp lanes (off: Kp lanes): d[t] = off + e[t] (Dir = 1) or off - e[-t] (Dir = -1).
template <int Dir>
TS_INLINE void offset_cells(double* __restrict d, const double* __restrict e, const double* off, int64_t len,
                            int64_t Kp) {
  if (Kp == 1) {
    const double o = off[0];
    for (int64_t t = 0; t < len; ++t) d[t] = Dir > 0 ? o + e[t] : o - e[-t];
    return;
  }
  for (int64_t t = 0; t < len; ++t)
    for (int64_t l = 0; l < Kp; ++l) d[t * Kp + l] = Dir > 0 ? off[l] + e[t * Kp + l] : off[l] - e[-t * Kp + l];
}

// Cells of Kp lanes: d[t] = base + t * slope.
TS_INLINE void linear_cells(double* __restrict d, const double* base, const double* slope, int64_t len, int64_t Kp) {
  double k = 0.0;  // t as a double counter: int64 to double vectorises only with AVX-512DQ
  if (Kp == 1) {
    const double b = base[0], s = slope[0];
    for (int64_t t = 0; t < len; ++t, k += 1.0) d[t] = b + k * s;
    return;
  }
  for (int64_t t = 0; t < len; ++t, k += 1.0)
    for (int64_t l = 0; l < Kp; ++l) d[t * Kp + l] = base[l] + k * slope[l];
}

// The prefix sums of a border-extended row from those of the image's W columns E (W + 1 cells of
// Kp <= 16 lanes, E[0] = 0), for the borders that map every column into the image: Pe[u] = the
// prefix at extended column o + u less the prefix at column ref, u in [0, n]. The extended row
// repeats with period m: circular repeats the columns (m = W), symmetric mirrors them all
// (m = 2W), reflect all but the edge columns (m = 2W - 2); so the prefix at column p is
// floor(p / m) T_m + F(p mod m), T_m one period's sum and F the prefix of one period: E on
// [0, W], T + E[c - W] - E[c - j] on the mirrored half (c = 2W symmetric, 2W - 1 reflect).
// Replicate continues E linearly with the edge columns, as every border does for W = 1. Each cell
// is one add: the extended row is neither gathered nor summed.
TS_INLINE void extended_prefix(const double* E, double* Pe, int64_t ref, int64_t o, int64_t n, int64_t W, int64_t Kp,
                               Border b) {
  const double* T = E + W * Kp;  // the row's totals
  double Qr[16], off[16], base[16];
  if (b == Border::Replicate || W == 1) {
    const double* v0 = E + Kp;  // E[1] - E[0]: column 0
    double vw[16];              // column W - 1
    for (int64_t l = 0; l < Kp; ++l) vw[l] = T[l] - E[(W - 1) * Kp + l];
    auto Q = [&](int64_t p, int64_t l) TS_INLINE_LAMBDA {
      if (p <= 0) return static_cast<double>(p) * v0[l];
      return p <= W ? E[p * Kp + l] : T[l] + static_cast<double>(p - W) * vw[l];
    };
    for (int64_t l = 0; l < Kp; ++l) Qr[l] = Q(ref, l);
    for (int64_t u = 0; u <= n;) {
      const int64_t p = o + u;
      int64_t len = n + 1 - u;
      for (int64_t l = 0; l < Kp; ++l) base[l] = Q(p, l) - Qr[l];
      if (p < 0) {
        len = std::min(len, -p);
        linear_cells(Pe + u * Kp, base, v0, len, Kp);
      } else if (p < W) {
        len = std::min(len, W - p);
        for (int64_t l = 0; l < Kp; ++l) off[l] = -Qr[l];
        offset_cells<1>(Pe + u * Kp, E + p * Kp, off, len, Kp);
      } else {
        linear_cells(Pe + u * Kp, base, vw, len, Kp);
      }
      u += len;
    }
    return;
  }
  const int64_t m = b == Border::Wrap ? W : (b == Border::Symmetric ? 2 * W : 2 * W - 2);
  const int64_t c = b == Border::Symmetric ? 2 * W : 2 * W - 1, fwd = std::min(W, m - 1);
  double top[16];  // the mirrored half's constant: F(j) = top - E[c - j] for j > W
  for (int64_t l = 0; l < Kp; ++l) top[l] = T[l] + E[(c - W) * Kp + l];
  auto F = [&](int64_t j, int64_t l) TS_INLINE_LAMBDA { return j <= W ? E[j * Kp + l] : top[l] - E[(c - j) * Kp + l]; };
  auto floor_div = [m](int64_t p) TS_INLINE_LAMBDA { return p >= 0 ? p / m : -((m - 1 - p) / m); };
  int64_t q = floor_div(ref), j = ref - q * m;
  double Tm[16];
  for (int64_t l = 0; l < Kp; ++l) {
    Tm[l] = F(m, l);
    Qr[l] = static_cast<double>(q) * Tm[l] + F(j, l);
  }
  q = floor_div(o);
  j = o - q * m;
  for (int64_t u = 0; u <= n;) {
    double* d = Pe + u * Kp;
    int64_t len = n + 1 - u;
    if (j <= fwd) {  // E[j ..]
      len = std::min(len, fwd + 1 - j);
      for (int64_t l = 0; l < Kp; ++l) off[l] = static_cast<double>(q) * Tm[l] - Qr[l];
      offset_cells<1>(d, E + j * Kp, off, len, Kp);
    } else {  // the mirrored half: top - E[c - j ..]
      len = std::min(len, m - j);
      for (int64_t l = 0; l < Kp; ++l) off[l] = (static_cast<double>(q) * Tm[l] - Qr[l]) + top[l];
      offset_cells<-1>(d, E + (c - j) * Kp, off, len, Kp);
    }
    u += len;
    j += len;
    if (j == m) {
      j = 0;
      ++q;
    }
  }
}

// One task: channels c0 .. c0 + io.K - 1 of item n (one radius), columns [j0, j1), rows [i0, i1).
// Returns false when a row sum is not finite.
template <Simd L, typename T>
TS_INLINE bool plane_task(const LocalFilter& f, int64_t Rx, int64_t Ry, const T* x, T* out, int64_t n, int64_t c0,
                          const PlaneIo& io, int64_t j0, int64_t j1, int64_t i0, int64_t i1, PlaneScratch& s) {
  const int64_t H = f.H, W = f.W, K = io.K;
  const T* plane = x + f.at(n, c0, 0, 0);
  const double rx = f.rx(n, c0, 0, 0), ry = f.ry(n, c0, 0, 0);
  const bool norm = f.border == Border::Normalize;
  // local frame: extended column ox + u, extended row oy + r (origins keep all edges positive)
  const int64_t ox = j0 - Rx, npx = (j1 - j0) + 2 * Rx, S = j1 - j0, oy = i0 - Ry - 1;
  s.cols.resize(static_cast<size_t>(npx));
  for (int64_t u = 0; u < npx; ++u) s.cols[u] = border_index(ox + u, W, f.border);
  const int64_t ua = std::min(std::max<int64_t>(-ox, 0), npx), ub = std::max(std::min(W - ox, npx), ua);
  auto row_ptr = [&](int64_t r) TS_INLINE_LAMBDA -> const T* {
    const int64_t y = border_index(oy + r, H, f.border);
    return y < 0 ? nullptr : plane + y * io.sy;
  };
  const PlaneBox bx(rx, ry, Rx, npx, i0 - oy, f.cap_x(), f.cap_y());
  const int32_t a0 = bx.a0, a1 = bx.a1;
  const double* wx = bx.wx;
  s.inv_x.resize(static_cast<size_t>(S));
  double* il = s.inv_x.data();
  inv_lengths(bx, S, W, ox, norm, il);
  const int64_t b0 = bx.b0, b1 = bx.b1, lo = bx.lo, hi = bx.hi;
  const double w_lo = bx.w_lo, w_hi = bx.w_hi;
  const bool part_lo = bx.part_lo, part_hi = bx.part_hi;
  // Channels-last cells in vectors of VW lanes (NV of them a cell, the prefix sums padded to Kp
  // lanes) where a vector reaching past a pixel's K channels stays inside the task's own pixels:
  // the K channels are all of the pixel's, or a multiple of VW. Four lanes, or two at the
  // baseline, whose two-double registers would take four-lane cells through the stack.
  constexpr int VW = L == Simd::Scalar ? 2 : 4;
  const bool cells = K > 1 && K <= 4 * VW && (io.packed() || K % VW == 0);
  const int NV = cells ? static_cast<int>((K + VW - 1) / VW) : 0;
  const int64_t Kp = NV ? VW * NV : K;
  // Folded: a strip whose extended columns outnumber the image's (a strip as wide as the image, or
  // boxes about as wide or wider) sums the image columns only, vertically, and takes the extended
  // row's prefix sums from the image row's (zeros and normalize: 0 before, the total after;
  // the other borders: extended_prefix): the work stays W columns a row however wide the box.
  const bool fold = npx > W, clip = f.border == Border::Zero || norm;
  const int64_t vx0 = fold ? 0 : ox, vn = fold ? W : npx, va = fold ? 0 : ua, vb = fold ? W : ub;
  s.colsum.assign(static_cast<size_t>(vn * K + 4), 0.0);
  s.vrow.assign(static_cast<size_t>(vn * K + 4), 0.0);
  if (fold && !clip) s.ext.resize(static_cast<size_t>((W + 1) * Kp));  // the image row's prefix sums
  if (fold && clip)
    s.prefix.assign(static_cast<size_t>((npx + 1) * Kp), 0.0);  // [0, ua) stays 0
  else
    s.prefix.resize(static_cast<size_t>((npx + 1) * Kp));
  double* cs = s.colsum.data();
  double* vr = s.vrow.data();
  double* P = s.prefix.data();
  const int64_t* cols = s.cols.data();
  if (hi - lo + 1 <= H) {
    for (int64_t r = lo; r <= hi; ++r) update_cols<T>(cs, row_ptr(r), nullptr, vx0, va, vb, vn, cols, io);
  } else {  // more rows than the image has: each image row once, times the rows it stands for
    std::vector<int64_t> times(static_cast<size_t>(H), 0);
    for (int64_t r = lo; r <= hi; ++r) {
      const int64_t y = border_index(oy + r, H, f.border);
      if (y >= 0) ++times[y];
    }
    for (int64_t y = 0; y < H; ++y)
      if (times[y] == 1)
        update_cols<T>(cs, plane + y * io.sy, nullptr, vx0, va, vb, vn, cols, io);
      else if (times[y] > 1) {
        add_scaled<T>(vr, cs, plane + y * io.sy, static_cast<double>(times[y]), vx0, va, vb, vn, cols, io);
        std::swap(cs, vr);
      }
  }
  const bool taps2 = bx.taps2;
  double bad = 0.0;
  for (int64_t i = i0; i < i1; ++i) {
    const int64_t k = i - i0;
    if (k > 0) update_cols<T>(cs, row_ptr(hi + k), row_ptr(lo + k - 1), vx0, va, vb, vn, cols, io);
    // the vertical box sums of the extended columns
    const double* v = cs;
    if (part_lo) {
      add_scaled<T>(vr, v, row_ptr(b0 + k), w_lo, vx0, va, vb, vn, cols, io);
      v = vr;
    }
    if (part_hi) {
      add_scaled<T>(vr, v, row_ptr(b1 + k), w_hi, vx0, va, vb, vn, cols, io);
      v = vr;
    }
    // With the zero extensions (zeros, normalize) the halo's sums are 0: the prefix sums are those
    // of the image's columns, 0 before them and their total after.
    int64_t p0 = 0, pn = npx;
    if (fold && clip) {
      v += (ox + ua) * K;
      p0 = ua;
      pn = ub - ua;
    } else if (fold) {  // the image's columns: their prefix sums, extended by extended_prefix
      pn = W;
    }
    double* Pp = fold && !clip ? s.ext.data() : P + p0 * Kp;
    switch (NV) {
      case 1: prefix_cells_v<VW, 1>(v, Pp, pn, K); break;
      case 2: prefix_cells_v<VW, 2>(v, Pp, pn, K); break;
      case 3: prefix_cells_v<VW, 3>(v, Pp, pn, K); break;
      case 4: prefix_cells_v<VW, 4>(v, Pp, pn, K); break;
      default: prefix_cells<L>(v, Pp, pn, K); break;
    }
    if (fold && !clip) {
      // the cells the boxes read: [a0, a0 + S] and [a1, a1 + S] (one run where they overlap)
      if (a1 - a0 <= S + 1) {
        extended_prefix(Pp, P + a0 * Kp, ox + a0, ox + a0, a1 - a0 + S, W, Kp, f.border);
      } else {
        extended_prefix(Pp, P + a0 * Kp, ox + a0, ox + a0, S, W, Kp, f.border);
        extended_prefix(Pp, P + a1 * Kp, ox + a0, ox + a1, S, W, Kp, f.border);
      }
    } else if (p0 + pn < npx) {  // the total after the image's columns (zero extensions)
      const double* last = Pp + pn * Kp;
      if (Kp == 1)
        std::fill(P + p0 + pn + 1, P + npx + 1, last[0]);
      else
        for (int64_t u = p0 + pn + 1; u <= npx; ++u)
          for (int64_t c = 0; c < Kp; ++c) P[u * Kp + c] = last[c];
    }
    // NaN when a sum is not finite: the row's totals (folded under the other borders, the image
    // row's: extended_prefix writes only the cells the boxes read)
    const double* total = fold && !clip ? Pp + W * Kp : P + npx * Kp;
    for (int64_t c = 0; c < K; ++c) bad += total[c] - total[c];
    const double iy = bx.inv_height(k, norm, H, oy);
    T* o = out + f.at(n, c0, i, j0);
    const double* Pa = P + a1 * Kp;
    const double* Pb = P + a0 * Kp;
    if (NV) {
      auto emit = [&](auto nv) TS_INLINE_LAMBDA {
        constexpr int V = decltype(nv)::value;
        if (taps2)
          emit_cells_v<VW, V, true, T>(o, Pa, Pb, wx, il, iy, S, K, io.sx);
        else
          emit_cells_v<VW, V, false, T>(o, Pa, Pb, wx, il, iy, S, K, io.sx);
      };
      switch (NV) {
        case 1: emit(std::integral_constant<int, 1>{}); break;
        case 2: emit(std::integral_constant<int, 2>{}); break;
        case 3: emit(std::integral_constant<int, 3>{}); break;
        default: emit(std::integral_constant<int, 4>{}); break;
      }
    } else if (K == 1 && io.sx == 1) {
      if (taps2) {
        for (int64_t jj = 0; jj < S; ++jj) o[jj] = static_cast<T>((wx[0] * Pa[jj] + wx[2] * Pb[jj]) * (il[jj] * iy));
      } else {
        for (int64_t jj = 0; jj < S; ++jj)
          o[jj] = static_cast<T>(((wx[0] * Pa[jj] + wx[1] * Pa[jj + 1]) + (wx[2] * Pb[jj] + wx[3] * Pb[jj + 1])) *
                                 (il[jj] * iy));
      }
    } else if (taps2) {
      for (int64_t jj = 0; jj < S; ++jj) {
        const double sc = il[jj] * iy;
        for (int64_t c = 0; c < K; ++c) {
          const int64_t q = jj * K + c;
          o[jj * io.sx + c * io.sc] = static_cast<T>((wx[0] * Pa[q] + wx[2] * Pb[q]) * sc);
        }
      }
    } else {
      for (int64_t jj = 0; jj < S; ++jj) {
        const double sc = il[jj] * iy;
        for (int64_t c = 0; c < K; ++c) {
          const int64_t q = jj * K + c;
          o[jj * io.sx + c * io.sc] = static_cast<T>(
              ((wx[0] * Pa[q] + wx[1] * Pa[q + K]) + (wx[2] * Pb[q] + wx[3] * Pb[q + K])) * sc);
        }
      }
    }
  }
  return bad == 0.0;
}

// Channels-last with a radius per channel: the K channels of a task each with its own box. Every
// input row the task reads is split once into K planar rows of the border-extended strip (a ring
// of M rows, the rows every lane's boxes reach); then, per output row and lane, one pass over its
// planar rows moves its column sums down by its own entering and leaving rows, adds its own
// weighted edge rows and takes the prefix sum (lane_rows, lanes side by side), and one pass over the output row reads
// every lane's four cells and writes the lanes' means interleaved (lane_emit). The arithmetic of a
// lane is the contiguous route's, operation for operation, in fewer passes.
struct LaneScratch {
  std::vector<double> ring, colsum, prefix, inv_x, vals, zero;
  std::vector<int64_t> cols;
  std::vector<PlaneBox> box;
};

// Rows [r0, r1) in the local frame at output row k of every lane: what its boxes read there.
struct LaneWindow {
  int64_t lo = 0, hi = 0, M = 1;  // rows [lo + k, hi + k] at row k; a ring of M >= hi - lo + 1 rows
  explicit LaneWindow(const std::vector<PlaneBox>& box) {
    lo = INT64_MAX;
    hi = INT64_MIN;
    for (const PlaneBox& b : box) {
      lo = std::min({lo, b.lo - 1, b.b0});
      hi = std::max({hi, b.hi, b.b1});
    }
    while (M < hi - lo + 1) M *= 2;
  }
};

// Four pixels of KK = 2, 3 or 4 channels (4 KK values of T, pixel after pixel) as KK vectors of
// four pixels, one a channel, and back: two-input shuffles of four-double vectors.
template <int KK, typename T>
TS_INLINE void load_pixels4(const T* p, v4d l[KK]) {
  v4d q[KK];
  for (int k = 0; k < KK; ++k) q[k] = loadu_f64<4>(p + 4 * k);
  if constexpr (KK == 2) {
    l[0] = __builtin_shuffle(q[0], q[1], v4i64{0, 2, 4, 6});
    l[1] = __builtin_shuffle(q[0], q[1], v4i64{1, 3, 5, 7});
  } else if constexpr (KK == 3) {
    // q0 = {p0c0 p0c1 p0c2 p1c0}, q1 = {p1c1 p1c2 p2c0 p2c1}, q2 = {p2c2 p3c0 p3c1 p3c2}
    l[0] = __builtin_shuffle(__builtin_shuffle(q[0], q[1], v4i64{0, 3, 6, 0}), q[2], v4i64{0, 1, 2, 5});
    l[1] = __builtin_shuffle(__builtin_shuffle(q[0], q[1], v4i64{1, 4, 7, 0}), q[2], v4i64{0, 1, 2, 6});
    l[2] = __builtin_shuffle(__builtin_shuffle(q[0], q[1], v4i64{2, 5, 0, 0}), q[2], v4i64{0, 1, 4, 7});
  } else {
    for (int k = 0; k < 4; ++k) l[k] = q[k];
    transpose4(l[0], l[1], l[2], l[3]);
  }
}

template <int KK, typename T>
TS_INLINE void store_pixels4(T* o, const v4d l[KK]) {
  v4d q[KK];
  if constexpr (KK == 2) {
    q[0] = __builtin_shuffle(l[0], l[1], v4i64{0, 4, 1, 5});
    q[1] = __builtin_shuffle(l[0], l[1], v4i64{2, 6, 3, 7});
  } else if constexpr (KK == 3) {
    q[0] = __builtin_shuffle(__builtin_shuffle(l[0], l[1], v4i64{0, 4, 0, 1}), l[2], v4i64{0, 1, 4, 3});
    q[1] = __builtin_shuffle(__builtin_shuffle(l[0], l[1], v4i64{5, 0, 2, 6}), l[2], v4i64{0, 5, 2, 3});
    q[2] = __builtin_shuffle(__builtin_shuffle(l[0], l[1], v4i64{0, 3, 7, 0}), l[2], v4i64{6, 1, 2, 7});
  } else {
    for (int k = 0; k < 4; ++k) q[k] = l[k];
    transpose4(q[0], q[1], q[2], q[3]);
  }
  for (int k = 0; k < KK; ++k) store_v<4, T>(o + 4 * k, q[k]);
}

// Whether a row of K lanes a pixel (pixels sx apart) takes load_pixels4 / store_pixels4.
template <Simd L, typename T>
constexpr bool pixels4(int KK) {
  return L != Simd::Scalar && KK >= 2 && KK <= 4 && (std::is_same_v<T, float> || std::is_same_v<T, double>);
}

// Channels [c0, c0 + K) of row `src` (pixel u of the strip at src[(ox + u) sx + c]) into K planar
// rows of ld doubles (zeros for a null row).
template <Simd L, typename T>
TS_INLINE void split_row(double* __restrict dst, int64_t ld, const T* src, int64_t ox, int64_t ua, int64_t ub,
                         int64_t npx, const int64_t* cols, int64_t K, int64_t sx) {
  if (!src) {
    for (int64_t c = 0; c < K; ++c) std::fill(dst + c * ld, dst + c * ld + npx, 0.0);
    return;
  }
  auto lanes = [&](auto kk) TS_INLINE_LAMBDA {
    constexpr int KK = decltype(kk)::value;  // K known at compile time (0: not)
    const int64_t k = KK ? KK : K;
    int64_t u = ua;
    if constexpr (pixels4<L, T>(KK)) {
      if (sx == KK)
        for (; u + 4 <= ub; u += 4) {
          v4d l[KK];
          load_pixels4<KK, T>(src + (ox + u) * KK, l);
          for (int c = 0; c < KK; ++c) storeu<4>(dst + c * ld + u, l[c]);
        }
    }
    for (; u < ub; ++u) {
      const T* p = src + (ox + u) * sx;
      for (int64_t c = 0; c < k; ++c) dst[c * ld + u] = static_cast<double>(p[c]);
    }
  };
  switch (K) {
    case 2: lanes(std::integral_constant<int, 2>{}); break;
    case 3: lanes(std::integral_constant<int, 3>{}); break;
    case 4: lanes(std::integral_constant<int, 4>{}); break;
    default: lanes(std::integral_constant<int, 0>{}); break;
  }
  for (const auto& [lo, hi] : {std::pair<int64_t, int64_t>{0, ua}, std::pair<int64_t, int64_t>{ub, npx}})
    for (int64_t u = lo; u < hi; ++u)
      for (int64_t c = 0; c < K; ++c) dst[c * ld + u] = cols[u] < 0 ? 0.0 : static_cast<double>(src[cols[u] * sx + c]);
}

// G lanes' vertical box sums of an output row and their prefix sums along the row, in one pass
// with the lanes' carry chains interleaved: lane g's cs[g] += a[g] - b[g] (the rows entering and
// leaving), v = cs[g] + wl[g] el[g] + wh[g] eh[g] (its edge rows), and P[g][0] = 0,
// P[g][u + 1] = P[g][u] + v[u] by prefix_row's vectors (four lanes, or two at the baseline) and
// carry. A row or term a lane lacks is a row of zeros (with weight 0): the same values.
template <Simd L, int G>
TS_INLINE void lane_rows(double* const* cs, const double* const* a, const double* const* b, const double* const* el,
                         const double* wl, const double* const* eh, const double* wh, double* const* P, int64_t n) {
  constexpr int VW = L == Simd::Scalar ? 2 : 4;
  typedef vec<double, VW> vd;
  typedef vec<int64_t, VW> vi;
  const vd z = {};
  vd carry[G];
  for (int g = 0; g < G; ++g) {
    P[g][0] = 0.0;
    carry[g] = z;
  }
  int64_t u = 0;
  for (; u + VW <= n; u += VW)
    for (int g = 0; g < G; ++g) {
      vd c = loadu<VW>(cs[g] + u) + (loadu<VW>(a[g] + u) - loadu<VW>(b[g] + u));
      storeu<VW>(cs[g] + u, c);
      vd v = (c + wl[g] * loadu<VW>(el[g] + u)) + wh[g] * loadu<VW>(eh[g] + u);
      if constexpr (VW == 2) {
        v += __builtin_shuffle(v, z, vi{2, 0});
        storeu<2>(P[g] + u + 1, v + carry[g]);
        carry[g] += __builtin_shuffle(v, vi{1, 1});
      } else {
        v += __builtin_shuffle(v, z, vi{4, 0, 1, 2});
        v += __builtin_shuffle(v, z, vi{4, 5, 0, 1});
        storeu<4>(P[g] + u + 1, v + carry[g]);
        carry[g] += __builtin_shuffle(v, vi{3, 3, 3, 3});
      }
    }
  for (int g = 0; g < G; ++g) {
    double run = carry[g][0];
    for (int64_t t = u; t < n; ++t) {
      const double c = cs[g][t] + (a[g][t] - b[g][t]);
      cs[g][t] = c;
      run += (c + wl[g] * el[g][t]) + wh[g] * eh[g][t];
      P[g][t + 1] = run;
    }
  }
}

// Box means of one lane at columns jj .. jj + 3 (mean1: at jj) from its prefix sums P (the
// arithmetic of plane_task's contiguous rows).
TS_INLINE v4d lane_mean4(const double* P, const PlaneBox& bx, const double* il, double iy, int64_t jj) {
  const double* Pa = P + bx.a1 + jj;
  const double* Pb = P + bx.a0 + jj;
  const v4d sc = loadu<4>(il + jj) * iy;
  if (bx.taps2) return (bx.wx[0] * loadu<4>(Pa) + bx.wx[2] * loadu<4>(Pb)) * sc;
  return ((bx.wx[0] * loadu<4>(Pa) + bx.wx[1] * loadu<4>(Pa + 1)) +
          (bx.wx[2] * loadu<4>(Pb) + bx.wx[3] * loadu<4>(Pb + 1))) *
         sc;
}
TS_INLINE double lane_mean1(const double* P, const PlaneBox& bx, const double* il, double iy, int64_t jj) {
  const double* Pa = P + bx.a1 + jj;
  const double* Pb = P + bx.a0 + jj;
  if (bx.taps2) return (bx.wx[0] * Pa[0] + bx.wx[2] * Pb[0]) * (il[jj] * iy);
  return ((bx.wx[0] * Pa[0] + bx.wx[1] * Pa[1]) + (bx.wx[2] * Pb[0] + bx.wx[3] * Pb[1])) * (il[jj] * iy);
}

// An output row of a lanes task: lane c's means (its prefix sums at P + c pld, 1 / widths at
// il + c S, 1 / height iy[c]) at o[jj sx + c]; four pixels at a time with the lanes interleaved in
// registers where store_pixels4 applies, else lane by lane.
template <Simd L, typename T>
TS_INLINE void lane_emit(T* o, const double* P, int64_t pld, const PlaneBox* box, const double* il, const double* iy,
                         int64_t S, int64_t K, int64_t sx) {
  auto lanes = [&](auto kk) TS_INLINE_LAMBDA {
    constexpr int KK = decltype(kk)::value;
    int64_t j4 = 0;
    if constexpr (pixels4<L, T>(KK)) {
      if (sx == KK)
        for (; j4 + 4 <= S; j4 += 4) {
          v4d r[KK];
          for (int c = 0; c < KK; ++c) r[c] = lane_mean4(P + c * pld, box[c], il + c * S, iy[c], j4);
          store_pixels4<KK, T>(o + j4 * KK, r);
        }
    }
    for (int64_t c = 0; c < K; ++c) {
      const double* Pc = P + c * pld;
      const double* ilc = il + c * S;
      for (int64_t jj = j4; jj < S; ++jj) o[jj * sx + c] = static_cast<T>(lane_mean1(Pc, box[c], ilc, iy[c], jj));
    }
  };
  switch (K) {
    case 2: lanes(std::integral_constant<int, 2>{}); break;
    case 3: lanes(std::integral_constant<int, 3>{}); break;
    case 4: lanes(std::integral_constant<int, 4>{}); break;
    default: lanes(std::integral_constant<int, 0>{}); break;
  }
}

// One task of channels-last channels c0 .. c0 + io.K - 1 of item n, each with its own radius,
// columns [j0, j1), rows [i0, i1). Returns false when a row sum is not finite.
template <Simd L, typename T>
TS_INLINE bool lanes_task(const LocalFilter& f, int64_t Rx, int64_t Ry, const T* x, T* out, int64_t n, int64_t c0,
                          const PlaneIo& io, int64_t j0, int64_t j1, int64_t i0, int64_t i1, LaneScratch& s) {
  const int64_t H = f.H, W = f.W, K = io.K, sx = io.sx;
  const T* plane = x + f.at(n, c0, 0, 0);  // channel c0 + c of pixel (i, j) at plane[i sy + j sx + c]
  const bool norm = f.border == Border::Normalize;
  const int64_t ox = j0 - Rx, npx = (j1 - j0) + 2 * Rx, S = j1 - j0, oy = i0 - Ry - 1;
  s.cols.resize(static_cast<size_t>(npx));
  for (int64_t u = 0; u < npx; ++u) s.cols[u] = border_index(ox + u, W, f.border);
  const int64_t ua = std::min(std::max<int64_t>(-ox, 0), npx), ub = std::max(std::min(W - ox, npx), ua);
  const int64_t* cols = s.cols.data();
  s.box.resize(static_cast<size_t>(K));
  s.inv_x.resize(static_cast<size_t>(K * S));
  for (int64_t c = 0; c < K; ++c) {
    s.box[c] = PlaneBox(f.rx(n, c0 + c, 0, 0), f.ry(n, c0 + c, 0, 0), Rx, npx, i0 - oy, f.cap_x(), f.cap_y());
    inv_lengths(s.box[c], S, W, ox, norm, s.inv_x.data() + c * S);
  }
  const LaneWindow win(s.box);
  const int64_t ld = (npx + 7) / 8 * 8, mask = win.M - 1;  // a planar row; ring slot of row r: r & mask
  double* ring = (s.ring.resize(static_cast<size_t>(win.M * K * ld)), s.ring.data());
  auto slot = [&](int64_t r, int64_t c) TS_INLINE_LAMBDA { return ring + ((r & mask) * K + c) * ld; };
  int64_t loaded = win.lo;  // rows [win.lo, loaded) are in the ring
  auto load_to = [&](int64_t r1) TS_INLINE_LAMBDA {
    for (; loaded < r1; ++loaded) {
      const int64_t y = border_index(oy + loaded, H, f.border);
      split_row<L, T>(slot(loaded, 0), ld, y < 0 ? nullptr : plane + y * io.sy, ox, ua, ub, npx, cols, K, sx);
    }
  };
  s.colsum.assign(static_cast<size_t>(K * ld), 0.0);
  const int64_t pld = ld + 8;  // a lane's prefix sums: npx + 1 values
  s.prefix.resize(static_cast<size_t>(K * pld));
  s.vals.resize(static_cast<size_t>(K));
  s.zero.assign(static_cast<size_t>(ld), 0.0);
  const double* zero = s.zero.data();
  double* P = s.prefix.data();
  double* iy = s.vals.data();
  load_to(win.hi + 1);
  for (int64_t c = 0; c < K; ++c) {
    double* cs = s.colsum.data() + c * ld;
    for (int64_t r = s.box[c].lo; r <= s.box[c].hi; ++r) {
      const double* a = slot(r, c);
      for (int64_t u = 0; u < npx; ++u) cs[u] += a[u];
    }
  }
  double bad = 0.0;
  for (int64_t i = i0; i < i1; ++i) {
    const int64_t k = i - i0;
    load_to(win.hi + k + 1);
    for (int64_t g0 = 0; g0 < K; g0 += 4) {
      const int G = static_cast<int>(std::min<int64_t>(4, K - g0));
      double* cs[4];
      double* Pg[4];
      const double *a[4], *b[4], *el[4], *eh[4];
      double wl[4], wh[4];
      for (int g = 0; g < G; ++g) {
        const int64_t c = g0 + g;
        const PlaneBox& bx = s.box[c];
        cs[g] = s.colsum.data() + c * ld;
        Pg[g] = P + c * pld;
        a[g] = k > 0 ? slot(bx.hi + k, c) : zero;
        b[g] = k > 0 ? slot(bx.lo + k - 1, c) : zero;
        el[g] = bx.part_lo ? slot(bx.b0 + k, c) : zero;
        eh[g] = bx.part_hi ? slot(bx.b1 + k, c) : zero;
        wl[g] = bx.part_lo ? bx.w_lo : 0.0;
        wh[g] = bx.part_hi ? bx.w_hi : 0.0;
        iy[c] = bx.inv_height(k, norm, H, oy);
      }
      switch (G) {
        case 1: lane_rows<L, 1>(cs, a, b, el, wl, eh, wh, Pg, npx); break;
        case 2: lane_rows<L, 2>(cs, a, b, el, wl, eh, wh, Pg, npx); break;
        case 3: lane_rows<L, 3>(cs, a, b, el, wl, eh, wh, Pg, npx); break;
        default: lane_rows<L, 4>(cs, a, b, el, wl, eh, wh, Pg, npx); break;
      }
      for (int g = 0; g < G; ++g) bad += Pg[g][npx] - Pg[g][npx];  // NaN when a sum is not finite
    }
    lane_emit<L, T>(out + f.at(n, c0, i, j0), P, pld, s.box.data(), s.inv_x.data(), iy, S, K, sx);
  }
  return bad == 0.0;
}

template <typename T>
struct PlaneTask {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    return plane_task<L, T>(std::forward<A>(a)...);
  }
};

template <typename T>
struct LanesTask {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    return lanes_task<L, T>(std::forward<A>(a)...);
  }
};

constexpr int64_t kMaxGroup = 16;  // channels a channels-last task runs together
constexpr int64_t kLaneRing = 256 << 10;     // bytes of a lanes_task's ring, where the strip allows
constexpr int64_t kMaxLaneRing = 4 << 20;    // larger rings (tall boxes) take one plane per task

// The bands a plane is cut into, each of ceil(H / count) rows: at least `fewest` (bands of at most
// B rows), more where threads would otherwise idle. A task costs its first rows (up to 2 Ry + 1
// rows summed, about a third of an output row each) and its output rows, and tasks run in
// ceil(tasks / threads) rounds; the count wins whose modelled time over the ideal, summed over 1,
// 2, 4 and 8 threads, is least. Not at the actual thread count: a band's sums start at its first
// row, so its boundaries (and the bits of the result) must not depend on the threads. Wide boxes
// give few strips, and one band a plane leaves threads idle when the planes do not divide among
// them (three planes on two threads: 1.5x).
int64_t plane_bands(int64_t columns, int64_t H, int64_t fewest, int64_t Ry) {
  const double first = static_cast<double>(std::min(2 * Ry + 1, H)) / 3.0;
  const double work = static_cast<double>(columns) * static_cast<double>(H);
  int64_t best = fewest;
  double best_cost = std::numeric_limits<double>::infinity();
  for (int64_t nb = fewest; nb <= std::min(4 * fewest, H); ++nb) {
    double cost = 0.0;
    for (const int64_t threads : {1, 2, 4, 8}) {
      const int64_t rounds = (columns * nb + threads - 1) / threads;
      const double task = first + static_cast<double>((H + nb - 1) / nb);
      cost += static_cast<double>(rounds) * task * static_cast<double>(threads) / work;
    }
    if (cost < best_cost) {
      best_cost = cost;
      best = nb;
    }
  }
  return best;
}

}  // namespace

bool plane_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out) {
  const int64_t Rx = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(std::min(f.rx.max, f.cap_x()))));
  const int64_t Ry = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(std::min(f.ry.max, f.cap_y()))));
  // bands long enough that the first rows of a band (2 Ry + 1 rows summed) cost little
  const int64_t B = std::max<int64_t>(256, 16 * Ry);
  // Channels-last: groups of up to kMaxGroup adjacent channels per task, their strip rows read as
  // one run; with one radius for all channels in cells of K lanes (plane_task), with a radius per
  // channel split into planar rows (lanes_task) while its ring of rows stays small enough;
  // otherwise one plane per task (channels-last: its pixels C apart).
  PlaneIo io;
  io.sy = f.sh;
  io.sx = f.sw;
  io.sc = f.sc;
  const bool cl = f.sw != 1 && f.sc == 1, shared = f.rx.s1 == 0 && f.ry.s1 == 0;
  const int64_t K = std::min(f.C, kMaxGroup);
  int64_t M = 1;  // the lanes' ring: every row their boxes reach, local rows [0, 2 Ry + 1]
  while (M < 2 * Ry + 2) M *= 2;
  const int64_t lane_col = M * K * static_cast<int64_t>(sizeof(double));  // ring bytes per column
  const bool lanes = cl && !shared && lane_col * (128 + 2 * Rx) <= kMaxLaneRing;
  io.K = cl && (shared || lanes) ? K : 1;
  const int64_t groups = (f.C + io.K - 1) / io.K;
  // strips of about 512 cells of K lanes (at least 128 columns): the buffers stay in L2; the
  // lanes' ring within kLaneRing where it can
  int64_t strip = io.K == 1 ? kPlaneStrip : std::max<int64_t>(128, kPlaneStrip / std::min<int64_t>(io.K, 4));
  if (lanes) strip = std::min(kPlaneStrip, std::max<int64_t>(128, kLaneRing / lane_col - 2 * Rx));
  // Strips of at least 2048 cells (their buffers still fit L2; narrower strips measured 25-40 %
  // slower for r = 0.5 .. 64.5 at 2048 x 2048, their halos and first rows repeated), and for wide
  // boxes at least 8 Rx columns, so that the 2 Rx columns of halo add at most a quarter to a
  // strip's vertical sums; a strip as wide as the image folds its halo onto it.
  if (!lanes) strip = std::min(f.W, std::max({strip, 8 * Rx, kWideStrip / std::min<int64_t>(io.K, 4)}));
  const int64_t strips = (f.W + strip - 1) / strip;
  const int64_t bands = plane_bands(f.N * groups * strips, f.H, (f.H + B - 1) / B, Ry);
  const int64_t rows = (f.H + bands - 1) / bands;  // a band's rows (B at most)
  const int64_t per_group = strips * bands, tasks = f.N * groups * per_group;
  const Simd level = kernel_level();
  std::atomic<bool> finite{true};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "box_filter_plane", [&] {
    const scalar_t* xp = x.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, tasks, 1, [&](int64_t t0, int64_t t1) {
      PlaneScratch s;
      LaneScratch ls;
      for (int64_t t = t0; t < t1 && finite; ++t) {
        const int64_t g = t / per_group, st = (t / bands) % strips, bd = t % bands;
        const int64_t n = g / groups, c0 = (g % groups) * io.K;
        PlaneIo tio = io;
        tio.K = std::min(io.K, f.C - c0);
        const int64_t j0 = st * strip, j1 = std::min(f.W, j0 + strip);
        const int64_t i0 = bd * rows, i1 = std::min(f.H, i0 + rows);
        const bool ok = lanes && tio.K > 1
                            ? dispatch<LanesTask<scalar_t>>(level, f, Rx, Ry, xp, op, n, c0, tio, j0, j1, i0, i1, ls)
                            : dispatch<PlaneTask<scalar_t>>(level, f, Rx, Ry, xp, op, n, c0, tio, j0, j1, i0, i1, s);
        if (!ok) finite = false;
      }
    });
  });
  return finite;
}

}  // namespace cpu
}  // namespace torchsat
