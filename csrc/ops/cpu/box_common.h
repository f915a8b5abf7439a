// Exact box integrals from a padded summed-area table, shared by box_sample and box_filter.
//
// Along one axis of n pixels the table row T[0..n] is the integral F of the piecewise-constant
// image at integer positions; linear interpolation gives F exactly at real positions. A border
// mode extends the image beyond [0, n]; the integral G of the extended image is again a short
// linear combination of table entries (zero/normalize: F(clamp(x)); replicate: linear
// continuation; wrap: k*T[n] + F(r); symmetric: period 2n, mirrored second half; reflect: period
// 2n - 2, the second half mirrored without the edge pixels). The box integral
// G(x1) - G(x0) along each axis is therefore a list of at most kMaxTerms (index, weight) pairs,
// and the 2D box integral is the outer product of the two lists contracted with the table:
// exact (up to rounding) for any real box, boxes wider than the image included. Derivatives
// G'(x) are lists too, which gives exact gradients for box edges and centres.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include <ATen/Parallel.h>

#include <atomic>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/cpu/simd.h"
#include "ops/cpu/sat_kernel.h"
#include "ops/cpu/vec.h"

namespace torchsat {
namespace cpu {

// The tensor that a stride-0 expansion of `r` was expanded from: size 1 along every dimension of
// stride 0, the same storage (a radius per plane gives (N or 1, C or 1, 1, 1)).
inline at::Tensor unexpanded(const at::Tensor& r) {
  std::vector<int64_t> own(r.sizes().begin(), r.sizes().end());
  for (int64_t d = 0; d < r.dim(); ++d)
    if (r.stride(d) == 0) own[d] = 1;
  return r.as_strided(own, r.strides());
}

// Converts a radius or half size to float64 (its own shape) and checks in one pass that it is
// finite and >= 0; *max_out (when given) receives its maximum (0 when empty). With keep_float, a
// contiguous float32 tensor is checked as it is and returned itself (no float64 copy). An
// expanded tensor (stride-0 dimensions) is converted and scanned as the tensor it was expanded
// from and returned expanded again: a radius per plane, broadcast to the image, stays one value
// a plane instead of becoming a per-pixel map (which would also take the per-pixel kernels).
inline at::Tensor checked_nonnegative(const at::Tensor& r, const char* fn, const char* name,
                                      double* max_out = nullptr, bool keep_float = false) {
  check_floating_size(r, fn, name);
  for (int64_t d = 0; d < r.dim(); ++d)
    if (r.stride(d) == 0 && r.size(d) > 1)
      return checked_nonnegative(unexpanded(r), fn, name, max_out, keep_float).expand(r.sizes());
  at::Tensor d = r;
  const bool as_float = keep_float && r.scalar_type() == at::kFloat && r.is_contiguous();
  if (!as_float && (r.scalar_type() != at::kDouble || !r.is_contiguous())) {
    d = at::empty(r.sizes(), r.options().dtype(at::kDouble));
    advise_huge_pages(d);  // a per-pixel map is large: fewer first-touch faults
    d.copy_(r);
  }
  std::atomic<bool> nonfinite{false}, negative{false};
  std::atomic<double> maximum{0.0};
  auto scan = [&](auto* p) {
    at::parallel_for(0, d.numel(), 1 << 16, [&](int64_t b, int64_t e) {
      bool nf = false, ng = false;
      double mx = 0.0;
      scan_range(p + b, e - b, nf, ng, mx);
      if (nf) nonfinite = true;
      if (ng) negative = true;
      double seen = maximum.load();
      while (mx > seen && !maximum.compare_exchange_weak(seen, mx)) {
      }
    });
  };
  if (as_float)
    scan(d.const_data_ptr<float>());
  else
    scan(d.const_data_ptr<double>());
  if (max_out) *max_out = maximum.load();
  if (nonfinite || negative) fail_nonnegative(fn, name, nonfinite, nonfinite ? 0.0 : d.min().item<double>());
  return d;
}

// The table cells of one axis of a box [x0, x1] inside [0, n] (x0 < x1): i0, i1 (the cells of
// the edges) and the weights w of cells i1, i1 + 1, i0, i0 + 1, so that sum w F = F(x1) - F(x0)
// for the linear interpolation F of a table row. When both edges are in one cell the weights are
// (x0 - x1, x1 - x0, 0, 0): the same value without the cancellation of two interpolations (the
// InteriorBox arithmetic). Either way dw/dx1 = (-1, 1, 0, 0) and dw/dx0 = (0, 0, 1, -1).
// Branch-free, for loops that vectorise.
template <typename I>
TS_INLINE void axis_cell_weights(double x0, double x1, I n, I& i0, I& i1, double& w0, double& w1, double& w2,
                                 double& w3) {
  i0 = static_cast<I>(x0);
  i1 = static_cast<I>(x1);
  i0 = i0 > n - 1 ? n - 1 : i0;
  i1 = i1 > n - 1 ? n - 1 : i1;
  const double f0 = x0 - static_cast<double>(i0), f1 = x1 - static_cast<double>(i1);
  const bool same = i0 == i1;
  w0 = same ? x0 - x1 : 1.0 - f1;
  w1 = same ? x1 - x0 : f1;
  w2 = same ? 0.0 : f0 - 1.0;
  w3 = same ? 0.0 : -f0;
}

// A box filter's box of radius r around a pixel centre lies inside its pixel when r < 0.5: its mean
// is the pixel and its derivatives are 0 -- the limit r -> 0, which r = 0 returns. The kernels read
// such a box as the pixel itself (the box of r = 0.5) with zero gradient: the box of the rounded
// edges c - r, c + r has length 0 for r below half a float64 step of c, and 0 / 0 was NaN.
TS_INLINE bool within_pixel(double r) { return !(r >= 0.5); }
TS_INLINE double pixel_half(double r) { return r >= 0.5 ? r : 0.5; }

// Both edges of a box in one cell of the (border-extended) axis: its mean along that axis is the
// cell's value whatever its length, and its derivatives along that axis are 0.
TS_INLINE bool one_cell(double x0, double x1) { return std::floor(x0) == std::floor(x1); }

constexpr int kMaxTerms = 8;

struct Terms {
  int64_t idx[kMaxTerms];
  double w[kMaxTerms];
  int n = 0;
  inline void clear() { n = 0; }
  inline void add(int64_t i, double wt) {
    if (wt == 0.0) return;
    for (int k = 0; k < n; ++k) {
      if (idx[k] == i) {
        w[k] += wt;
        return;
      }
    }
    idx[n] = i;
    w[n] = wt;
    ++n;
  }
};

// Index of virtual pixel m of the border-extended axis of n pixels (-1: zero outside).
inline int64_t border_index(int64_t m, int64_t n, Border b) {
  if (m >= 0 && m < n) return m;
  switch (b) {
    case Border::Zero:
    case Border::Normalize:
      return -1;
    case Border::Replicate:
      return m < 0 ? 0 : n - 1;
    case Border::Wrap: {
      const int64_t r = m % n;
      return r < 0 ? r + n : r;
    }
    case Border::Symmetric: {
      int64_t r = m % (2 * n);
      if (r < 0) r += 2 * n;
      return r < n ? r : 2 * n - 1 - r;
    }
    case Border::Reflect: {
      if (n == 1) return 0;
      const int64_t p = 2 * n - 2;
      int64_t r = m % p;
      if (r < 0) r += p;
      return r < n ? r : p - r;
    }
  }
  return -1;
}

// Cell of x in [0, n]: floor(x) clamped to [0, n - 1] (x == n belongs to the last cell).
inline int64_t cell_of(double x, int64_t n) {
  int64_t i = static_cast<int64_t>(std::floor(x));
  return std::min<int64_t>(std::max<int64_t>(i, 0), n - 1);
}

// s * F(x), x in [0, n].
inline void add_F(Terms& t, double x, double s, int64_t n) {
  const int64_t i = cell_of(x, n);
  const double f = x - static_cast<double>(i);
  t.add(i, s * (1.0 - f));
  t.add(i + 1, s * f);
}

// s * F'(x) = s * (T[i+1] - T[i]) for the cell i of x.
inline void add_dF(Terms& t, double x, double s, int64_t n) {
  const int64_t i = cell_of(x, n);
  t.add(i + 1, s);
  t.add(i, -s);
}

// x reduced to [0, period) and the number of whole periods below it.
inline double reduce(double x, double period, double* k) {
  double q = std::floor(x / period);
  double r = x - q * period;
  if (r < 0.0) r = 0.0;
  if (r >= period) {
    r = 0.0;
    q += 1.0;
  }
  *k = q;
  return r;
}

// s * G(x): the integral from 0 to x of the border-extended image.
inline void add_G(Terms& t, double x, double s, int64_t n, Border b) {
  const double nd = static_cast<double>(n);
  switch (b) {
    case Border::Zero:
    case Border::Normalize:
      add_F(t, std::min(std::max(x, 0.0), nd), s, n);
      break;
    case Border::Replicate:
      if (x < 0.0) {
        t.add(1, s * x);
        t.add(0, -s * x);
      } else if (x > nd) {
        t.add(n, s * (1.0 + (x - nd)));
        t.add(n - 1, -s * (x - nd));
      } else {
        add_F(t, x, s, n);
      }
      break;
    case Border::Wrap: {
      double k;
      const double r = reduce(x, nd, &k);
      t.add(n, s * k);
      add_F(t, r, s, n);
      break;
    }
    case Border::Symmetric: {
      double k;
      const double r = reduce(x, 2.0 * nd, &k);
      t.add(n, s * 2.0 * k);
      if (r <= nd) {
        add_F(t, r, s, n);
      } else {
        t.add(n, 2.0 * s);
        add_F(t, 2.0 * nd - r, -s, n);
      }
      break;
    }
    case Border::Reflect: {
      // n >= 2 (make_axis takes n = 1 as replicate): [n, 2n - 2] is [1, n - 1] mirrored about
      // n - 1/2, and one period integrates to T[n] + T[n-1] - T[1].
      double k;
      const double r = reduce(x, 2.0 * nd - 2.0, &k);
      t.add(n, s * k);
      t.add(n - 1, s * k);
      t.add(1, -s * k);
      if (r <= nd) {
        add_F(t, r, s, n);
      } else {
        t.add(n, s);
        t.add(n - 1, s);
        add_F(t, 2.0 * nd - 1.0 - r, -s, n);
      }
      break;
    }
  }
}

// s * G'(x): the right derivative at interior kinks (the left one at x == n, inside the image).
inline void add_dG(Terms& t, double x, double s, int64_t n, Border b) {
  const double nd = static_cast<double>(n);
  switch (b) {
    case Border::Zero:
    case Border::Normalize:
      // Edges exactly on the image boundary count as inside (as torch.clamp's gradient does).
      if (x >= 0.0 && x <= nd) add_dF(t, x, s, n);
      break;
    case Border::Replicate:
      add_dF(t, std::min(std::max(x, 0.0), nd), s, n);
      break;
    case Border::Wrap: {
      double k;
      add_dF(t, x == nd ? nd : reduce(x, nd, &k), s, n);  // x == n: the left one, as inside the image
      break;
    }
    case Border::Symmetric: {
      double k;
      const double r = reduce(x, 2.0 * nd, &k);
      add_dF(t, r < nd ? r : 2.0 * nd - r, s, n);
      break;
    }
    case Border::Reflect: {  // as symmetric: the left derivative at the integers of the mirrored half
      double k;
      const double r = reduce(x, 2.0 * nd - 2.0, &k);
      add_dF(t, r < nd ? r : 2.0 * nd - 1.0 - r, s, n);
      break;
    }
  }
}

// One axis of a box [c - r, c + r].
struct Axis {
  Terms D;           // G(x1) - G(x0)
  Terms P0, P1;      // G'(x0), G'(x1)  (only when gradients are requested)
  double L = 0.0;    // length entering the area (normalize: the part inside the image)
  double dL0 = 0.0;  // dL/dx0
  double dL1 = 0.0;  // dL/dx1
  double Lin = 0.0;  // length inside the image (for value offsets under the zero border)
  bool degenerate = false;  // a box inside one cell (r == 0 included): that cell, zero gradients on this axis
};

// Under replicate/reflect/symmetric/wrap, radii beyond this many pixels are clamped: the box mean then
// differs from its limit by O(n / kMaxExtendedRadius) relative, and the weights stay far from
// overflow.
constexpr double kMaxExtendedRadius = 1099511627776.0;  // 2^40

// Returns false when c or r is not finite (the caller writes NaN and zero gradients).
inline bool make_axis(Axis& a, double c, double r, int64_t n, Border b, bool grads) {
  a.D.clear();
  a.P0.clear();
  a.P1.clear();
  if (!std::isfinite(c) || !std::isfinite(r)) return false;
  if (b == Border::Reflect && n == 1) b = Border::Replicate;  // the mirror of one pixel is that pixel
  const double nd = static_cast<double>(n);
  // Move far-away centres to an equivalent place (exact: fmod is exact, the extension is periodic
  // or constant there), so that huge coordinates do not cancel.
  if (b == Border::Wrap || b == Border::Symmetric || b == Border::Reflect) {
    r = std::min(r, kMaxExtendedRadius);
    const double period = b == Border::Wrap ? nd : b == Border::Symmetric ? 2.0 * nd : 2.0 * nd - 2.0;
    c = std::fmod(c, period);
    if (c < 0.0) c += period;
  } else if (b == Border::Replicate) {
    r = std::min(r, kMaxExtendedRadius);
    c = std::min(std::max(c, -r), nd + r);
  }
  double x0 = c - r, x1 = c + r;
  a.degenerate = !(r > 0.0) || one_cell(x0, x1);
  if (a.degenerate) {
    x0 = std::floor(c);
    x1 = x0 + 1.0;
  }
  const int64_t i0 = static_cast<int64_t>(std::floor(x0));
  if (x0 >= 0.0 && x1 <= nd && i0 == cell_of(x1, n)) {
    // Both edges in one cell: weights +-(x1 - x0) exactly, so tiny boxes keep their precision.
    const double len = x1 - x0;
    a.D.add(i0 + 1, len);
    a.D.add(i0, -len);
  } else {
    add_G(a.D, x1, 1.0, n, b);
    add_G(a.D, x0, -1.0, n, b);
  }
  const double lo = std::min(std::max(x0, 0.0), nd), hi = std::min(std::max(x1, 0.0), nd);
  a.Lin = hi - lo;
  if (b == Border::Normalize) {
    a.L = a.Lin;
    a.dL0 = (x0 >= 0.0 && x0 <= nd) ? -1.0 : 0.0;
    a.dL1 = (x1 >= 0.0 && x1 <= nd) ? 1.0 : 0.0;
  } else {
    a.L = x1 - x0;
    a.dL0 = -1.0;
    a.dL1 = 1.0;
  }
  if (grads && !a.degenerate) {
    add_dG(a.P0, x0, 1.0, n, b);
    add_dG(a.P1, x1, 1.0, n, b);
  }
  return true;
}

// sum_b ty.w[b] * sum_a tx.w[a] * T[ty.idx[b] * ld + tx.idx[a]]
template <typename T>
inline double contract(const T* tab, int64_t ld, const Terms& ty, const Terms& tx) {
  double s = 0.0;
  for (int b = 0; b < ty.n; ++b) {
    const T* row = tab + ty.idx[b] * ld;
    double sx = 0.0;
    for (int a = 0; a < tx.n; ++a) sx += tx.w[a] * static_cast<double>(row[tx.idx[a]]);
    s += ty.w[b] * sx;
  }
  return s;
}

// Scatter s * (ty outer tx) into a table-shaped buffer.
template <typename T>
inline void scatter(T* tab, int64_t ld, const Terms& ty, const Terms& tx, double s) {
  for (int b = 0; b < ty.n; ++b) {
    T* row = tab + ty.idx[b] * ld;
    const double sb = s * ty.w[b];
    for (int a = 0; a < tx.n; ++a) row[tx.idx[a]] += static_cast<T>(sb * tx.w[a]);
  }
}

// Value and gradients of one box mean V = B / A from the axes and the table.
struct BoxGrad {
  double dc_x = 0.0, dc_y = 0.0, dr_x = 0.0, dr_y = 0.0;
};

template <typename T>
inline BoxGrad box_grad(const T* tab, int64_t ld, const Axis& ax, const Axis& ay, double B, double V) {
  BoxGrad g;
  const double A = ax.L * ay.L;
  if (!(A > 0.0)) return g;
  if (!ax.degenerate) {
    const double dx1 = (contract(tab, ld, ay.D, ax.P1) - V * ay.L * ax.dL1) / A;
    const double dx0 = (-contract(tab, ld, ay.D, ax.P0) - V * ay.L * ax.dL0) / A;
    g.dc_x = dx1 + dx0;
    g.dr_x = dx1 - dx0;
  }
  if (!ay.degenerate) {
    const double dy1 = (contract(tab, ld, ay.P1, ax.D) - V * ax.L * ay.dL1) / A;
    const double dy0 = (-contract(tab, ld, ay.P0, ax.D) - V * ax.L * ay.dL0) / A;
    g.dc_y = dy1 + dy0;
    g.dr_y = dy1 - dy0;
  }
  (void)B;
  return g;
}


// A box inside the image with positive half sizes: at most 16 table reads and no border logic.
// Along an axis whose two edges fall in one cell the weights are +-(x1 - x0) exactly (as in the
// general path), so tiny boxes keep their precision.
struct InteriorBox {
  int64_t xi[4], yi[4];  // table columns / rows read
  double xw[4], yw[4];   // their weights: G(x1) - G(x0) along each axis
  int nx = 0, ny = 0;
  int64_t cx0, cx1, cy0, cy1;  // cells of the edges (derivatives read T[c + 1] - T[c])
  double Lx, Ly;

