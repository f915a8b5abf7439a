// CPU kernels of torchsat::box_filter, torchsat::_box_filter_with_derivs and torchsat::_box_filter_backward.
//
// Radii up to 128 with finite inputs and the default float64 tables take the strip-local tables
// of box_filter_local.h (forward and backward): no image-sized table is written. Otherwise:
//
// Forward: a float64 SAT of every plane (sat_planes), then every pixel's box mean read from it
// through the exact box functionals of box_common.h.
// - Radius constant over a plane: the y-part of a box is combined once per row
//   (R = sum_b wy_b T[iy_b, :], a vector loop), rows are visited along chains so that each table
//   row pair is read once, and interior columns share one shifted set of x-terms (a vector loop).
// - Per-pixel radius: boxes inside the image take the 16-read InteriorBox path, the others the
//   general border-aware path.
//
// Non-finite inputs stay local: a non-finite plane total reveals them (no extra pass otherwise);
// then the finite values are summed with those zeroed, and NaN, +Inf and -Inf are counted in
// tables of their own; a box that overlaps a NaN (or both infinities) is NaN, one that overlaps
// only +Inf (-Inf) is +Inf (-Inf), exactly what direct summation gives.
//
// Backward: the image gradient is linear in the output gradient alone. The adjoint of each box
// lookup scatters +-g/area onto the box's table corners (each plane owned by one task, so the
// result is deterministic), and the adjoint of sat, a reverse SAT, turns that into the image
// gradient: O(1) per pixel whatever the box size. Radius gradients are the exact derivatives of
// the bilinear table lookups. Per-pixel boxes beyond the rings under the zero extensions scatter
// into one table of channel cells instead (table_filter_backward), its rows owned by tasks.
#include <ATen/Dispatch.h>
#include <ATen/ExpandUtils.h>
#include <ATen/Parallel.h>
#include <ATen/TensorOperators.h>
#include <torch/library.h>

#include <atomic>
#include <limits>
#include <tuple>
#include <type_traits>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/cpu/box_common.h"
#include "ops/cpu/box_filter_local.h"
#include "ops/cpu/simd.h"
#include "ops/cpu/sat_kernel.h"
#include "ops/cpu/vec.h"

namespace torchsat {
namespace cpu {

namespace {

// Overlaps smaller than this (in pixel^2) do not count as covering a non-finite pixel.
constexpr double kCoverEps = 1e-9;

struct FilterArgs {
  at::Tensor x;       // (N, C, H, W)
  at::Tensor ry, rx;  // float64 (or contiguous float32 before to_double), expanded to (N, C, H, W)
  int64_t N = 0, C = 0, H = 0, W = 0;
  double ry_max = 0.0, rx_max = 0.0;
  bool per_plane = false;  // radii constant over each plane

