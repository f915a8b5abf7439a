// CPU kernels of torchsat::_box_conv2d, torchsat::_box_conv2d_backward and torchsat::_box_conv2d_jvp.
//
// A box of box convolution is fixed per (channel, filter): along each axis it is a correlation
// with the weights of a box [lo, hi] over the pixel cells [k, k + 1] (cells floor(lo) and
// floor(hi) fractional, the ones between whole). So every output plane is two 1-d boxes, rows
// then columns: the rows as differences of one column-prefix table per input plane (shared by
// the plane's filters), the columns as differences of a prefix of each row. Every sum is float64.
//
// Backward, per plane and filter, in one sweep over the rows:
// - the image gradient: the box with its weights reversed (cells -floor(hi) .. -floor(lo)) of the
//   output gradient, accumulated over the filters;
// - the edge gradients: d(sum)/d(hi) along the rows is the column box of the input row under the
//   edge, floor(i + hi); along the columns the row box (before the column box) at column
//   floor(j + hi); the lower edges alike with a minus sign; normalized boxes add -mean / size
//   (+ for the lower edges). A normalized axis whose box lies in one cell reads that cell (the
//   limit as its size goes to 0) and has no edge gradient.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/cpu/scan.h"
#include "ops/cpu/simd.h"

namespace torchsat {
namespace cpu {

namespace {

// One axis of a box relative to the output pixel i: cells i + a .. i + b of the input weigh
// wa, 1, ..., 1, wb (one: the single cell i + a weighs wa); the result is multiplied by scale.
struct Edges {
  int64_t a = 0, b = 0;
  double wa = 0.0, wb = 0.0, scale = 1.0, size = 0.0;
  bool one = false;
  bool point = false;  // normalized inside one cell: that cell's value, no edge gradient