  static inline void axis(double x0, double x1, int64_t n, int64_t* idx, double* w, int* cnt, int64_t* c0,
                          int64_t* c1) {
    const int64_t i0 = static_cast<int64_t>(x0);
    const int64_t i1 = std::min<int64_t>(static_cast<int64_t>(x1), n - 1);
    *c0 = i0;
    *c1 = i1;
    if (i0 == i1) {
      const double len = x1 - x0;
      idx[0] = i0;
      w[0] = -len;
      idx[1] = i0 + 1;
      w[1] = len;
      *cnt = 2;
    } else {
      const double f0 = x0 - static_cast<double>(i0), f1 = x1 - static_cast<double>(i1);
      idx[0] = i1;
      w[0] = 1.0 - f1;
      idx[1] = i1 + 1;
      w[1] = f1;
      idx[2] = i0;
      w[2] = -(1.0 - f0);
      idx[3] = i0 + 1;
      w[3] = -f0;
      *cnt = 4;
    }
  }

  inline bool init(int64_t W, int64_t H, double cx, double rx, double cy, double ry) {
    if (!(rx > 0.0 && ry > 0.0)) return false;
    const double x0 = cx - rx, x1 = cx + rx, y0 = cy - ry, y1 = cy + ry;
    if (one_cell(x0, x1) || one_cell(y0, y1)) return false;  // make_axis: that cell, zero gradients
    if (!(x0 >= 0.0 && y0 >= 0.0 && x1 <= static_cast<double>(W) && y1 <= static_cast<double>(H))) return false;
    axis(x0, x1, W, xi, xw, &nx, &cx0, &cx1);
    axis(y0, y1, H, yi, yw, &ny, &cy0, &cy1);
    Lx = x1 - x0;
    Ly = y1 - y0;
    return true;
  }