  // The image-sized-table paths read float64 radii: converts float32 ones (before the expansion,
  // so that a shared map is not copied per channel).
  void to_double() {
    const bool same = rx.data_ptr() == ry.data_ptr() && rx.strides() == ry.strides();
    auto convert = [](const at::Tensor& r) {
      return r.scalar_type() == at::kDouble ? r : unexpanded(r).to(at::kDouble).expand(r.sizes());
    };
    ry = convert(ry);
    rx = same ? ry : convert(rx);
  }
};

FilterArgs check_filter_args(const at::Tensor& input, const at::Tensor& radius_y, const at::Tensor& radius_x,
                             const char* fn) {
  check_filter_shapes(input, radius_y, radius_x, fn);
  FilterArgs a;
  a.x = to4d(input);
  a.N = a.x.size(0);
  a.C = a.x.size(1);
  a.H = a.x.size(2);
  a.W = a.x.size(3);
  // The same tensor for both axes (an isotropic radius) is converted and checked once.
  // Contiguous float32 radii stay float32: the local tables read them as they are.
  const at::Tensor ry = checked_nonnegative(radius_y, fn, "radius_y", &a.ry_max, true);
  a.rx_max = a.ry_max;
  const at::Tensor rx =
      radius_x.is_same(radius_y) ? ry : checked_nonnegative(radius_x, fn, "radius_x", &a.rx_max, true);
  a.ry = to4d(ry.expand(input.sizes()));
  a.rx = to4d(rx.expand(input.sizes()));
  a.per_plane = a.ry.stride(2) == 0 && a.ry.stride(3) == 0 && a.rx.stride(2) == 0 && a.rx.stride(3) == 0;
  return a;
}

// Under normalize, a box reaching past both ends of an axis from every pixel (r >= n) averages the
// whole axis, as the box of r = n does: per-plane radii beyond the image are clipped to its size,
// which keeps them on the per-plane sums (whose extended rows and columns grow with the radius).
void clip_plane_radii(FilterArgs& a) {
  for (auto [r, mx, n] : {std::tuple<at::Tensor*, double*, int64_t>{&a.ry, &a.ry_max, a.H},
                          std::tuple<at::Tensor*, double*, int64_t>{&a.rx, &a.rx_max, a.W}}) {
    const double nd = static_cast<double>(n);
    if (*mx <= nd) continue;
    *r = unexpanded(*r).clamp_max(nd).expand(r->sizes());
    *mx = nd;
  }
}

// A strided (N, C, H, W) float64 view, indexed without going through at::Tensor.
struct View4 {
  const double* p;
  int64_t s0, s1, s2, s3;
  explicit View4(const at::Tensor& t)
      : p(t.const_data_ptr<double>()), s0(t.stride(0)), s1(t.stride(1)), s2(t.stride(2)), s3(t.stride(3)) {}
  inline double operator()(int64_t n, int64_t c, int64_t i, int64_t j) const {
    return p[n * s0 + c * s1 + i * s2 + j * s3];
  }
};

// The radii and shape of a filter for the strip-local tables of box_filter_local.h.
LocalFilter local_filter(const FilterArgs& a, Border border) {
  LocalFilter f;
  f.N = a.N;
  f.C = a.C;
  f.H = a.H;
  f.W = a.W;
  f.sn = a.C * a.H * a.W;  // contiguous until set_layout
  f.sc = a.H * a.W;
  f.sh = a.W;
  f.sw = 1;
  f.border = border;
  f.per_plane = a.per_plane;
  f.level = kernel_level();
  for (auto [m, r, mx] : {std::tuple<RadiusMap*, const at::Tensor*, double>{&f.ry, &a.ry, a.ry_max},
                          std::tuple<RadiusMap*, const at::Tensor*, double>{&f.rx, &a.rx, a.rx_max}}) {
    m->f32 = r->scalar_type() == at::kFloat;
    m->p = r->const_data_ptr();
    m->s0 = r->stride(0);
    m->s1 = r->stride(1);
    m->s2 = r->stride(2);
    m->s3 = r->stride(3);
    m->max = mx;
  }
  return f;
}

// True when every value is finite: one vectorisable pass (x * 0 is NaN exactly for NaN/Inf).
bool all_finite(const at::Tensor& x_in) {
  const at::Tensor x = x_in.contiguous();
  bool ok = true;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "all_finite", [&] {
    if constexpr (std::is_same_v<scalar_t, float> || std::is_same_v<scalar_t, double>) {
      const scalar_t* p = x.const_data_ptr<scalar_t>();
      const int64_t n = x.numel();
      std::atomic<bool> bad{false};
      at::parallel_for(0, n, 1 << 16, [&](int64_t b, int64_t e) {
        scalar_t acc = 0;
        for (int64_t k = b; k < e; ++k) acc += p[k] * scalar_t(0);
        if (acc != acc) bad = true;
      });
      ok = !bad;
    } else {
      ok = at::isfinite(x).all().item<bool>();
    }
  });
  return ok;
}

// The tables a filter reads: values (finite part) and, when needed, NaN/+Inf/-Inf counts.
struct Tables {
  at::Tensor value, nan, pinf, ninf;  // (P, H+1, W+1)
  bool nonfinite = false;
};

// True when the last entry (the plane total) of every table is finite. A float64 running sum of
// float32/16 values cannot overflow, so this holds exactly when every input is finite; for float64
// inputs it can also fail on overflow, which only sends the call down the (correct) slow path.
bool totals_finite(const at::Tensor& table) {
  const int64_t P = table.size(0), plane = table.size(1) * table.size(2);
  bool ok = true;
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "totals_finite", [&] {
    const scalar_t* t = table.const_data_ptr<scalar_t>();
    for (int64_t p = 0; p < P && ok; ++p) ok = std::isfinite(static_cast<double>(t[(p + 1) * plane - 1]));
  });
  return ok;
}

Tables build_tables(const FilterArgs& a, at::ScalarType table_dtype, const c10::optional<at::Tensor>& offset,
                    const at::Tensor& off4) {
  const int64_t P = a.N * a.C;
  Tables t;
  auto value_table = [&](at::Tensor x) {
    if (offset.has_value()) x = x.to(at::kDouble) - off4;
    if (table_dtype == at::kFloat && x.scalar_type() != at::kFloat) x = x.to(at::kFloat);
    return sat_planes(x.reshape({P, a.H, a.W}), table_dtype, SatAlgorithm::Auto);
  };
  // Common case first: build the table and check its totals; only a non-finite total (or a float32
  // table, whose totals may overflow) pays for a scan of the input.
  if (table_dtype == at::kDouble && !offset.has_value()) {
    t.value = value_table(a.x);
    if (totals_finite(t.value)) return t;
    t.nonfinite = !all_finite(a.x);
    if (!t.nonfinite) return t;
  } else {
    t.nonfinite = !all_finite(a.x);
  }
  at::Tensor x = a.x;
  if (t.nonfinite) {
    t.nan = sat_planes(at::isnan(x).reshape({P, a.H, a.W}), at::kDouble, SatAlgorithm::Auto);
    t.pinf = sat_planes(at::isposinf(x).reshape({P, a.H, a.W}), at::kDouble, SatAlgorithm::Auto);
    t.ninf = sat_planes(at::isneginf(x).reshape({P, a.H, a.W}), at::kDouble, SatAlgorithm::Auto);
    x = at::where(at::isfinite(x), x, at::zeros({}, x.options()));
  }
  t.value = value_table(x);
  return t;
}

// Combine a box's finite mean with its non-finite counts.
inline double nonfinite_value(const Tables& t, int64_t p, int64_t ld, int64_t plane, const Axis& ax,
                              const Axis& ay, double finite_value) {
  const double nn = contract(t.nan.const_data_ptr<double>() + p * plane, ld, ay.D, ax.D);
  const double np = contract(t.pinf.const_data_ptr<double>() + p * plane, ld, ay.D, ax.D);
  const double nm = contract(t.ninf.const_data_ptr<double>() + p * plane, ld, ay.D, ax.D);
  const bool has_nan = std::abs(nn) > kCoverEps, has_p = std::abs(np) > kCoverEps, has_m = std::abs(nm) > kCoverEps;
  if (has_nan || (has_p && has_m)) return std::numeric_limits<double>::quiet_NaN();
  if (has_p) return std::numeric_limits<double>::infinity();
  if (has_m) return -std::numeric_limits<double>::infinity();
  return finite_value;
}

// Columns j whose box [j + 0.5 - r, j + 0.5 + r] lies inside [0, n] (all borders agree there).
inline void interior_range(double r, int64_t n, int64_t* lo, int64_t* hi) {
  // j >= r - 0.5 and j <= n - 0.5 - r
  const double a = std::ceil(r - 0.5), b = std::floor(static_cast<double>(n) - 0.5 - r);
  *lo = static_cast<int64_t>(std::max(a, 0.0));
  *hi = static_cast<int64_t>(std::min(b + 1.0, static_cast<double>(n)));
  if (*hi < *lo) *hi = *lo;
}

// Row order and row terms of a per-plane radius ry along an axis of H rows. Interior rows (box
// inside [0, H], radius >= 0.5) read the table rows i + o0 (+1) for the top and i + o1 (+1) for
// the bottom of their box, with constant fractions f0, f1; K = o1 - o0 rows apart.
struct RowChain {
  int64_t o0 = 0, o1 = 0, K = 1, lo = 0, hi = 0, H = 0, q = 0, rem = 0;
  double f0 = 0.0, f1 = 0.0;
  void init(double ry, int64_t rows) {
    H = rows;
    if (ry >= 0.5) {
      const double c0 = 0.5 - ry, c1 = 0.5 + ry;
      o0 = static_cast<int64_t>(std::floor(c0));
      o1 = static_cast<int64_t>(std::floor(c1));
      f0 = c0 - static_cast<double>(o0);
      f1 = c1 - static_cast<double>(o1);
      K = std::max<int64_t>(o1 - o0, 1);
      interior_range(ry, H, &lo, &hi);
    } else {
      K = 1;
      lo = hi = 0;
    }
    q = H / K;
    rem = H % K;
  }
  // Row visited at position u of the chain order: chains s = 0..K-1, each s, s + K, s + 2K, ...
  int64_t row(int64_t u) const {
    if (K == 1) return u;
    int64_t s, m;
    if (u < rem * (q + 1)) {
      s = u / (q + 1);
      m = u % (q + 1);
    } else {
      const int64_t v = u - rem * (q + 1);
      s = rem + v / q;
      m = v % q;
    }
    return s + m * K;
  }
  bool interior(int64_t i) const { return i >= lo && i < hi; }
};

// One output row of a per-plane-radius filter from R = the y-combined table row (length W + 1):
// out[j] = sum_t wx_t(j) R[ix_t(j)] / (Lx(j) Ly), with the interior columns [jlo, jhi) sharing one
// shifted set of x-terms (a vector loop). `ay` carries the row's L (and Lin for offsets).
// The mean B / (Lx Ly) of a box integral B, plus the value offset o when `off` is set (the paper's
// signed storage: under the zero border only the part of the box inside the image had o removed).
inline double offset_term(const Axis& bx, const Axis& by, double inv_area, Border border, const double* off,
                          double o) {
  return off ? (border == Border::Zero ? o * (bx.Lin * by.Lin) * inv_area : o) : 0.0;
}

inline double box_mean(const Axis& bx, const Axis& by, double B, Border border, const double* off, double o) {
  const double A = bx.L * by.L;
  if (!(A > 0.0)) return 0.0;
  return B / A + offset_term(bx, by, 1.0 / A, border, off, o);
}

template <typename out_t>
void emit_row(out_t* orow, const double* R, const std::vector<Axis>& xaxes, int64_t W, int64_t jlo, int64_t jhi,
              const Axis& ay, Border border, const double* off, double o) {
  for (int64_t j = 0; j < W; ++j) {
    if (j == jlo && jhi > jlo) {
      const Axis& bx = xaxes[jlo];
      const double A = bx.L * ay.L;
      const double inv = A > 0.0 ? 1.0 / A : 0.0;
      const double add = offset_term(bx, ay, inv, border, off, o);
      const int nt = bx.D.n;
      int64_t sh[kMaxTerms];
      double w[kMaxTerms];
      for (int t = 0; t < nt; ++t) {
        sh[t] = bx.D.idx[t] - jlo;
        w[t] = bx.D.w[t] * inv;
      }
      constexpr bool kVec = std::is_same_v<out_t, float> || std::is_same_v<out_t, double>;
      if (kVec && nt == 2) {
        if constexpr (kVec) combine2(orow + jlo, R + sh[0] + jlo, R + sh[1] + jlo, w[0], w[1], add, jhi - jlo);
      } else if (kVec && nt == 4) {
        if constexpr (kVec)
          combine4(orow + jlo, R + sh[0] + jlo, R + sh[1] + jlo, R + sh[2] + jlo, R + sh[3] + jlo, w[0], w[1], w[2],
                   w[3], add, jhi - jlo);
      } else {
        for (int64_t jj = jlo; jj < jhi; ++jj) {
          double B = 0.0;
          for (int t = 0; t < nt; ++t) B += w[t] * R[jj + sh[t]];
          orow[jj] = static_cast<out_t>(B + add);
        }
      }
      j = jhi - 1;
      continue;
    }
    const Axis& bx = xaxes[j];
    double B = 0.0;
    for (int t = 0; t < bx.D.n; ++t) B += bx.D.w[t] * R[bx.D.idx[t]];
    orow[j] = static_cast<out_t>(box_mean(bx, ay, B, border, off, o));
  }
}

constexpr int kRowBlock = 64;   // pixels whose box geometry is computed together
constexpr int64_t kStrip = 64;  // column strip width of the per-pixel passes

// Box geometry of up to kRowBlock pixels of a row: inside the image or not, 1 / area, box sides,
// the table cells (column indices, row offsets) and weights of each axis (axis_cell_weights).
struct PixelBlock {
  double wx[4][kRowBlock], wy[4][kRowBlock], inv_area[kRowBlock], Lx[kRowBlock], Ly[kRowBlock];
  int64_t cx0[kRowBlock], cx1[kRowBlock], cy0[kRowBlock], cy1[kRowBlock];
  bool inside[kRowBlock];
};

TS_INLINE void pixel_block(const View4& ryv, const View4& rxv, int64_t n, int64_t c, int64_t i, int64_t jb, int cnt,
                           int64_t W, int64_t H, int64_t ld, PixelBlock& pb) {
  const double Wd = static_cast<double>(W), Hd = static_cast<double>(H), cy = static_cast<double>(i) + 0.5;
  double* __restrict inv_area = pb.inv_area;
  double(*__restrict wx)[kRowBlock] = pb.wx;
  double(*__restrict wy)[kRowBlock] = pb.wy;
  int64_t* __restrict cx0 = pb.cx0;
  int64_t* __restrict cx1 = pb.cx1;
  int64_t* __restrict cy0 = pb.cy0;
  int64_t* __restrict cy1 = pb.cy1;
  bool* __restrict inside = pb.inside;
  for (int k = 0; k < cnt; ++k) {
    const double rx = rxv(n, c, i, jb + k), ry = ryv(n, c, i, jb + k);
    const double cx = static_cast<double>(jb + k) + 0.5;
    double x0 = cx - rx, x1 = cx + rx, y0 = cy - ry, y1 = cy + ry;
    const bool in = !within_pixel(rx) && !within_pixel(ry) && x0 >= 0.0 && y0 >= 0.0 && x1 <= Wd && y1 <= Hd;
    inside[k] = in;
    x0 = in ? x0 : 0.0;
    x1 = in ? x1 : 1.0;
    y0 = in ? y0 : 0.0;
    y1 = in ? y1 : 1.0;
    pb.Lx[k] = x1 - x0;
    pb.Ly[k] = y1 - y0;
    inv_area[k] = 1.0 / ((x1 - x0) * (y1 - y0));
    int64_t i0, i1;
    axis_cell_weights(x0, x1, W, i0, i1, wx[0][k], wx[1][k], wx[2][k], wx[3][k]);
    cx0[k] = i0;
    cx1[k] = i1;
    axis_cell_weights(y0, y1, H, i0, i1, wy[0][k], wy[1][k], wy[2][k], wy[3][k]);
    cy0[k] = i0 * ld;
    cy1[k] = i1 * ld;
  }
}

// One output row of a per-pixel-radius filter with finite tables, in blocks of columns: first the
// box edges, cells and weights of every pixel of the block (pixel_block: branch-free,
// vectorised), then 16 table reads per pixel whose box lies inside the image (four independent
// row sums, the InteriorBox arithmetic); the other pixels take the border-aware path. `planes`
// planes c, c + 1, ... that share their radii (a radius map broadcast over channels) are done
// together: the geometry once, then the reads of each plane (table Tp + k * tplane, output
// orow + k * oplane, offset off[k] when off is set).
template <typename table_t, typename out_t>
TS_INLINE void per_pixel_row(const table_t* Tp, int64_t tplane, int64_t ld, int64_t W, int64_t H, const View4& ryv,
                             const View4& rxv, int64_t n, int64_t c, int64_t planes, int64_t i, int64_t j0,
                             int64_t j1, Border border, const double* off, out_t* orow, int64_t oplane) {
  PixelBlock pb;
  const double(&wx)[4][kRowBlock] = pb.wx;
  const double(&wy)[4][kRowBlock] = pb.wy;
  const int64_t *cx0 = pb.cx0, *cx1 = pb.cx1, *cy0 = pb.cy0, *cy1 = pb.cy1;
  for (int64_t jb = j0; jb < j1; jb += kRowBlock) {
    const int cnt = static_cast<int>(std::min<int64_t>(kRowBlock, j1 - jb));
    pixel_block(ryv, rxv, n, c, i, jb, cnt, W, H, ld, pb);
    for (int64_t pl = 0; pl < planes; ++pl) {
      const table_t* T = Tp + pl * tplane;
      out_t* orw = orow + pl * oplane;
      const double o = off ? off[pl] : 0.0;
      for (int k = 0; k < cnt; ++k) {
        const int64_t j = jb + k;
        if (pb.inside[k]) {
          const table_t* rows[4] = {T + cy1[k], T + cy1[k] + ld, T + cy0[k], T + cy0[k] + ld};
          const int64_t a0 = cx1[k], a2 = cx0[k];
          double r[4];
          for (int b = 0; b < 4; ++b) {
            const table_t* row = rows[b];
            r[b] = (wx[0][k] * static_cast<double>(row[a0]) + wx[1][k] * static_cast<double>(row[a0 + 1])) +
                   (wx[2][k] * static_cast<double>(row[a2]) + wx[3][k] * static_cast<double>(row[a2 + 1]));
          }
          const double B = (wy[0][k] * r[0] + wy[1][k] * r[1]) + (wy[2][k] * r[2] + wy[3][k] * r[3]);
          orw[j] = static_cast<out_t>(B * pb.inv_area[k] + o);
          continue;
        }
        Axis ax, ay;
        const bool ok = make_axis(ax, j + 0.5, rxv(n, c + pl, i, j), W, border, false) &&
                        make_axis(ay, i + 0.5, ryv(n, c + pl, i, j), H, border, false);
        orw[j] = static_cast<out_t>(ok ? box_mean(ax, ay, contract(T, ld, ay.D, ax.D), border, off ? off + pl : off, o)
                                       : std::numeric_limits<double>::quiet_NaN());
      }
    }
  }
}

struct PerPixelRow {
  template <Simd L, typename table_t, typename out_t>
  TS_INLINE static void run(const table_t* Tp, int64_t tplane, int64_t ld, int64_t W, int64_t H, const View4& ryv,
                            const View4& rxv, int64_t n, int64_t c, int64_t planes, int64_t i, int64_t j0, int64_t j1,
                            Border border, const double* off, out_t* orow, int64_t oplane) {
    per_pixel_row(Tp, tplane, ld, W, H, ryv, rxv, n, c, planes, i, j0, j1, border, off, orow, oplane);
  }
};

// Radius gradients of one row of a per-pixel filter with finite tables (float64 table): for boxes
// inside the image the 16 reads give the box integral B and its derivatives with respect to the
// edges, dV/drx = (dB/dx1 - dB/dx0 - 2 V Ly) / A (likewise y); the other pixels take the
// border-aware path.
TS_INLINE void radius_grad_row(const double* T, int64_t ld, int64_t W, int64_t H, const View4& ryv, const View4& rxv,
                               int64_t n, int64_t c, int64_t i, int64_t j0, int64_t j1, Border border,
                               const double* g, double* gy, double* gx) {
  PixelBlock pb;
  for (int64_t jb = j0; jb < j1; jb += kRowBlock) {
    const int cnt = static_cast<int>(std::min<int64_t>(kRowBlock, j1 - jb));
    pixel_block(ryv, rxv, n, c, i, jb, cnt, W, H, ld, pb);
    for (int k = 0; k < cnt; ++k) {
      const int64_t j = jb + k;
      const double gk = g[j];
      if (gk == 0.0) continue;
      if (pb.inside[k]) {
        const double* rows[4] = {T + pb.cy1[k], T + pb.cy1[k] + ld, T + pb.cy0[k], T + pb.cy0[k] + ld};
        const int64_t a0 = pb.cx1[k], a2 = pb.cx0[k];
        double t[4], d1 = 0.0, d0 = 0.0;
        for (int b = 0; b < 4; ++b) {
          const double* row = rows[b];
          const double p0 = row[a0], p1 = row[a0 + 1], p2 = row[a2], p3 = row[a2 + 1];
          t[b] = (pb.wx[0][k] * p0 + pb.wx[1][k] * p1) + (pb.wx[2][k] * p2 + pb.wx[3][k] * p3);
          d1 += pb.wy[b][k] * (p1 - p0);  // dB/dx1
          d0 += pb.wy[b][k] * (p2 - p3);  // dB/dx0
        }
        const double B = (pb.wy[0][k] * t[0] + pb.wy[1][k] * t[1]) + (pb.wy[2][k] * t[2] + pb.wy[3][k] * t[3]);
        const double inv = pb.inv_area[k], V = B * inv;
        gx[j] = gk * (d1 - d0 - 2.0 * V * pb.Ly[k]) * inv;
        gy[j] = gk * ((t[1] - t[0]) - (t[2] - t[3]) - 2.0 * V * pb.Lx[k]) * inv;
        continue;
      }
      Axis ax, ay;
      if (!make_axis(ax, j + 0.5, rxv(n, c, i, j), W, border, true) ||
          !make_axis(ay, i + 0.5, ryv(n, c, i, j), H, border, true))
        continue;
      const double A = ax.L * ay.L;
      if (!(A > 0.0)) continue;
      const double B = contract(T, ld, ay.D, ax.D);
      const BoxGrad bg = box_grad(T, ld, ax, ay, B, B / A);
      gy[j] = gk * bg.dr_y;
      gx[j] = gk * bg.dr_x;
    }
  }
}

struct RadiusGradRow {
  template <Simd L>
  TS_INLINE static void run(const double* T, int64_t ld, int64_t W, int64_t H, const View4& ryv, const View4& rxv,
                            int64_t n, int64_t c, int64_t i, int64_t j0, int64_t j1, Border border, const double* g,
                            double* gy, double* gx) {
    radius_grad_row(T, ld, W, H, ryv, rxv, n, c, i, j0, j1, border, g, gy, gx);
  }
};

template <typename table_t, typename out_t>
void filter_forward(const FilterArgs& a, const Tables& tabs, Border border, const double* off, out_t* out) {
  const int64_t P = a.N * a.C, H = a.H, W = a.W, ld = W + 1, plane = (H + 1) * ld;
  const table_t* T = tabs.value.const_data_ptr<table_t>();
  const View4 ryv(a.ry), rxv(a.rx);
  const bool fast = a.per_plane && !tabs.nonfinite;
  const Simd level = kernel_level();
  auto pixel_rows = [&](const table_t* Tp, int64_t n, int64_t c, int64_t planes, int64_t i, int64_t j0, int64_t j1,
                        const double* po, out_t* orow) {
    dispatch<PerPixelRow>(level, Tp, plane, ld, W, H, ryv, rxv, n, c, planes, i, j0, j1, border, po, orow, H * W);
  };
  if (!a.per_plane && !tabs.nonfinite) {
    // Per-pixel radii: column strips of kStrip pixels, all rows of a strip in turn, so that the
    // table rows a strip's boxes read stay in cache from one row to the next. Radii shared by the
    // channels (a map broadcast over C) have each row's geometry computed once for the C planes.
    const bool shared = a.ry.stride(1) == 0 && a.rx.stride(1) == 0;
    const int64_t groups = shared ? a.N : P, planes = shared ? a.C : 1, strips = (W + kStrip - 1) / kStrip;
    at::parallel_for(0, groups * strips, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t t = t0; t < t1; ++t) {
        const int64_t p0 = (t / strips) * planes, j0 = (t % strips) * kStrip, j1 = std::min(W, j0 + kStrip);
        const int64_t n = p0 / a.C, c = p0 % a.C;
        for (int64_t i = 0; i < H; ++i)
          pixel_rows(T + p0 * plane, n, c, planes, i, j0, j1, off ? off + p0 : nullptr, out + p0 * H * W + i * W);
      }
    });
    return;
  }
  at::parallel_for(0, P * H, 8, [&](int64_t r0, int64_t r1) {
    std::vector<Axis> xaxes;
    std::vector<double> R, bottom, top, carried;
    int64_t cached = -1, interior_lo = 0, interior_hi = 0, expect = -1;
    RowChain chain;
    Axis ax, ay;
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t p = r / H, n = p / a.C, c = p % a.C;
      if (fast && cached != p) chain.init(ryv(n, c, 0, 0), H);
      // With a per-plane radius, rows are visited along chains i, i + K, i + 2K, ... where K is
      // the distance between a box's bottom and top table rows: each table row pair is then read
      // once, for the bottom of one box and the top of the next.
      const int64_t i = fast ? chain.row(r % H) : r % H;
      const table_t* Tp = T + p * plane;
      out_t* orow = out + p * H * W + i * W;
      const double o = off ? off[p] : 0.0;
      if (fast) {
        if (cached != p) {
          xaxes.resize(W);
          const double rx = rxv(n, c, 0, 0);
          for (int64_t j = 0; j < W; ++j) make_axis(xaxes[j], j + 0.5, rx, W, border, false);
          interior_range(rx, W, &interior_lo, &interior_hi);
          R.resize(ld);
          bottom.resize(ld);
          top.resize(ld);
          carried.resize(ld);
          expect = -1;
          cached = p;
        }
        make_axis(ay, i + 0.5, ryv(n, c, 0, 0), H, border, false);
        if (chain.interior(i)) {
          const table_t* rb = Tp + (i + chain.o1) * ld;
          lerp(bottom.data(), rb, rb + ld, chain.f1, ld);
          if (expect == i) {
            std::swap(top, carried);
          } else {
            const table_t* rt = Tp + (i + chain.o0) * ld;
            lerp(top.data(), rt, rt + ld, chain.f0, ld);
          }
          sub(R.data(), bottom.data(), top.data(), ld);
          expect = -1;
          if (chain.interior(i + chain.K)) {
            lerp(carried.data(), rb, rb + ld, chain.f0, ld);
            expect = i + chain.K;
          }
        } else {
          if (ay.D.n == 0) std::fill(R.begin(), R.end(), 0.0);
          for (int b = 0; b < ay.D.n; ++b) axpy(R.data(), Tp + ay.D.idx[b] * ld, ay.D.w[b], ld, b > 0);
        }
        emit_row(orow, R.data(), xaxes, W, interior_lo, interior_hi, ay, border, off, o);
        continue;
      }
      for (int64_t j = 0; j < W; ++j) {
        const bool ok = make_axis(ax, j + 0.5, rxv(n, c, i, j), W, border, false) &&
                        make_axis(ay, i + 0.5, ryv(n, c, i, j), H, border, false);
        double v = ok ? box_mean(ax, ay, contract(Tp, ld, ay.D, ax.D), border, off, o)
                      : std::numeric_limits<double>::quiet_NaN();
        if (ok && tabs.nonfinite) v = nonfinite_value(tabs, p, ld, plane, ax, ay, v);
        orow[j] = static_cast<out_t>(v);
      }
    }
  });
}

