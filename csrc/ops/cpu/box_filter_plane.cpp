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
#include <vector>

#include "ops/cpu/box_common.h"
#include "ops/cpu/box_filter_local.h"
#include "ops/cpu/simd.h"

namespace torchsat {
namespace cpu {

namespace {

constexpr int64_t kPlaneStrip = 512;  // columns per task

struct PlaneScratch {
  std::vector<double> colsum, vrow, prefix, inv_x;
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
// in registers where the cells are not vectorised, see prefix_cells4).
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

// The same with NV vectors of four lanes per cell: cell u of v (K lanes, read four at a time, so
// v needs 3 values of slack at its end) into cell u of P padded to 4 NV lanes. Two chains, over
// the two halves of the row, run interleaved; the second half then adds the first half's total.
template <int NV>
TS_INLINE void prefix_cells4(const double* v, double* P, int64_t n, int64_t K) {
  constexpr int64_t Kp = 4 * NV;
  const v4d z = {};
  v4d a0[NV], a1[NV];
  for (int q = 0; q < NV; ++q) {
    a0[q] = a1[q] = z;
    storeu<4>(P + 4 * q, z);
  }
  const int64_t h = n / 2;
  for (int64_t u = 0; u < h; ++u)
    for (int q = 0; q < NV; ++q) {
      a0[q] += loadu<4>(v + u * K + 4 * q);
      a1[q] += loadu<4>(v + (h + u) * K + 4 * q);
      storeu<4>(P + (u + 1) * Kp + 4 * q, a0[q]);
      storeu<4>(P + (h + u + 1) * Kp + 4 * q, a1[q]);
    }
  if (n % 2)
    for (int q = 0; q < NV; ++q) {
      a1[q] += loadu<4>(v + (n - 1) * K + 4 * q);
      storeu<4>(P + n * Kp + 4 * q, a1[q]);
    }
  for (int64_t u = h + 1; u <= n; ++u)
    for (int q = 0; q < NV; ++q) storeu<4>(P + u * Kp + 4 * q, loadu<4>(P + u * Kp + 4 * q) + a0[q]);
}

// Four lanes of an output cell (float and double as one vector store).
template <typename T>
TS_INLINE void store4(T* o, v4d r) {
  if constexpr (std::is_same_v<T, double>) {
    storeu<4>(o, r);
  } else if constexpr (std::is_same_v<T, float>) {
    storeu<4>(o, __builtin_convertvector(r, v4f));
  } else {
    for (int l = 0; l < 4; ++l) o[l] = static_cast<T>(r[l]);
  }
}

// One output row of a channels-last task from the prefix sums P (cells of Kp lanes): pixel jj's
// lanes [4 q, 4 q + 4) at o + jj sx + 4 q. A vector may reach past the K channels into the next
// pixel's, which that pixel then overwrites; the strip's last pixel is written lane by lane.
template <int NV, bool Taps2, typename T>
TS_INLINE void emit_cells4(T* o, const double* Pa, const double* Pb, const double* wx, const double* il, double iy,
                           int64_t S, int64_t K, int64_t sx) {
  constexpr int64_t Kp = 4 * NV;
  for (int64_t jj = 0; jj < S; ++jj) {
    const double sc = il[jj] * iy;
    for (int q = 0; q < NV; ++q) {
      const int64_t p = jj * Kp + 4 * q;
      v4d r = wx[0] * loadu<4>(Pa + p) + wx[2] * loadu<4>(Pb + p);
      if constexpr (!Taps2) r += wx[1] * loadu<4>(Pa + p + Kp) + wx[3] * loadu<4>(Pb + p + Kp);
      r *= sc;
      if (jj + 1 < S || 4 * q + 4 <= K) {
        store4<T>(o + jj * sx + 4 * q, r);
      } else {
        for (int64_t l = 0; l < K - 4 * q; ++l) o[jj * sx + 4 * q + l] = static_cast<T>(r[l]);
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

// One task: channels c0 .. c0 + io.K - 1 of item n (one radius), columns [j0, j1), rows [i0, i1).
// Returns false when a row sum is not finite.
template <Simd L, typename T>
TS_INLINE bool plane_task(const LocalFilter& f, int64_t Rx, int64_t Ry, const T* x, T* out, int64_t n, int64_t c0,
                          const PlaneIo& io, int64_t j0, int64_t j1, int64_t i0, int64_t i1, PlaneScratch& s) {
  const int64_t H = f.H, W = f.W, K = io.K;
  const T* plane = x + f.at(n, c0, 0, 0);
  const double rx = f.rx(n, c0, 0, 0), ry = f.ry(n, c0, 0, 0);
  const double dx = pixel_half(rx), dy = pixel_half(ry);  // r < 0.5: the pixel itself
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
  // columns: the four prefix cells of column 0 (column jj reads them shifted by jj), 1 / Lx
  const double x0 = static_cast<double>(Rx) + 0.5 - dx, x1 = static_cast<double>(Rx) + 0.5 + dx;
  int32_t a0, a1;
  double wx[4];
  axis_cell_weights(x0, x1, static_cast<int32_t>(npx), a0, a1, wx[0], wx[1], wx[2], wx[3]);
  s.inv_x.resize(static_cast<size_t>(S));
  double* il = s.inv_x.data();
  for (int64_t jj = 0; jj < S; ++jj) {
    const double xa = x0 + static_cast<double>(jj), xb = x1 + static_cast<double>(jj);
    il[jj] = 1.0 / (norm ? std::min(xb, static_cast<double>(W - ox)) - std::max(xa, static_cast<double>(-ox)) : xb - xa);
  }
  // rows of output row i0: cells b0, b1 and the fractions of the edge rows; rows [lo, hi] count fully
  const double y0 = static_cast<double>(i0 - oy) + 0.5 - dy, y1 = static_cast<double>(i0 - oy) + 0.5 + dy;
  const int64_t b0 = static_cast<int64_t>(y0), b1 = static_cast<int64_t>(y1);
  const double f0 = y0 - static_cast<double>(b0), f1 = y1 - static_cast<double>(b1);
  const bool same = b0 == b1;
  const double w_lo = same ? y1 - y0 : 1.0 - f0, w_hi = same ? 0.0 : f1;  // weights of rows b0, b1
  const bool part_lo = same || f0 > 0.0, part_hi = w_hi != 0.0;
  const int64_t lo = same ? b1 : (part_lo ? b0 + 1 : b0), hi = same ? b1 - 1 : b1 - 1;  // may be empty
  // Channels-last cells in vectors of four lanes (NV of them a cell, the prefix sums padded to Kp
  // lanes) where a vector reaching past a pixel's K channels stays inside the task's own pixels:
  // the K channels are all of the pixel's, or a multiple of four. Not at the baseline, whose
  // two-double registers would take four-lane cells through the stack (its chains measure faster).
  const bool cells4 = L != Simd::Scalar && K > 1 && K <= 16 && (io.packed() || K % 4 == 0);
  const int NV = cells4 ? static_cast<int>((K + 3) / 4) : 0;
  const int64_t Kp = NV ? 4 * NV : K;
  s.colsum.assign(static_cast<size_t>(npx * K + 4), 0.0);
  s.vrow.assign(static_cast<size_t>(npx * K + 4), 0.0);
  s.prefix.resize(static_cast<size_t>((npx + 1) * Kp));
  double* cs = s.colsum.data();
  double* vr = s.vrow.data();
  double* P = s.prefix.data();
  const int64_t* cols = s.cols.data();
  for (int64_t r = lo; r <= hi; ++r) update_cols<T>(cs, row_ptr(r), nullptr, ox, ua, ub, npx, cols, io);
  const bool taps2 = wx[1] == 0.0 && wx[3] == 0.0;
  double bad = 0.0;
  for (int64_t i = i0; i < i1; ++i) {
    const int64_t k = i - i0;
    if (k > 0) update_cols<T>(cs, row_ptr(hi + k), row_ptr(lo + k - 1), ox, ua, ub, npx, cols, io);
    // the vertical box sums of the extended columns
    const double* v = cs;
    if (part_lo) {
      add_scaled<T>(vr, v, row_ptr(b0 + k), w_lo, ox, ua, ub, npx, cols, io);
      v = vr;
    }
    if (part_hi) {
      add_scaled<T>(vr, v, row_ptr(b1 + k), w_hi, ox, ua, ub, npx, cols, io);
      v = vr;
    }
    switch (NV) {
      case 1: prefix_cells4<1>(v, P, npx, K); break;
      case 2: prefix_cells4<2>(v, P, npx, K); break;
      case 3: prefix_cells4<3>(v, P, npx, K); break;
      case 4: prefix_cells4<4>(v, P, npx, K); break;
      default: prefix_cells<L>(v, P, npx, K); break;
    }
    for (int64_t c = 0; c < K; ++c) bad += P[npx * Kp + c] - P[npx * Kp + c];  // NaN when a sum is not finite
    const double ya = y0 + static_cast<double>(k), yb = y1 + static_cast<double>(k);
    const double ly = norm ? std::min(yb, static_cast<double>(H - oy)) - std::max(ya, static_cast<double>(-oy)) : yb - ya;
    const double iy = 1.0 / ly;
    T* o = out + f.at(n, c0, i, j0);
    const double* Pa = P + a1 * Kp;
    const double* Pb = P + a0 * Kp;
    if (NV) {
      auto emit = [&](auto nv) TS_INLINE_LAMBDA {
        constexpr int V = decltype(nv)::value;
        if (taps2)
          emit_cells4<V, true, T>(o, Pa, Pb, wx, il, iy, S, K, io.sx);
        else
          emit_cells4<V, false, T>(o, Pa, Pb, wx, il, iy, S, K, io.sx);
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

template <typename T>
struct PlaneTask {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    return plane_task<L, T>(std::forward<A>(a)...);
  }
};

constexpr int64_t kMaxGroup = 16;  // channels a channels-last task runs together

}  // namespace

bool plane_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out) {
  const int64_t Rx = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(f.rx.max)));
  const int64_t Ry = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(f.ry.max)));
  // bands long enough that the first rows of a band (2 Ry + 1 rows summed) cost little
  const int64_t B = std::max<int64_t>(256, 16 * Ry);
  // Channels-last with one radius for all channels: groups of up to kMaxGroup adjacent channels
  // per task, their strip rows read as one run; otherwise one plane per task (channels-last:
  // its pixels C apart).
  PlaneIo io;
  io.sy = f.sh;
  io.sx = f.sw;
  io.sc = f.sc;
  const bool group = f.sw != 1 && f.sc == 1 && f.rx.s1 == 0 && f.ry.s1 == 0;
  io.K = group ? std::min(f.C, kMaxGroup) : 1;
  const int64_t groups = (f.C + io.K - 1) / io.K;
  // strips of about 512 cells of K lanes (at least 128 columns): the buffers stay in L2
  const int64_t strip = io.K == 1 ? kPlaneStrip : std::max<int64_t>(128, kPlaneStrip / std::min<int64_t>(io.K, 4));
  const int64_t strips = (f.W + strip - 1) / strip, bands = (f.H + B - 1) / B;
  const int64_t per_group = strips * bands, tasks = f.N * groups * per_group;
  const Simd level = kernel_level();
  std::atomic<bool> finite{true};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "box_filter_plane", [&] {
    const scalar_t* xp = x.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, tasks, 1, [&](int64_t t0, int64_t t1) {
      PlaneScratch s;
      for (int64_t t = t0; t < t1 && finite; ++t) {
        const int64_t g = t / per_group, st = (t / bands) % strips, bd = t % bands;
        const int64_t n = g / groups, c0 = (g % groups) * io.K;
        PlaneIo tio = io;
        tio.K = std::min(io.K, f.C - c0);
        const int64_t j0 = st * strip, j1 = std::min(f.W, j0 + strip);
        const int64_t i0 = bd * B, i1 = std::min(f.H, i0 + B);
        if (!dispatch<PlaneTask<scalar_t>>(level, f, Rx, Ry, xp, op, n, c0, tio, j0, j1, i0, i1, s)) finite = false;
      }
    });
  });
  return finite;
}

}  // namespace cpu
}  // namespace torchsat