  template <typename T>
  inline double integral(const T* tab, int64_t ld) const {
    double B = 0.0;
    for (int b = 0; b < ny; ++b) {
      const T* row = tab + yi[b] * ld;
      double sx = 0.0;
      for (int a = 0; a < nx; ++a) sx += xw[a] * static_cast<double>(row[xi[a]]);
      B += yw[b] * sx;
    }
    return B;
  }

  template <typename T>
  inline double mean(const T* tab, int64_t ld) const {
    return integral(tab, ld) / (Lx * Ly);
  }

  // The adjoint of integral(): add s * d(integral)/d(table) into a table-shaped buffer.
  template <typename T>
  inline void scatter(T* G, int64_t ld, double s) const {
    for (int b = 0; b < ny; ++b) {
      T* row = G + yi[b] * ld;
      const double sb = s * yw[b];
      for (int a = 0; a < nx; ++a) row[xi[a]] += static_cast<T>(sb * xw[a]);
    }
  }

  // Derivatives of the mean with respect to the centre and the half sizes.
  template <typename T>
  inline BoxGrad grad(const T* tab, int64_t ld) const {
    double B = 0.0, p1 = 0.0, p0 = 0.0, q1 = 0.0, q0 = 0.0;
    for (int b = 0; b < ny; ++b) {
      const T* row = tab + yi[b] * ld;
      double sx = 0.0;
      for (int a = 0; a < nx; ++a) sx += xw[a] * static_cast<double>(row[xi[a]]);
      B += yw[b] * sx;
      p1 += yw[b] * (static_cast<double>(row[cx1 + 1]) - static_cast<double>(row[cx1]));
      p0 += yw[b] * (static_cast<double>(row[cx0 + 1]) - static_cast<double>(row[cx0]));
    }
    const T* r0 = tab + cy0 * ld;
    const T* r1 = tab + cy1 * ld;
    for (int a = 0; a < nx; ++a) {
      q1 += xw[a] * (static_cast<double>(r1[ld + xi[a]]) - static_cast<double>(r1[xi[a]]));
      q0 += xw[a] * (static_cast<double>(r0[ld + xi[a]]) - static_cast<double>(r0[xi[a]]));
    }
    const double A = Lx * Ly, V = B / A;
    BoxGrad out;
    out.dc_x = (p1 - p0) / A;
    out.dr_x = (p1 + p0 - 2.0 * V * Ly) / A;
    out.dc_y = (q1 - q0) / A;
    out.dr_y = (q1 + q0 - 2.0 * V * Lx) / A;
    return out;
  }
};

}  // namespace cpu
}  // namespace torchsat