at::Tensor box_filter_cpu(const at::Tensor& input, const at::Tensor& radius_y, const at::Tensor& radius_x,
                          c10::string_view border_name, c10::optional<at::ScalarType> table_dtype,
                          const c10::optional<at::Tensor>& offset) {
  const Border border = parse_border(border_name, "box_filter");
  FilterArgs a = check_filter_args(input, radius_y, radius_x, "box_filter");
  if (border == Border::Normalize && a.per_plane) clip_plane_radii(a);
  const at::ScalarType tdt = check_table_dtype(table_dtype, at::kDouble);
  // Half and bfloat16 images run the float32 kernels, rounded to their type at the end: the same
  // values (the kernels sum in float64 and round each result to float32, as c10::Half and
  // c10::BFloat16 convert through float anyway), with no kernel compiled per reduced type.
  if (input.scalar_type() == at::kHalf || input.scalar_type() == at::kBFloat16)
    return box_filter_cpu(input.to(at::kFloat), radius_y, radius_x, border_name, table_dtype, offset)
        .to(input.scalar_type());
  at::Tensor off4, offp;
  if (offset.has_value()) {
    const std::vector<int64_t> osz = check_offset_shape(input, *offset);
    off4 = to4d(offset->to(at::kDouble).expand(osz)).contiguous();
    offp = off4.reshape({-1});
  }
  // a channels-last image gives a channels-last result, which the local routes write directly
  const at::MemoryFormat fmt = result_format(input);
  at::Tensor out = at::empty(input.sizes(), input.options().memory_format(fmt));
  if (out.numel() == 0) return out;
  advise_huge_pages(out);
  if (tdt == at::kDouble && !offset.has_value()) {
    LocalFilter lf = local_filter(a, border);
    const FilterRoute route = forward_route(lf);
    if (route != FilterRoute::Tables) {
      at::Tensor out4 = to4d(out);
      lf.set_layout(out4);
      const at::Tensor xin = a.x.contiguous(fmt);
      if (route == FilterRoute::Local ? local_filter_forward(lf, xin, out4) : table_filter_forward(lf, xin, out4))
        return out;
    }
  }
  // the image-sized tables: planes in the contiguous layout (a channels-last result is copied)
  if (fmt != at::MemoryFormat::Contiguous) out = at::empty(input.sizes(), input.options());
  a.to_double();
  const Tables tabs = build_tables(a, tdt, offset, off4);
  const double* off = offset.has_value() ? offp.const_data_ptr<double>() : nullptr;
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "box_filter_cpu", [&] {
    using out_t = scalar_t;
    if (tdt == at::kDouble) {
      filter_forward<double, out_t>(a, tabs, border, off, out.mutable_data_ptr<out_t>());
    } else {
      filter_forward<float, out_t>(a, tabs, border, off, out.mutable_data_ptr<out_t>());
    }
  });
  return out.contiguous(fmt);
}