  // The weights reversed (the adjoint along this axis; scale is the caller's).
  Edges flipped() const {
    Edges e = *this;
    e.a = one ? -a : -b;
    e.b = -a;
    e.wa = one ? wa : wb;
    e.wb = one ? 0.0 : wa;
    return e;
  }
};

Edges edges_of(double lo, double hi, bool normalized, int64_t n) {
  Edges e;
  e.size = hi - lo;
  const double fa = std::floor(lo), fb = std::floor(hi);
  // cells beyond n + 2 on either side read nothing: clamped, the sums are the same
  const double far = static_cast<double>(n + 2);
  e.a = static_cast<int64_t>(std::min(std::max(fa, -far), far));
  e.b = static_cast<int64_t>(std::min(std::max(fb, -far), far));
  if (fa == fb) {
    e.one = true;
    e.b = e.a;
    e.wa = hi - lo;
  } else {
    e.wa = fa + 1.0 - lo;
    e.wb = hi - fb;
  }
  if (normalized) {
    if (e.one) {
      e.point = true;
      e.wa = 1.0;
    } else {
      e.scale = 1.0 / e.size;
    }
  }
  return e;
}

// The j in [0, n) with j + d >= 0 start at from(d, n); those with j + d < n end at to(d, n).
TS_INLINE int64_t from(int64_t d, int64_t n) { return std::min(std::max(-d, int64_t(0)), n); }
TS_INLINE int64_t to(int64_t d, int64_t n) { return std::min(std::max(n - d, int64_t(0)), n); }

// out[x] = the box (e) along the rows at output row i of a plane (rows of W values, X) from its
// column-prefix table P ((n + 1) rows: P[r] the sum of the rows above r).
TS_INLINE void rows_box(const Edges& e, const double* X, const double* P, int64_t n, int64_t W, int64_t i,
                        double* out) {
  auto row = [&](int64_t r) TS_INLINE_LAMBDA { return r >= 0 && r < n ? X + r * W : nullptr; };
  if (e.one) {
    const double* x = row(i + e.a);
    if (!x) {
      std::fill(out, out + W, 0.0);
      return;
    }
    for (int64_t k = 0; k < W; ++k) out[k] = e.wa * x[k];
    return;
  }
  const int64_t r1 = std::min(std::max(i + e.b, int64_t(0)), n), r0 = std::min(std::max(i + e.a + 1, int64_t(0)), n);
  const double *p1 = P + r1 * W, *p0 = P + r0 * W;
  for (int64_t k = 0; k < W; ++k) out[k] = p1[k] - p0[k];
  if (const double* xa = row(i + e.a))
    for (int64_t k = 0; k < W; ++k) out[k] += e.wa * xa[k];
  if (const double* xb = row(i + e.b))
    for (int64_t k = 0; k < W; ++k) out[k] += e.wb * xb[k];
}

// out[j] = scale * (the box (e) along the columns at j of the row v of n values); Q: n + 1 scratch.
template <Simd L>
TS_INLINE void cols_box(const Edges& e, const double* v, int64_t n, double scale, double* Q, double* out) {
  auto at = [&](int64_t k) TS_INLINE_LAMBDA { return k >= 0 && k < n ? v[k] : 0.0; };
  if (e.one) {
    const int64_t j0 = from(e.a, n), j1 = to(e.a, n);
    const double w = scale * e.wa;
    for (int64_t j = 0; j < j0; ++j) out[j] = 0.0;
    for (int64_t j = j0; j < j1; ++j) out[j] = w * v[j + e.a];
    for (int64_t j = j1; j < n; ++j) out[j] = 0.0;
    return;
  }
  prefix_row<L>(v, Q, n);
  auto q = [&](int64_t k) TS_INLINE_LAMBDA { return Q[std::min(std::max(k, int64_t(0)), n)]; };
  // the columns whose four reads are all inside: j + a >= 0 and j + b <= n - 1
  const int64_t j0 = from(e.a, n), j1 = std::max(j0, to(e.b, n));
  for (int64_t j = 0; j < j0; ++j)
    out[j] = scale * (q(j + e.b) - q(j + e.a + 1) + e.wa * at(j + e.a) + e.wb * at(j + e.b));
  {
    const double *qb = Q + e.b, *qa = Q + e.a + 1, *va = v + e.a, *vb = v + e.b;
    const double wa = e.wa, wb = e.wb;
    for (int64_t j = j0; j < j1; ++j) out[j] = scale * (qb[j] - qa[j] + wa * va[j] + wb * vb[j]);
  }
  for (int64_t j = j1; j < n; ++j)
    out[j] = scale * (q(j + e.b) - q(j + e.a + 1) + e.wa * at(j + e.a) + e.wb * at(j + e.b));
}

// sum_j g[j] * v[j + d] over the j with 0 <= j + d < n.
TS_INLINE double shifted_dot(const double* g, const double* v, int64_t n, int64_t d) {
  double s = 0.0;
  for (int64_t j = from(d, n), j1 = to(d, n); j < j1; ++j) s += g[j] * v[j + d];
  return s;
}

// P[r] = the sum of rows 0 .. r - 1 of the (n, W) plane X (P: (n + 1) rows).
TS_INLINE void column_prefix(const double* X, int64_t n, int64_t W, double* P) {
  std::fill(P, P + W, 0.0);
  for (int64_t r = 0; r < n; ++r)
    for (int64_t k = 0; k < W; ++k) P[(r + 1) * W + k] = P[r * W + k] + X[r * W + k];
}

struct Boxes {
  int64_t N, C, F, H, W;
  bool normalized;
  std::vector<Edges> ey, ex;  // per (c, f)
};

Boxes boxes_of(const at::Tensor& input, const at::Tensor& params, bool normalized, const char* fn) {
  Boxes b{input.size(0), input.size(1), params.size(1), input.size(2), input.size(3), normalized, {}, {}};
  const at::Tensor p = params.to(at::kDouble).contiguous();
  const double* v = p.const_data_ptr<double>();
  for (int64_t k = 0; k < b.C * b.F; ++k) {
    const double x_min = v[4 * k], x_max = v[4 * k + 1], y_min = v[4 * k + 2], y_max = v[4 * k + 3];
    TORCH_CHECK(std::isfinite(x_min) && std::isfinite(x_max) && std::isfinite(y_min) && std::isfinite(y_max), fn,
                "(): expected params to be finite");
    TORCH_CHECK(x_max >= x_min - 1.0 && y_max >= y_min - 1.0, fn,
                "(): expected x_max >= x_min - 1 and y_max >= y_min - 1 (boxes of size >= 0)");
    b.ey.push_back(edges_of(x_min, x_max + 1.0, normalized, b.H));
    b.ex.push_back(edges_of(y_min, y_max + 1.0, normalized, b.W));
  }
  return b;
}

// The (H, W) plane at p as float64.
template <typename scalar_t>
void to_double(const scalar_t* p, int64_t m, double* out) {
  for (int64_t k = 0; k < m; ++k) out[k] = static_cast<double>(p[k]);
}

template <typename scalar_t>
struct ForwardPlane {
  template <Simd L>
  TS_INLINE static void run(const Boxes& b, const scalar_t* x, int64_t n, int64_t c, scalar_t* out) {
    const int64_t H = b.H, W = b.W, F = b.F;
    std::vector<double> X(H * W), P((H + 1) * W), v(W), q(W + 1), o(W);
    to_double(x + (n * b.C + c) * H * W, H * W, X.data());
    column_prefix(X.data(), H, W, P.data());
    for (int64_t f = 0; f < F; ++f) {
      const Edges &ey = b.ey[c * F + f], &ex = b.ex[c * F + f];
      scalar_t* dst = out + ((n * b.C + c) * F + f) * H * W;
      for (int64_t i = 0; i < H; ++i) {
        rows_box(ey, X.data(), P.data(), H, W, i, v.data());
        cols_box<L>(ex, v.data(), W, ey.scale * ex.scale, q.data(), o.data());
        for (int64_t j = 0; j < W; ++j) dst[i * W + j] = static_cast<scalar_t>(o[j]);
      }
    }
  }
};

// The gradients of one input plane: its image gradient (g_x, where given) and the edge
// gradients of its F filters (g_edges: F x 4, where given; this sample's share).
template <typename scalar_t>
struct BackwardPlane {
  template <Simd L>
  TS_INLINE static void run(const Boxes& b, const scalar_t* grad, const scalar_t* x, int64_t n, int64_t c,
                            scalar_t* g_x, double* g_edges) {
    const int64_t H = b.H, W = b.W, F = b.F, HW = H * W;
    std::vector<double> X(HW), P((H + 1) * W), G(HW), PG((H + 1) * W), acc(g_x ? HW : 0, 0.0);
    std::vector<double> v(W), q(W + 1), o(W);
    to_double(x + (n * b.C + c) * HW, HW, X.data());
    if (g_edges) column_prefix(X.data(), H, W, P.data());
    for (int64_t f = 0; f < F; ++f) {
      const Edges &ey = b.ey[c * F + f], &ex = b.ex[c * F + f];
      const double scale = ey.scale * ex.scale;
      to_double(grad + ((n * b.C + c) * F + f) * HW, HW, G.data());
      if (g_x) {  // the reversed box of the gradient
        const Edges fy = ey.flipped(), fx = ex.flipped();
        column_prefix(G.data(), H, W, PG.data());
        for (int64_t i = 0; i < H; ++i) {
          rows_box(fy, G.data(), PG.data(), H, W, i, v.data());
          cols_box<L>(fx, v.data(), W, scale, q.data(), o.data());
          double* a = acc.data() + i * W;
          for (int64_t j = 0; j < W; ++j) a[j] += o[j];
        }
      }
      if (!g_edges) continue;
      double g_out = 0.0, hi_y = 0.0, lo_y = 0.0, hi_x = 0.0, lo_x = 0.0;
      for (int64_t i = 0; i < H; ++i) {
        const double* g = G.data() + i * W;
        rows_box(ey, X.data(), P.data(), H, W, i, v.data());  // the rows' box at row i, before the columns'
        if (!ex.point) {
          hi_x += shifted_dot(g, v.data(), W, ex.b);
          lo_x += shifted_dot(g, v.data(), W, ex.a);
        }
        if (b.normalized) {
          cols_box<L>(ex, v.data(), W, scale, q.data(), o.data());
          for (int64_t j = 0; j < W; ++j) g_out += g[j] * o[j];
        }
        if (!ey.point) {  // the columns' box of input row i, under the row edges of output rows i - b, i - a
          cols_box<L>(ex, X.data() + i * W, W, 1.0, q.data(), o.data());
          if (i - ey.b >= 0 && i - ey.b < H) hi_y += shifted_dot(G.data() + (i - ey.b) * W, o.data(), W, 0);
          if (i - ey.a >= 0 && i - ey.a < H) lo_y += shifted_dot(G.data() + (i - ey.a) * W, o.data(), W, 0);
        }
      }
      double* e = g_edges + 4 * f;  // d/d(x_min, x_max, y_min, y_max)
      const double ny = b.normalized && !ey.point ? g_out / ey.size : 0.0;
      const double nx = b.normalized && !ex.point ? g_out / ex.size : 0.0;
      e[0] = ey.point ? 0.0 : -scale * lo_y + ny;
      e[1] = ey.point ? 0.0 : scale * hi_y - ny;
      e[2] = ex.point ? 0.0 : -scale * lo_x + nx;
      e[3] = ex.point ? 0.0 : scale * hi_x - nx;
    }
    if (g_x) {
      scalar_t* dst = g_x + (n * b.C + c) * HW;
      for (int64_t k = 0; k < HW; ++k) dst[k] = static_cast<scalar_t>(acc[k]);
    }
  }
};

// out[j] += w * v[j + d] over the j with 0 <= j + d < n.
TS_INLINE void add_shifted(double* out, const double* v, int64_t n, int64_t d, double w) {
  for (int64_t j = from(d, n), j1 = to(d, n); j < j1; ++j) out[j] += w * v[j + d];
}

// The tangent of the output planes of one input plane for tangents t (F x 4) of its filters'
// edges: the edge derivatives of BackwardPlane per pixel, weighted by the tangents.
template <typename scalar_t>
struct JvpPlane {
  template <Simd L>
  TS_INLINE static void run(const Boxes& b, const scalar_t* x, const double* t, int64_t n, int64_t c, scalar_t* out) {
    const int64_t H = b.H, W = b.W, F = b.F, HW = H * W;
    std::vector<double> X(HW), P((H + 1) * W), HX(HW), v(W), q(W + 1), o(W), r(W);
    to_double(x + (n * b.C + c) * HW, HW, X.data());
    column_prefix(X.data(), H, W, P.data());
    for (int64_t f = 0; f < F; ++f) {
      const Edges &ey = b.ey[c * F + f], &ex = b.ex[c * F + f];
      const double scale = ey.scale * ex.scale;
      const double* tf = t + (c * F + f) * 4;  // tangents of x_min, x_max, y_min, y_max
      if (!ey.point)  // the columns' box of every input row, under the row edges
        for (int64_t k = 0; k < H; ++k) cols_box<L>(ex, X.data() + k * W, W, 1.0, q.data(), HX.data() + k * W);
      double k_out = 0.0;  // the normalized boxes' d(1 / size)
      if (b.normalized && !ey.point) k_out += (tf[0] - tf[1]) / ey.size;
      if (b.normalized && !ex.point) k_out += (tf[2] - tf[3]) / ex.size;
      scalar_t* dst = out + ((n * b.C + c) * F + f) * HW;
      for (int64_t i = 0; i < H; ++i) {
        rows_box(ey, X.data(), P.data(), H, W, i, v.data());
        std::fill(r.begin(), r.end(), 0.0);
        if (k_out != 0.0) {
          cols_box<L>(ex, v.data(), W, scale, q.data(), o.data());
          for (int64_t j = 0; j < W; ++j) r[j] = k_out * o[j];
        }
        if (!ex.point) {
          add_shifted(r.data(), v.data(), W, ex.b, scale * tf[3]);
          add_shifted(r.data(), v.data(), W, ex.a, -scale * tf[2]);
        }
        if (!ey.point) {
          if (i + ey.b >= 0 && i + ey.b < H) add_shifted(r.data(), HX.data() + (i + ey.b) * W, W, 0, scale * tf[1]);
          if (i + ey.a >= 0 && i + ey.a < H) add_shifted(r.data(), HX.data() + (i + ey.a) * W, W, 0, -scale * tf[0]);
        }
        for (int64_t j = 0; j < W; ++j) dst[i * W + j] = static_cast<scalar_t>(r[j]);
      }
    }
  }
};

at::Tensor box_conv2d_cpu(const at::Tensor& input_in, const at::Tensor& params, bool normalized) {
  const char* fn = "_box_conv2d";
  check_box_conv_args(input_in, params, fn);
  const Boxes b = boxes_of(input_in, params, normalized, fn);
  const at::Tensor input = input_in.contiguous();
  at::Tensor out = at::empty({b.N, b.C * b.F, b.H, b.W}, input.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "box_conv2d_cpu", [&] {
    const scalar_t* x = input.const_data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    at::parallel_for(0, b.N * b.C, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t t = t0; t < t1; ++t) dispatch<ForwardPlane<scalar_t>>(kernel_level(), b, x, t / b.C, t % b.C, o);
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> box_conv2d_backward_cpu(const at::Tensor& grad_in, const at::Tensor& input_in,
                                                           const at::Tensor& params, bool normalized,
                                                           std::array<bool, 2> mask) {
  const char* fn = "_box_conv2d_backward";
  check_box_conv_args(input_in, params, fn);
  const Boxes b = boxes_of(input_in, params, normalized, fn);
  const std::vector<int64_t> oshape{b.N, b.C * b.F, b.H, b.W};
  TORCH_CHECK(grad_in.sizes() == at::IntArrayRef(oshape) && grad_in.scalar_type() == input_in.scalar_type(), fn,
              "(): expected grad of shape ", at::IntArrayRef(oshape), " and the input's dtype, but got ",
              dtype_name(grad_in.scalar_type()), " of shape ", grad_in.sizes());
  const at::Tensor input = input_in.contiguous(), grad = grad_in.contiguous();
  // every plane is written once where there are filters to write it
  at::Tensor g_input = mask[0] ? (b.F > 0 ? at::empty_like(input) : at::zeros_like(input))
                               : at::empty({0}, input.options());
  std::vector<double> shares(mask[1] ? b.N * b.C * b.F * 4 : 0, 0.0);
  if (input.numel() > 0 && b.F > 0 && (mask[0] || mask[1])) {
    AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "box_conv2d_backward_cpu", [&] {
      const scalar_t* x = input.const_data_ptr<scalar_t>();
      const scalar_t* g = grad.const_data_ptr<scalar_t>();
      scalar_t* gx = mask[0] ? g_input.data_ptr<scalar_t>() : nullptr;
      at::parallel_for(0, b.N * b.C, 1, [&](int64_t t0, int64_t t1) {
        for (int64_t t = t0; t < t1; ++t)
          dispatch<BackwardPlane<scalar_t>>(kernel_level(), b, g, x, t / b.C, t % b.C, gx,
                                            mask[1] ? shares.data() + t * b.F * 4 : nullptr);
      });
    });
  }
  at::Tensor g_params = at::empty({0}, params.options());
  if (mask[1]) {
    at::Tensor total = at::zeros({b.C, b.F, 4}, params.options().dtype(at::kDouble));
    double* t = total.data_ptr<double>();
    for (int64_t n = 0; n < b.N; ++n)  // in order: deterministic
      for (int64_t k = 0; k < b.C * b.F * 4; ++k) t[k] += shares[n * b.C * b.F * 4 + k];
    g_params = total.to(params.scalar_type());
  }
  return {g_input, g_params};
}

at::Tensor box_conv2d_jvp_cpu(const at::Tensor& input_in, const at::Tensor& params, const at::Tensor& t_params,
                              bool normalized) {
  const char* fn = "_box_conv2d_jvp";
  check_box_conv_args(input_in, params, fn);
  TORCH_CHECK(t_params.sizes() == params.sizes() && at::isFloatingType(t_params.scalar_type()), fn,
              "(): expected t_params to be a floating tensor of the params shape ", params.sizes(), ", but got ",
              t_params.sizes());
  const Boxes b = boxes_of(input_in, params, normalized, fn);
  const at::Tensor input = input_in.contiguous(), t = t_params.to(at::kDouble).contiguous();
  at::Tensor out = at::empty({b.N, b.C * b.F, b.H, b.W}, input.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "box_conv2d_jvp_cpu", [&] {
    const scalar_t* x = input.const_data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    at::parallel_for(0, b.N * b.C, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t k = t0; k < t1; ++k)
        dispatch<JvpPlane<scalar_t>>(kernel_level(), b, x, t.const_data_ptr<double>(), k / b.C, k % b.C, o);
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(torchsat, CPU, m) {
  m.impl("_box_conv2d", &box_conv2d_cpu);
  m.impl("_box_conv2d_backward", &box_conv2d_backward_cpu);
  m.impl("_box_conv2d_jvp", &box_conv2d_jvp_cpu);
}

}  // namespace cpu
}  // namespace torchsat