// sum_to(grad * deriv, radius's shape) in the radius's dtype. A radius of shape (..., [1 or C], H,
// W) whose leading dimensions are all 1 or all input's (a map per pixel, shared by the channels
// and perhaps the batch) takes one pass with float64 sums in a fixed order and no temporary.
at::Tensor radius_grad_from_derivs(const at::Tensor& grad, const at::Tensor& deriv, const at::Tensor& radius) {
  const int64_t d = grad.dim();
  std::vector<int64_t> rs(static_cast<size_t>(d), 1);
  for (int64_t k = 0; k < radius.dim(); ++k) rs[d - radius.dim() + k] = radius.size(k);
  bool lead_all = true, lead_one = true;
  for (int64_t k = 0; k + 3 < d; ++k) {
    lead_all &= rs[k] == grad.size(k);
    lead_one &= rs[k] == 1;
  }
  const bool fast = d >= 3 && rs[d - 1] == grad.size(-1) && rs[d - 2] == grad.size(-2) &&
                    (rs[d - 3] == 1 || rs[d - 3] == grad.size(-3)) && (lead_all || lead_one) &&
                    (grad.scalar_type() == at::kFloat || grad.scalar_type() == at::kDouble) &&
                    deriv.scalar_type() == grad.scalar_type();
  if (!fast) return at::sum_to(grad.to(deriv.scalar_type()) * deriv, radius.sizes()).to(radius.scalar_type());
  // grad and deriv as they are when both are channels-last (pixel k of plane (n, c) at
  // n sn + c sc + k C), else contiguous
  const bool cl = is_channels_last(grad) && is_channels_last(deriv);
  const at::MemoryFormat fmt = cl ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous;
  const at::Tensor g4 = to4d(grad).contiguous(fmt), d4 = to4d(deriv).contiguous(fmt);
  const int64_t N = g4.size(0), C = g4.size(1), HW = g4.size(2) * g4.size(3);
  const int64_t sn = g4.stride(0), sc = cl ? 1 : HW, sk = cl ? C : 1;
  const int64_t No = lead_all ? N : 1, Co = rs[d - 3];
  at::Tensor out = at::empty({No, Co, HW}, radius.options());
  advise_huge_pages(out);
  constexpr int64_t kChunk = 2048;
  const int64_t chunks = (HW + kChunk - 1) / kChunk;
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "box_filter_radius_grad", [&] {
    const scalar_t* gp = g4.const_data_ptr<scalar_t>();
    const scalar_t* dp = d4.const_data_ptr<scalar_t>();
    auto run = [&](auto out_tag) {
      using R = decltype(out_tag);
      R* op = out.mutable_data_ptr<R>();
      at::parallel_for(0, No * Co * chunks, 1, [&](int64_t t0, int64_t t1) {
        std::vector<double> acc(static_cast<size_t>(kChunk));
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t q = t / chunks, p0 = (t % chunks) * kChunk, np = std::min(kChunk, HW - p0);
          const int64_t no = q / Co, co = q % Co;
          std::fill(acc.begin(), acc.begin() + np, 0.0);
          for (int64_t n = (No == 1 ? 0 : no); n < (No == 1 ? N : no + 1); ++n) {
            const int64_t ca = Co == 1 ? 0 : co, cb = Co == 1 ? C : co + 1;
            if (cl && Co == 1) {
              // channels-last, a map shared by the channels: each pixel's channels are adjacent
              const int64_t o = n * sn + p0 * sk;
              for (int64_t k = 0; k < np; ++k) {
                double v = acc[k];
                for (int64_t c = 0; c < C; ++c)
                  v += static_cast<double>(gp[o + k * sk + c]) * static_cast<double>(dp[o + k * sk + c]);
                acc[k] = v;
              }
              continue;
            }
            for (int64_t c = ca; c < cb; ++c) {
              const int64_t o = n * sn + c * sc + p0 * sk;
              for (int64_t k = 0; k < np; ++k)
                acc[k] += static_cast<double>(gp[o + k * sk]) * static_cast<double>(dp[o + k * sk]);
            }
          }
          for (int64_t k = 0; k < np; ++k) op[q * HW + p0 + k] = static_cast<R>(acc[k]);
        }
      });
    };
    if (radius.scalar_type() == at::kFloat)
      run(float{});
    else if (radius.scalar_type() == at::kDouble)
      run(double{});
    else
      TORCH_CHECK(false, "_box_filter_backward(): expected a floating radius, but got ",
                  dtype_name(radius.scalar_type()));
  });
  return out.view(radius.sizes());
}

// The image gradient for radii constant over each plane, from the forward kernel. Along each
// axis the forward is M = R B E / A: E the border extension, B the box sum over the extended axis
// (weights w(k - i) with w even: a centred box), R the restriction to the image, A the divisor.
// The image gradient is M^T g.
// - zeros, symmetric and circular: A is the full area and M is symmetric, M[i, j] = M[j, i] (the
//   extended positions of j are j + p m, and -1 - j + p m for symmetric, p the period, and w is
//   even), so the gradient is the forward filter of g with the same border, boxes wider than the
//   image included.
// - reflect: the positions of an edge pixel are one class (j = -j mod p), those of the others
//   two, so M = S D with S symmetric and D = 1/2 on the edge pixels: M^T = D M D^-1, the forward
//   filter of g doubled on the edge rows and columns, halved there after (exact in floating point).
// - normalize: A is the area inside the image, M = diag(1 / A) R B R^T: g scaled by full / inside
//   area (exactly 1 where the box is inside the image), then the zero-border forward filter.
// - replicate folds every outside position onto the edge pixel, M is not symmetric: undefined
//   (the strip-local backward).
at::Tensor per_plane_image_grad(const at::Tensor& grad, const FilterArgs& a, const at::Tensor& radius_y,
                                const at::Tensor& radius_x, Border border, c10::string_view border_name) {
  if (border == Border::Replicate) return at::Tensor();
  if (border == Border::Reflect) {
    auto edges = [&](const at::Tensor& t4, double f) {  // in place, on a 4-d tensor of its own
      for (int64_t d : {2, 3}) {
        const int64_t n = t4.size(d);
        t4.narrow(d, 0, 1).mul_(f);
        if (n > 1) t4.narrow(d, n - 1, 1).mul_(f);
      }
      return t4;
    };
    // the radii as expanded to the 4-d view (radii of more dimensions do not broadcast to it)
    const at::Tensor out =
        box_filter_cpu(edges(to4d(grad).clone(), 2.0), a.ry, a.rx, border_name, c10::nullopt, c10::nullopt);
    return edges(out, 0.5);
  }
  if (border != Border::Normalize)
    return box_filter_cpu(grad, radius_y, radius_x, border_name, c10::nullopt, c10::nullopt);
  // full / inside length along each axis: 1 except on the rows (columns) whose boxes leave the
  // image, which are scaled in place on a copy of g (whole-image passes of a small broadcast
  // factor would run channels-last images C values at a time)
  at::Tensor g = to4d(grad).clone();
  for (int64_t d : {2, 3}) {
    const at::Tensor& r4 = d == 2 ? a.ry : a.rx;
    const int64_t n = g.size(d);
    const double len = static_cast<double>(n), r_max = d == 2 ? a.ry_max : a.rx_max;
    // pixels i with i + 0.5 - r < 0 at each end (the box leaves the image)
    const int64_t k = std::min<int64_t>(n, static_cast<int64_t>(std::ceil(std::max(r_max - 0.5, 0.0))));
    if (k == 0) continue;
    const at::Tensor r = unexpanded(r4).to(at::kDouble);  // (N or 1, C or 1, 1, 1): per plane
    std::vector<int64_t> shape{1, 1, 1, 1};
    shape[d] = n;
    const at::Tensor c = (at::arange(n, r.options()) + 0.5).view(shape);
    const at::Tensor lo = c - r, hi = c + r;
    const at::Tensor inside = at::logical_and(lo >= 0.0, hi <= len);
    const at::Tensor f =
        at::where(inside, at::ones_like(lo), (2.0 * r) / (hi.clamp_max(len) - lo.clamp_min(0.0))).to(g.scalar_type());
    if (2 * k >= n) {
      g.mul_(f);
    } else {
      g.narrow(d, 0, k).mul_(f.narrow(d, 0, k));
      g.narrow(d, n - k, k).mul_(f.narrow(d, n - k, k));
    }
  }
  return box_filter_cpu(g, a.ry, a.rx, "zeros", c10::nullopt, c10::nullopt);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_filter_backward_cpu(
    const at::Tensor& grad_in, const c10::optional<at::Tensor>& input, const at::Tensor& radius_y,
    const at::Tensor& radius_x, c10::string_view border_name, std::array<bool, 3> mask,
    const c10::optional<at::Tensor>& deriv_y, const c10::optional<at::Tensor>& deriv_x) {
  const char* fn = "_box_filter_backward";
  const Border border = parse_border(border_name, fn);
  check_filter_backward_args(grad_in, input, deriv_y, deriv_x, mask, fn);
  // the placeholder of a gradient not asked for, in the dtype of its argument
  auto none = [&](const at::Tensor& like) { return at::empty({0}, grad_in.options().dtype(like.scalar_type())); };
  if (deriv_y.has_value() || deriv_x.has_value()) {
    at::Tensor gi = mask[0] ? std::get<0>(box_filter_backward_cpu(grad_in, input, radius_y, radius_x, border_name,
                                                                  {true, false, false}, c10::nullopt, c10::nullopt))
                            : none(grad_in);
    return {gi, mask[1] ? radius_grad_from_derivs(grad_in, *deriv_y, radius_y) : none(radius_y),
            mask[2] ? radius_grad_from_derivs(grad_in, *deriv_x, radius_x) : none(radius_x)};
  }
  // The output gradient stands in for the input when only the image gradient is needed.
  FilterArgs a = check_filter_args(input.has_value() ? *input : grad_in, radius_y, radius_x, fn);
  const bool want_r = mask[1] || mask[2];
  const auto gdt = grad_in.scalar_type();
  const bool fast_dtype = (gdt == at::kFloat || gdt == at::kDouble) && grad_in.numel() > 0;
  if (mask[0] && !want_r && a.per_plane && fast_dtype) {
    const at::Tensor gi = per_plane_image_grad(grad_in, a, radius_y, radius_x, border, border_name);
    if (gi.defined())
      return {gi.view(grad_in.sizes()).contiguous(result_format(grad_in)), none(radius_y), none(radius_x)};
  }
  // Per-pixel boxes beyond the rings under the zero extensions: the table of channel cells. The
  // radius gradients from its derivatives (as a training step's forward computes them), the image
  // gradient from its adjoint.
  if (fast_dtype && !a.per_plane && want_r && input->scalar_type() == gdt) {
    LocalFilter lf = local_filter(a, border);
    if (forward_route(lf, /*derivs=*/true) == FilterRoute::CellTable) {
      const at::MemoryFormat fmt = result_format(*input);
      const auto opts = input->options().memory_format(fmt);
      at::Tensor out4 = to4d(at::empty(input->sizes(), opts));
      at::Tensor vy4 = to4d(at::empty(input->sizes(), opts)), vx4 = to4d(at::empty(input->sizes(), opts));
      lf.set_layout(out4);
      if (table_filter_forward(lf, a.x.contiguous(fmt), out4, &vy4, &vx4)) {
        at::Tensor gi = mask[0] ? std::get<0>(box_filter_backward_cpu(grad_in, input, radius_y, radius_x, border_name,
                                                                      {true, false, false}, c10::nullopt, c10::nullopt))
                                : none(grad_in);
        return {gi, mask[1] ? radius_grad_from_derivs(grad_in, vy4.view(grad_in.sizes()), radius_y) : none(radius_y),
                mask[2] ? radius_grad_from_derivs(grad_in, vx4.view(grad_in.sizes()), radius_x) : none(radius_x)};
      }
    }
  }
  if (fast_dtype && !a.per_plane && mask[0] && !want_r) {
    LocalFilter lf = local_filter(a, border);
    if (backward_route(lf) == FilterRoute::CellTable) {
      const at::MemoryFormat fmt = result_format(grad_in);
      at::Tensor gi = at::empty(grad_in.sizes(), grad_in.options().memory_format(fmt));
      advise_huge_pages(gi);
      at::Tensor gi4 = to4d(gi);
      const at::Tensor g4 = to4d(grad_in).contiguous(fmt);
      lf.set_layout(g4);
      table_filter_backward(lf, g4, gi4);
      return {gi, none(radius_y), none(radius_x)};
    }
  }
  if (fast_dtype && (!want_r || input->scalar_type() == gdt) && (mask[0] || want_r)) {
    const LocalFilter lf = local_filter(a, border);
    if (local_filter_applies(lf)) {
      const bool rg_float = (!mask[1] || radius_y.scalar_type() == at::kFloat) &&
                            (!mask[2] || radius_x.scalar_type() == at::kFloat);
      const auto ropt = grad_in.options().dtype(rg_float ? at::kFloat : at::kDouble);
      // Radii shared by up to four channels: the kernel sums their radius gradients itself
      // (one plane per item instead of C).
      const bool rsum = local_channel_sum(lf);
      std::vector<int64_t> rsizes = grad_in.sizes().vec();
      if (rsum) rsizes[rsizes.size() - 3] = 1;
      // the image gradient has the layout of the output gradient (channels-last read directly)
      const at::MemoryFormat fmt = result_format(grad_in);
      at::Tensor gi = mask[0] ? at::empty(grad_in.sizes(), grad_in.options().memory_format(fmt)) : at::Tensor();
      at::Tensor gy = mask[1] ? at::empty(rsizes, ropt) : at::Tensor();
      at::Tensor gx = mask[2] ? at::empty(rsizes, ropt) : at::Tensor();
      for (const at::Tensor* t : {&gi, &gy, &gx})
        if (t->defined()) advise_huge_pages(*t);
      at::Tensor gi4 = mask[0] ? to4d(gi) : gi, gy4 = mask[1] ? to4d(gy) : gy, gx4 = mask[2] ? to4d(gx) : gx;
      const at::Tensor x4 = want_r ? a.x.contiguous(fmt) : at::Tensor();
      const at::Tensor g4 = to4d(grad_in).contiguous(fmt);
      LocalFilter lfl = lf;
      lfl.set_layout(g4);
      if (local_filter_backward(lfl, x4, g4, mask[0] ? &gi4 : nullptr,
                                mask[1] ? &gy4 : nullptr, mask[2] ? &gx4 : nullptr, rsum)) {
        return {mask[0] ? gi : none(grad_in),
                mask[1] ? at::sum_to(gy, radius_y.sizes()).to(radius_y.scalar_type()) : none(radius_y),
                mask[2] ? at::sum_to(gx, radius_x.sizes()).to(radius_x.scalar_type()) : none(radius_x)};
      }
    }
  }
  a.to_double();
  const at::Tensor g4 = to4d(grad_in.to(at::kDouble)).contiguous();
  const int64_t P = a.N * a.C, H = a.H, W = a.W, ld = W + 1, plane = (H + 1) * ld;
  const double* gp = g4.const_data_ptr<double>();
  const View4 ryv(a.ry), rxv(a.rx);
  at::Tensor g_input = at::empty({0}, grad_in.options());
  at::Tensor g_ry = at::empty({0}, grad_in.options().dtype(radius_y.scalar_type()));
  at::Tensor g_rx = at::empty({0}, grad_in.options().dtype(radius_x.scalar_type()));
  const bool empty = grad_in.numel() == 0;

  if (mask[0]) {
    at::Tensor G = at::empty({P, H + 1, W + 1}, g4.options());
    advise_huge_pages(G);
    G.zero_();
    double* Gp = G.mutable_data_ptr<double>();
    if (!empty) {
      at::parallel_for(0, P, 1, [&](int64_t p0, int64_t p1) {
        std::vector<Axis> xaxes;
        std::vector<double> Radj(static_cast<size_t>(ld));
        Axis ax, ay;
        for (int64_t p = p0; p < p1; ++p) {
          const int64_t n = p / a.C, c = p % a.C;
          double* Gplane = Gp + p * plane;
          const double* gplane = gp + p * H * W;
          if (a.per_plane) {
            xaxes.resize(W);
            const double rx = rxv(n, c, 0, 0), ry = ryv(n, c, 0, 0);
            for (int64_t j = 0; j < W; ++j) make_axis(xaxes[j], j + 0.5, rx, W, border, false);
            for (int64_t i = 0; i < H; ++i) {
              make_axis(ay, i + 0.5, ry, H, border, false);
              std::fill(Radj.begin(), Radj.end(), 0.0);
              for (int64_t j = 0; j < W; ++j) {
                const Axis& bx = xaxes[j];
                const double A = bx.L * ay.L;
                if (!(A > 0.0)) continue;
                const double s = gplane[i * W + j] / A;
                for (int t = 0; t < bx.D.n; ++t) Radj[bx.D.idx[t]] += s * bx.D.w[t];
              }
              for (int b = 0; b < ay.D.n; ++b) {
                double* row = Gplane + ay.D.idx[b] * ld;
                const double w = ay.D.w[b];
                for (int64_t k = 0; k < ld; ++k) row[k] += w * Radj[k];
              }
            }
          } else {
            InteriorBox ib;
            for (int64_t i = 0; i < H; ++i) {
              for (int64_t j = 0; j < W; ++j) {
                if (ib.init(W, H, j + 0.5, rxv(n, c, i, j), i + 0.5, ryv(n, c, i, j))) {
                  ib.scatter(Gplane, ld, gplane[i * W + j] / (ib.Lx * ib.Ly));
                  continue;
                }
                if (!make_axis(ax, j + 0.5, rxv(n, c, i, j), W, border, false) ||
                    !make_axis(ay, i + 0.5, ryv(n, c, i, j), H, border, false))
                  continue;
                const double A = ax.L * ay.L;
                if (A > 0.0) scatter(Gplane, ld, ay.D, ax.D, gplane[i * W + j] / A);
              }
            }
          }
        }
      });
    }
    g_input = sat_backward_planes(G).to(grad_in.scalar_type()).view(grad_in.sizes()).contiguous(result_format(grad_in));
  }

  if (mask[1] || mask[2]) {
    at::Tensor gy = at::zeros({a.N, a.C, H, W}, g4.options());
    at::Tensor gx = at::zeros({a.N, a.C, H, W}, g4.options());
    if (!empty) {
      const Tables tabs = build_tables(a, at::kDouble, c10::nullopt, at::Tensor());
      const double* T = tabs.value.const_data_ptr<double>();
      double* gyp = gy.mutable_data_ptr<double>();
      double* gxp = gx.mutable_data_ptr<double>();
      if (!tabs.nonfinite) {
        // column strips as in the forward pass (the rows a strip reads stay in cache)
        const int64_t strips = (W + kStrip - 1) / kStrip;
        const Simd level = kernel_level();
        at::parallel_for(0, P * strips, 1, [&](int64_t t0, int64_t t1) {
          for (int64_t t = t0; t < t1; ++t) {
            const int64_t p = t / strips, j0 = (t % strips) * kStrip, j1 = std::min(W, j0 + kStrip);
            const int64_t n = p / a.C, c = p % a.C;
            for (int64_t i = 0; i < H; ++i) {
              const int64_t q = p * H * W + i * W;
              dispatch<RadiusGradRow>(level, T + p * plane, ld, W, H, ryv, rxv, n, c, i, j0, j1, border, gp + q,
                                      gyp + q, gxp + q);
            }
          }
        });
      } else {
        // non-finite input: the border-aware path for every box, and no gradient where it is not finite
        at::parallel_for(0, P * H, 8, [&](int64_t r0, int64_t r1) {
          Axis ax, ay;
          for (int64_t r = r0; r < r1; ++r) {
            const int64_t p = r / H, i = r % H, n = p / a.C, c = p % a.C;
            const double* Tp = T + p * plane;
            for (int64_t j = 0; j < W; ++j) {
              const int64_t q = p * H * W + i * W + j;
              const double g = gp[q];
              if (g == 0.0) continue;
              if (!make_axis(ax, j + 0.5, rxv(n, c, i, j), W, border, true) ||
                  !make_axis(ay, i + 0.5, ryv(n, c, i, j), H, border, true))
                continue;
              const double A = ax.L * ay.L;
              if (!(A > 0.0)) continue;
              if (!std::isfinite(nonfinite_value(tabs, p, ld, plane, ax, ay, 0.0))) continue;
              const double B = contract(Tp, ld, ay.D, ax.D);
              const BoxGrad bg = box_grad(Tp, ld, ax, ay, B, B / A);
              gyp[q] = g * bg.dr_y;
              gxp[q] = g * bg.dr_x;
            }
          }
        });
      }
    }
    if (mask[1]) g_ry = at::sum_to(gy.view(grad_in.sizes()), radius_y.sizes()).to(radius_y.scalar_type());
    if (mask[2]) g_rx = at::sum_to(gx.view(grad_in.sizes()), radius_x.sizes()).to(radius_x.scalar_type());
  }
  return {g_input, g_ry, g_rx};
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_filter_with_derivs_cpu(const at::Tensor& input,
                                                                          const at::Tensor& radius_y,
                                                                          const c10::optional<at::Tensor>& radius_x,
                                                                          c10::string_view border_name) {
  const char* fn = "_box_filter_with_derivs";
  const Border border = parse_border(border_name, fn);
  const bool iso = !radius_x.has_value();  // one radius for both axes: one derivative, their sum
  const at::Tensor& rx = iso ? radius_y : *radius_x;
  FilterArgs a = check_filter_args(input, radius_y, rx, fn);
  const at::ScalarType ddt = input.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  // the value and the derivatives keep a channels-last image's layout
  const at::MemoryFormat fmt = result_format(input);
  const auto opts = input.options().memory_format(fmt);
  at::Tensor out = at::empty(input.sizes(), opts);
  at::Tensor vy = at::empty(input.sizes(), opts.dtype(ddt));
  at::Tensor vx = iso ? at::empty({0}, input.options().dtype(ddt)) : at::empty(input.sizes(), opts.dtype(ddt));
  if (out.numel() == 0) return {out, vy, vx};
  for (at::Tensor* t : {&out, &vy, &vx})
    if (t->numel() > 0) advise_huge_pages(*t);
  if (input.scalar_type() == ddt) {
    LocalFilter lf = local_filter(a, border);
    const FilterRoute route = forward_route(lf, /*derivs=*/true);
    if (route != FilterRoute::Tables) {
      at::Tensor out4 = to4d(out), vy4 = to4d(vy), vx4 = iso ? vx : to4d(vx);
      lf.set_layout(out4);
      const at::Tensor xin = a.x.contiguous(fmt);
      at::Tensor* dx = iso ? nullptr : &vx4;
      if (route == FilterRoute::Local ? local_filter_forward(lf, xin, out4, &vy4, dx)
                                       : table_filter_forward(lf, xin, out4, &vy4, dx))
        return {out, vy, vx};
    }
  }
  // the other paths: the value, then the derivatives as the radius gradients of a unit grad with
  // a radius per element (nothing summed)
  out = box_filter_cpu(input, radius_y, rx, border_name, c10::nullopt, c10::nullopt);
  const at::Tensor fy = radius_y.expand(input.sizes()).contiguous();
  const at::Tensor fx = iso ? fy : rx.expand(input.sizes()).contiguous();
  auto [gi, gy, gx] = box_filter_backward_cpu(at::ones_like(input), input, fy, fx, border_name, {false, true, true},
                                              c10::nullopt, c10::nullopt);
  if (iso) return {out, (gy.to(at::kDouble) + gx.to(at::kDouble)).to(ddt).contiguous(fmt), vx};
  return {out, gy.to(ddt).contiguous(fmt), gx.to(ddt).contiguous(fmt)};
}

TORCH_LIBRARY_IMPL(torchsat, CPU, m) {
  m.impl("_box_filter_with_derivs", &box_filter_with_derivs_cpu);
  m.impl("box_filter", &box_filter_cpu);
  m.impl("_box_filter_backward", &box_filter_backward_cpu);
}

}  // namespace cpu
}  // namespace torchsat
