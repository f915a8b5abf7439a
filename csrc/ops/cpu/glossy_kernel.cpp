// CPU kernels of torchsat::_glossy_lookup and torchsat::_glossy_lookup_backward.
//
// The forward op builds the float64 SATs of [dw, L dw] of the two faces, with the channels
// interleaved (table (N, 2, S+1, S+1, CP), channel 0 = dw, CP a multiple of the group width 4 or
// 8), then does per lookup direction what envmap._glossy_lookup_composite does with
// ~40 tensor ops: normalise the direction, pick its face, turn the Phong exponent into the lobe's
// cone, bound the cone's image on the face by a square (clipped to the face), read the box
// integrals of dw and L dw (16 table cells, every channel of a cell in one vector), and blend
// with the other face's lookup within the seam band. The geometry is vectorised across blocks of
// directions; the backward pass is its hand-written adjoint (the exact derivatives of the forward
// arithmetic), and the table gradient is a scatter onto the same 16 cells followed by a reverse
// SAT.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/cpu/box_common.h"
#include "ops/cpu/simd.h"
#include "ops/cpu/glossy_tent.h"

// The lookups are compiled for every SIMD level (simd.h);
// FMA contraction is allowed in this file.
#pragma GCC optimize("fp-contract=fast")

namespace torchsat {
namespace cpu {

namespace {

// sin and cos by their Taylor series (|a| <= max_half_angle <= pi / 2, so the truncation error is
// below 1e-16): vectorisable.
TS_INLINE void sin_cos(double a, double& s, double& c) {
  const double a2 = a * a;
  // coefficients (-1)^k / (2k + 1)! and (-1)^k / (2k)!, highest first
  static constexpr double sc[] = {-8.22063524662432971696e-18, 2.81145725434552076319e-15,
                                  -7.64716373181981647590e-13, 1.60590438368216145994e-10,
                                  -2.50521083854417187751e-08, 2.75573192239858906526e-06,
                                  -1.98412698412698412698e-04, 8.33333333333333333333e-03,
                                  -1.66666666666666666667e-01, 1.0};
  static constexpr double cc[] = {4.11031762331216485848e-19, -1.56192069685862264622e-16,
                                  4.77947733238738529744e-14, -1.14707455977297247139e-11,
                                  2.08767569878680989792e-09, -2.75573192239858906526e-07,
                                  2.48015873015873015873e-05, -1.38888888888888888889e-03,
                                  4.16666666666666666667e-02, -0.5, 1.0};
  double ps = sc[0];
#pragma GCC unroll 16
  for (int k = 1; k < 10; ++k) ps = ps * a2 + sc[k];
  double pc = cc[0];
#pragma GCC unroll 16
  for (int k = 1; k < 11; ++k) pc = pc * a2 + cc[k];
  s = a * ps;
  c = pc;
}

struct Geometry {
  int64_t S;           // face size
  double ext, k;       // face half-extent; texels per face unit (S / (2 ext))
  double texel2_4;     // box: (texel / 2)^2, texel = 2 ext / S; tent: texel^2 / 2 (the same variance)
  double hmin2;        // box: (min_box_texels * texel)^2; tent: (4 min_box_texels * texel)^2
  bool tent;           // the kernel: concentric boxes (false) or separable tents (true)
  int64_t M;           // table nodes per axis: S + 1 (box), S + 2 (tent)
  double beta;         // seam band half-width in z (0: hard switch)
  double min_exp, max_half, min_den;
  int K;
  double wid[3], wt[3];
};

// The table cells read along one axis, i1, i1 + 1, i0, i0 + 1, and their weights (see
// axis_cell_weights in box_common.h).
struct AxisCells {
  int64_t i[4];
  double w[4];
};

// Four doubles (v4d, simd.h) hold one table cell of 4 channels: one AVX register at the AVX2 and
// AVX-512 levels, two SSE2 or NEON registers at the baseline.
TS_INLINE v4d load4(const double* p) { return loadu<4>(p); }
TS_INLINE void store4(double* p, v4d v) { storeu<4>(p, v); }

// The box integral of NV * 4 channels (all of a cell's channels in registers) and, with grads, its
// derivatives with respect to the edges x0, x1, y0, y1 (d[0..3]): dw/dx1 = (-1, 1, 0, 0) and
// dw/dx0 = (0, 0, 1, -1) along each axis (axis_cell_weights).
template <int NV>
TS_INLINE void box_read_grad_v(const double* tab, int64_t ldc, int64_t cp, const AxisCells& ax, const AxisCells& ay,
                               v4d* __restrict v, v4d (*__restrict d)[NV], bool grads) {
  for (int q = 0; q < NV; ++q) {
    v4d t[4], dx0 = {}, dx1 = {};
    for (int b = 0; b < 4; ++b) {
      const double* row = tab + ay.i[b] * ldc + 4 * q;
      const v4d p0 = load4(row + ax.i[0] * cp), p1 = load4(row + ax.i[1] * cp);
      const v4d p2 = load4(row + ax.i[2] * cp), p3 = load4(row + ax.i[3] * cp);
      t[b] = (ax.w[0] * p0 + ax.w[1] * p1) + (ax.w[2] * p2 + ax.w[3] * p3);
      if (grads) {
        dx0 += ay.w[b] * (p2 - p3);
        dx1 += ay.w[b] * (p1 - p0);
      }
    }
    v[q] = (ay.w[0] * t[0] + ay.w[1] * t[1]) + (ay.w[2] * t[2] + ay.w[3] * t[3]);
    d[0][q] = dx0;
    d[1][q] = dx1;
    d[2][q] = t[2] - t[3];
    d[3][q] = t[1] - t[0];
  }
}

// The adjoint of the box integral: add q times its derivative with respect to the table.
template <int NV>
TS_INLINE void box_scatter_v(double* tab, int64_t ldc, int64_t cp, const AxisCells& ax, const AxisCells& ay,
                             const v4d* __restrict qv) {
  for (int b = 0; b < 4; ++b) {
    double* row = tab + ay.i[b] * ldc;
    for (int a = 0; a < 4; ++a) {
      const double w = ay.w[b] * ax.w[a];
      double* p = row + ax.i[a] * cp;
      for (int k = 0; k < NV; ++k) store4(p + 4 * k, load4(p + 4 * k) + w * qv[k]);
    }
  }
}

struct Args {
  at::Tensor faces, solid_angle, directions, exponent, view;  // view: undefined, or (N, Pv, 3)
  int64_t N, C, P, Pv, cp, group;  // C radiance channels; the table has cp >= C + 1 channels, in groups
  Geometry g;
};

Args check_args(const at::Tensor& faces, const at::Tensor& solid_angle, const at::Tensor& directions,
                const at::Tensor& exponent, double extent, double seam_band, double min_box_texels,
                double max_half_angle, double min_den, at::ArrayRef<double> widths, at::ArrayRef<double> weights,
                const c10::optional<at::Tensor>& view, const char* fn, bool tent = false) {
  check_glossy_args(faces, solid_angle, directions, exponent, extent, seam_band, min_box_texels, max_half_angle,
                    min_den, widths, weights, view, fn);
  const int64_t S = faces.size(3);
  Args a;
  a.Pv = 0;
  if (view.has_value() && view->defined()) {
    const at::Tensor& v = *view;
    a.view = v.to(at::kDouble).contiguous();  // float64, as the directions below
    a.Pv = v.size(1);
  }
  a.faces = faces.contiguous();
  a.solid_angle = solid_angle.contiguous();
  // float64 directions and exponents (exact for float32; the gradients are rounded once on the
  // way out): the lookup bodies are compiled for one direction dtype, not two
  a.directions = directions.to(at::kDouble).contiguous();
  a.exponent = exponent.to(at::kDouble).contiguous();
  a.N = faces.size(0);
  a.C = faces.size(2);
  a.P = directions.size(1);
  a.group = a.C + 1 <= 4 ? 4 : 8;
  a.cp = (a.C + 1 + a.group - 1) / a.group * a.group;
  Geometry& g = a.g;
  g.S = S;
  g.ext = extent;
  g.k = static_cast<double>(S) / (2.0 * extent);
  const double texel = 2.0 * extent / static_cast<double>(S);
  g.tent = tent;
  g.M = tent ? S + 2 : S + 1;
  g.texel2_4 = (tent ? 0.5 : 0.25) * texel * texel;
  const double hmin = (tent ? 4.0 : 1.0) * min_box_texels * texel;
  g.hmin2 = hmin * hmin;
  g.beta = seam_band;
  g.max_half = max_half_angle;
  g.min_exp = 3.0 / (max_half_angle * max_half_angle) - 2.0;
  g.min_den = min_den;
  g.K = static_cast<int>(widths.size());
  for (int k = 0; k < g.K; ++k) {
    g.wid[k] = widths[k];
    g.wt[k] = weights[k];
  }
  return a;
}

// tab (N, 2, S+1, S+1, cp): the padded SAT of x = (dw, L_0 dw, ..., L_{C-1} dw, 0...) per face.
template <typename F>
void build_tables(const Args& a, const F* faces, const double* sa, double* tab) {
  const int64_t S = a.g.S, C = a.C, cp = a.cp, ldc = (S + 1) * cp, face_size = (S + 1) * ldc;
  at::parallel_for(0, a.N * 2, 1, [&](int64_t f0, int64_t f1) {
    std::vector<double> run(cp), x(cp, 0.0);
    for (int64_t nf = f0; nf < f1; ++nf) {
      double* T = tab + nf * face_size;
      std::fill(T, T + ldc, 0.0);
      const F* src = faces + nf * C * S * S;
      for (int64_t i = 0; i < S; ++i) {
        const double* prev = T + i * ldc;
        double* cur = T + (i + 1) * ldc;
        std::fill(cur, cur + cp, 0.0);
        std::fill(run.begin(), run.end(), 0.0);
        for (int64_t j = 0; j < S; ++j) {
          const double w = sa[i * S + j];
          x[0] = w;
          for (int64_t c = 0; c < C; ++c) x[1 + c] = static_cast<double>(src[(c * S + i) * S + j]) * w;
          const double* up = prev + (j + 1) * cp;
          double* out = cur + (j + 1) * cp;
          for (int64_t c = 0; c < cp; ++c) {
            run[c] += x[c];
            out[c] = up[c] + run[c];
          }
        }
      }
    }
  });
}

// The forward lookups of a block of directions in three passes, so that the geometry (the same
// arithmetic as prepare() and box_edges(), without branches) vectorises across directions and
// the table reads of different boxes overlap: (1) normalised direction, face, half-angle and
// seam weight; (2) per box j = which * K + k (which 0: own face, 1: other face): edges, weight
// (0: not needed, NaN: the own face has no box, i.e. a NaN input) and the cells and weights of
// each axis; (3) table reads.
constexpr int kBlock = 64;
constexpr int kMaxBoxes = 6;

struct ForwardBlock {
  double x[kBlock], y[kBlock], az[kBlock], w_own[kBlock], a[kBlock], own[kBlock];
  double wgt[kMaxBoxes][kBlock];
  double wx[kMaxBoxes][4][kBlock], wy[kMaxBoxes][4][kBlock];
  int32_t ix0[kMaxBoxes][kBlock], ix1[kMaxBoxes][kBlock], iy0[kMaxBoxes][kBlock], iy1[kMaxBoxes][kBlock];
  int32_t face[kMaxBoxes][kBlock];
  // tents: per box, the 6 cells of each axis, their weights and d(weights)/d(centre), per direction
  int32_t tix[kMaxBoxes][6][kBlock], tiy[kMaxBoxes][6][kBlock];
  double twx[kMaxBoxes][6][kBlock], twy[kMaxBoxes][6][kBlock], tdx[kMaxBoxes][6][kBlock], tdy[kMaxBoxes][6][kBlock];
};

// Lookup direction i: dp[i] itself or, with a view (vp, element stride vs: 0 or 3), the
// reflection of the view direction about the normal dp[i] as envmap.reflect computes it:
// v - 2 (v . n) n / |n|^2 with v = view / |view|. Also returns v, n . n and (v . n) / (n . n).
struct Reflected {
  double vx, vy, vz, nn, s;
};

template <bool kView, typename D>
TS_INLINE void lookup_dir(const D* __restrict dp, const D* __restrict vp, int64_t vs, int i, double& rx, double& ry,
                          double& rz, Reflected& rf) {
  const double nx = static_cast<double>(dp[3 * i]), ny = static_cast<double>(dp[3 * i + 1]),
               nz = static_cast<double>(dp[3 * i + 2]);
  if constexpr (!kView) {
    rx = nx;
    ry = ny;
    rz = nz;
    return;
  }
  const double ux = static_cast<double>(vp[vs * i]), uy = static_cast<double>(vp[vs * i + 1]),
               uz = static_cast<double>(vp[vs * i + 2]);
  const double ul = std::sqrt(ux * ux + uy * uy + uz * uz);
  const double iu = 1.0 / (ul < 1e-30 ? 1e-30 : ul);
  rf.vx = ux * iu;
  rf.vy = uy * iu;
  rf.vz = uz * iu;
  const double nn = nx * nx + ny * ny + nz * nz;
  rf.nn = nn < 1e-60 ? 1e-60 : nn;
  rf.s = (rf.vx * nx + rf.vy * ny + rf.vz * nz) / rf.nn;
  rx = rf.vx - 2.0 * rf.s * nx;
  ry = rf.vy - 2.0 * rf.s * ny;
  rz = rf.vz - 2.0 * rf.s * nz;
}

template <bool kView, typename D>
TS_INLINE void block_prepare_t(const Geometry& g, const D* __restrict dp, const D* __restrict vp, int64_t vs,
                               const D* __restrict np, int cnt, ForwardBlock& b) {
  const bool seam = g.beta > 0.0;
  const double ib = seam ? 0.5 / g.beta : 0.0;
  for (int i = 0; i < cnt; ++i) {
    double dx, dy, dz;
    Reflected rf;
    lookup_dir<kView>(dp, vp, vs, i, dx, dy, dz, rf);
    const double n = static_cast<double>(np[i]);
    const double r = std::sqrt(dx * dx + dy * dy + dz * dz);
    const double inv = 1.0 / (r < 1e-30 ? 1e-30 : r);
    const double z = dz * inv;
    b.x[i] = dx * inv;
    b.y[i] = dy * inv;
    b.own[i] = z < 0.0 ? 1.0 : 0.0;
    b.az[i] = z < 0.0 ? -z : z;
    b.a[i] = std::sqrt(3.0 / ((n < g.min_exp ? g.min_exp : n) + 2.0));
    double u = (b.az[i] + g.beta) * ib;
    u = u < 0.0 ? 0.0 : (u > 1.0 ? 1.0 : u);
    b.w_own[i] = seam ? u * u * (3.0 - 2.0 * u) : 1.0;
  }
}

// The loops are compiled separately with and without a view (so that each vectorises).
template <typename D>
TS_INLINE void block_prepare(const Geometry& g, const D* __restrict dp, const D* __restrict vp, int64_t vs,
                             const D* __restrict np, int cnt, ForwardBlock& b) {
  if (vp != nullptr) block_prepare_t<true>(g, dp, vp, vs, np, cnt, b);
  else block_prepare_t<false>(g, dp, vp, vs, np, cnt, b);
}

TS_INLINE void block_axis(const double* __restrict e0, const double* __restrict e1, int cnt, int32_t S,
                          int32_t* __restrict i0s, int32_t* __restrict i1s, double (*__restrict w)[kBlock]) {
  for (int i = 0; i < cnt; ++i) axis_cell_weights(e0[i], e1[i], S, i0s[i], i1s[i], w[0][i], w[1][i], w[2][i], w[3][i]);
}

// sin and cos of the half-angle of box k of a block: the lobe's, times the box's width factor,
// capped at max_half_angle (the single box of width 1 is not capped).
TS_INLINE void block_half_angle(const Geometry& g, int k, const ForwardBlock& b, int cnt, double* __restrict sa,
                                double* __restrict ca) {
  const double wid = g.wid[k];
  const double cap = wid == 1.0 ? std::numeric_limits<double>::infinity() : g.max_half;
  for (int i = 0; i < cnt; ++i) {
    double ak = b.a[i] * wid;
    ak = ak > cap ? cap : ak;
    sin_cos(ak, sa[i], ca[i]);
  }
}

TS_INLINE void block_boxes(const Geometry& g, int cnt, ForwardBlock& b) {
  const double half = 0.5 * static_cast<double>(g.S), Sd = static_cast<double>(g.S);
  const double nan = std::numeric_limits<double>::quiet_NaN();
  double e[4][kBlock];
  for (int k = 0; k < g.K; ++k) {
    double ca[kBlock], sa[kBlock];
    block_half_angle(g, k, b, cnt, sa, ca);
    for (int which = 0; which < 2; ++which) {
      const int j = which * g.K + k;
      // own face (which 0): z, w_own, face own; other face: -z, 1 - w_own, face 1 - own
      const double sign = which == 0 ? 1.0 : -1.0, base = which == 0 ? 0.0 : 1.0;
      const double wk = sign * g.wt[k], wk0 = base * g.wt[k], bad = which == 0 ? nan : 0.0;
      for (int i = 0; i < cnt; ++i) {
        const double zf = sign * b.az[i];
        const double den = zf + ca[i];
        const double inv = 1.0 / (den < g.min_den ? g.min_den : den);
        const double cs = b.x[i] * inv, ct = b.y[i] * inv, hs = sa[i] * inv;
        double h2 = hs * hs - g.texel2_4;
        h2 = h2 < g.hmin2 ? g.hmin2 : h2;
        const double h = std::sqrt(h2);
        double slo = cs - h, shi = cs + h, tlo = ct - h, thi = ct + h;
        slo = slo < -g.ext ? -g.ext : slo;
        tlo = tlo < -g.ext ? -g.ext : tlo;
        shi = shi > g.ext ? g.ext : shi;
        thi = thi > g.ext ? g.ext : thi;
        double x0 = slo * g.k + half, x1 = shi * g.k + half, y0 = half - thi * g.k, y1 = half - tlo * g.k;
        x0 = x0 < 0.0 ? 0.0 : (x0 > Sd ? Sd : x0);
        x1 = x1 < 0.0 ? 0.0 : (x1 > Sd ? Sd : x1);
        y0 = y0 < 0.0 ? 0.0 : (y0 > Sd ? Sd : y0);
        y1 = y1 < 0.0 ? 0.0 : (y1 > Sd ? Sd : y1);
        const bool valid = shi > slo && thi > tlo && x1 > x0 && y1 > y0;
        b.wgt[j][i] = valid ? wk0 + wk * b.w_own[i] : bad;
        // an invalid box reads harmless cells (its weight is 0 or NaN)
        e[0][i] = valid ? x0 : 0.0;
        e[1][i] = valid ? x1 : 1.0;
        e[2][i] = valid ? y0 : 0.0;
        e[3][i] = valid ? y1 : 1.0;
        b.face[j][i] = static_cast<int32_t>(base + sign * b.own[i]);
      }
      const int32_t S = static_cast<int32_t>(g.S);
      block_axis(e[0], e[1], cnt, S, b.ix0[j], b.ix1[j], b.wx[j]);
      block_axis(e[2], e[3], cnt, S, b.iy0[j], b.iy1[j], b.wy[j]);
    }
  }
}

// The tents of a block (block_boxes for the tent kernel): per tent j = which * K + k, its weight
// (as block_boxes), face and the 6 cells, weights and d(weights)/d(centre) of each axis
// (tent_axes; the derivatives with Grads). Centre X, Y and half-width H in texels; a tent whose
// support misses the face is not needed (its box is "invalid").
template <bool Grads>
TS_INLINE void block_tents(const Geometry& g, int cnt, ForwardBlock& b) {
  const double half = 0.5 * static_cast<double>(g.S), Sd = static_cast<double>(g.S);
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const int32_t S = static_cast<int32_t>(g.S);
  double X[kBlock], Y[kBlock], H[kBlock];
  for (int k = 0; k < g.K; ++k) {
    double ca[kBlock], sa[kBlock];
    block_half_angle(g, k, b, cnt, sa, ca);
    for (int which = 0; which < 2; ++which) {
      const int j = which * g.K + k;
      const double sign = which == 0 ? 1.0 : -1.0, base = which == 0 ? 0.0 : 1.0;
      const double wk = sign * g.wt[k], wk0 = base * g.wt[k], bad = which == 0 ? nan : 0.0;
      for (int i = 0; i < cnt; ++i) {
        const double zf = sign * b.az[i];
        const double den = zf + ca[i];
        const double inv = 1.0 / (den < g.min_den ? g.min_den : den);
        const double cs = b.x[i] * inv, ct = b.y[i] * inv, hs = sa[i] * inv;
        double h2 = hs * hs - g.texel2_4;
        h2 = h2 < g.hmin2 ? g.hmin2 : h2;
        const double h = std::sqrt(h2) * g.k, x = cs * g.k + half, y = half - ct * g.k;
        const bool valid = x - h < Sd && x + h > 0.0 && y - h < Sd && y + h > 0.0;
        b.wgt[j][i] = valid ? wk0 + wk * b.w_own[i] : bad;
        X[i] = valid ? x : 1.0;
        Y[i] = valid ? y : 1.0;
        H[i] = valid ? h : 0.5;
        b.face[j][i] = static_cast<int32_t>(base + sign * b.own[i]);
      }
      tent_axes<Grads, kBlock>(X, H, cnt, S, b.tix[j], b.twx[j], b.tdx[j]);
      tent_axes<Grads, kBlock>(Y, H, cnt, S, b.tiy[j], b.twy[j], b.tdy[j]);
    }
  }
}

// The 6 cells of a tent along one axis: offsets (table units) and weights.
struct TentCells {
  int64_t i[6];
  double w[6], d[6];
};

// d(tap)/dH of a tent axis's 6 cells (taps X - H, X, X + H, two cells each).
constexpr double kTapDH[6] = {-1.0, -1.0, 0.0, 0.0, 1.0, 1.0};

TS_INLINE void tent_cells(const ForwardBlock& b, int j, int i, int64_t ldc, int64_t cp, bool grads, TentCells& ax,
                          TentCells& ay) {
  for (int e = 0; e < 6; ++e) {
    ax.i[e] = b.tix[j][e][i] * cp;
    ax.w[e] = b.twx[j][e][i];
    ay.i[e] = b.tiy[j][e][i] * ldc;
    ay.w[e] = b.twy[j][e][i];
    ax.d[e] = grads ? b.tdx[j][e][i] : 0.0;
    ay.d[e] = grads ? b.tdy[j][e][i] : 0.0;
  }
}

// The sums of tent_read_v over the six rows: s = (value, d/dX, d/dH along x, d/dY, d/dH along y) from
// NX vectors V of a row (at offsets ox, weights wx, d(weights)/dX dx and d(weights)/dH hx: scalars
// or vectors W).
template <typename V, int NX, typename W>
TS_INLINE void tent_sums(const double* tab, const int64_t* ox, const W* wx, const W* dx, const W* hx,
                         const TentCells& ay, bool grads, V s[5]) {
  constexpr int VW = static_cast<int>(sizeof(V) / sizeof(double));
  for (int k = 0; k < 5; ++k) s[k] = V{};
  for (int b = 0; b < 6; ++b) {
    const double* row = tab + ay.i[b];
    V r = {}, rX = {}, rH = {};
    for (int a = 0; a < NX; ++a) {
      const V p = loadu<VW>(row + ox[a]);
      r += wx[a] * p;
      if (grads) {
        rX += dx[a] * p;
        rH += hx[a] * p;
      }
    }
    s[0] += ay.w[b] * r;
    if (grads) {
      s[1] += ay.w[b] * rX;
      s[2] += ay.w[b] * rH;
      s[3] += ay.d[b] * r;
      s[4] += (kTapDH[b] * ay.d[b]) * r;
    }
  }
}

// The tent integral (times H^2) of NV * 4 channels and, with grads, its derivatives with respect
// to the centre X, Y and the half-width H (d[0..2], texel units). At AVX-512 with one group of
// four channels, the two cells of a tap (cells 2a and 2a + 1, adjacent in a row) are one 8-lane
// vector: half the loads and multiply-adds.
template <Simd L, int NV>
TS_INLINE void tent_read_v(const double* tab, const TentCells& ax, const TentCells& ay, v4d* __restrict v,
                           v4d (*__restrict d)[NV], bool grads) {
  if constexpr (L == Simd::Avx512 && NV == 1) {
    int64_t ox[3];
    v8d wx[3], dx[3], hx[3], s[5];
    for (int a = 0; a < 3; ++a) {
      ox[a] = ax.i[2 * a];
      wx[a] = halves(ax.w[2 * a], ax.w[2 * a + 1]);
      if (grads) {
        dx[a] = halves(ax.d[2 * a], ax.d[2 * a + 1]);
        hx[a] = kTapDH[2 * a] * dx[a];
      }
    }
    tent_sums<v8d, 3>(tab, ox, wx, dx, hx, ay, grads, s);
    v[0] = add_halves(s[0]);
    if (grads) {
      d[0][0] = add_halves(s[1]);
      d[1][0] = add_halves(s[3]);
      d[2][0] = add_halves(s[2] + s[4]);
    }
    return;
  }
  double hx[6];
  if (grads)
    for (int a = 0; a < 6; ++a) hx[a] = kTapDH[a] * ax.d[a];
  for (int q = 0; q < NV; ++q) {
    v4d s[5];
    tent_sums<v4d, 6>(tab + 4 * q, ax.i, ax.w, ax.d, hx, ay, grads, s);
    v[q] = s[0];
    if (grads) {
      d[0][q] = s[1];
      d[1][q] = s[3];
      d[2][q] = s[2] + s[4];
    }
  }
}

// The adjoint of tent_read_v: add q times its derivative with respect to the table (at AVX-512
// with one group, a tap's two cells as one 8-lane vector).
template <Simd L, int NV>
TS_INLINE void tent_scatter_v(double* tab, const TentCells& ax, const TentCells& ay, const v4d* __restrict qv) {
  if constexpr (L == Simd::Avx512 && NV == 1) {
    const v8d q2 = concat4(qv[0], qv[0]);
    v8d wx[3];
    for (int a = 0; a < 3; ++a) wx[a] = halves(ax.w[2 * a], ax.w[2 * a + 1]);
    for (int b = 0; b < 6; ++b) {
      double* row = tab + ay.i[b];
      for (int a = 0; a < 3; ++a) {
        double* p = row + ax.i[2 * a];
        storeu<8>(p, loadu<8>(p) + (ay.w[b] * wx[a]) * q2);
      }
    }
    return;
  }
  for (int b = 0; b < 6; ++b) {
    double* row = tab + ay.i[b];
    for (int a = 0; a < 6; ++a) {
      const double w = ay.w[b] * ax.w[a];
      double* p = row + ax.i[a];
      for (int k = 0; k < NV; ++k) store4(p + 4 * k, load4(p + 4 * k) + w * qv[k]);
    }
  }
}

// Box integral of NV * 4 channels at the cells with offsets (ox, oy) and weights (wx, wy); the
// four rows are summed independently (short dependency chains).
template <int NV>
TS_INLINE void box_read_v(const double* tab, const int64_t ox[4], const int64_t oy[4], const double wx[4],
                          const double wy[4], v4d* __restrict v) {
  for (int q = 0; q < NV; ++q) {
    v4d r[4];
    for (int b = 0; b < 4; ++b) {
      const double* row = tab + oy[b] + 4 * q;
      r[b] = (wx[0] * load4(row + ox[0]) + wx[1] * load4(row + ox[1])) +
             (wx[2] * load4(row + ox[2]) + wx[3] * load4(row + ox[3]));
    }
    v[q] = (wy[0] * r[0] + wy[1] * r[1]) + (wy[2] * r[2] + wy[3] * r[3]);
  }
}

template <Simd L, int G, typename D, typename F>
TS_INLINE void forward_range(const Args& a, const double* tab, const D* dp, const D* np, F* op, int64_t q0,
                             int64_t q1) {
  constexpr int NV = G / 4;
  const Geometry& g = a.g;
  const int64_t C = a.C, P = a.P, cp = a.cp, ldc = g.M * cp, face_size = g.M * ldc;
  const D* vp = a.view.defined() ? a.view.const_data_ptr<D>() : nullptr;
  const int64_t vs = a.Pv == 1 ? 0 : 3;
  const int nbox = 2 * g.K;
  const bool one_group = cp == G;  // C + 1 <= G: the accumulators stay in registers
  std::vector<double> res(cp), v(cp);
  std::unique_ptr<ForwardBlock> blk(new ForwardBlock);
  ForwardBlock& b = *blk;
  for (int64_t q = q0; q < q1;) {
    // a block stays within one batch item
    const int64_t n = q / P, s0 = q % P;
    const int cnt = static_cast<int>(std::min<int64_t>({kBlock, q1 - q, P - s0}));
    const D* vb = vp ? vp + 3 * n * a.Pv + vs * s0 : nullptr;
    block_prepare(g, dp + 3 * q, vb, vs, np + q, cnt, b);
    if (g.tent) block_tents<false>(g, cnt, b);
    else block_boxes(g, cnt, b);
    for (int i = 0; i < cnt; ++i) {
      v4d acc[NV] = {};
      if (!one_group) std::fill(res.begin(), res.end(), 0.0);
      for (int j = 0; j < nbox; ++j) {
        const double w = b.wgt[j][i];
        if (w == 0.0) continue;
        const double* T = tab + (n * 2 + b.face[j][i]) * face_size;
        if (g.tent) {
          TentCells ax, ay;
          tent_cells(b, j, i, ldc, cp, false, ax, ay);
          if (one_group) {
            v4d val[NV];
            tent_read_v<L, NV>(T, ax, ay, val, nullptr, false);
            if (!(val[0][0] > 0.0) && w == w) continue;
            const double f = w / val[0][0];
            for (int k = 0; k < NV; ++k) acc[k] += f * val[k];
          } else {
            for (int64_t c0 = 0; c0 < cp; c0 += G) {
              v4d val[NV];
              tent_read_v<L, NV>(T + c0, ax, ay, val, nullptr, false);
              for (int k = 0; k < NV; ++k) store4(v.data() + c0 + 4 * k, val[k]);
            }
            if (!(v[0] > 0.0) && w == w) continue;
            const double f = w / v[0];
            for (int64_t c = 1; c <= C; ++c) res[c] += f * v[c];
          }
          continue;
        }
        const int64_t x1 = b.ix1[j][i], x0 = b.ix0[j][i], y1 = b.iy1[j][i], y0 = b.iy0[j][i];
        const int64_t ox[4] = {x1 * cp, (x1 + 1) * cp, x0 * cp, (x0 + 1) * cp};
        const int64_t oy[4] = {y1 * ldc, (y1 + 1) * ldc, y0 * ldc, (y0 + 1) * ldc};
        const double wx[4] = {b.wx[j][0][i], b.wx[j][1][i], b.wx[j][2][i], b.wx[j][3][i]};
        const double wy[4] = {b.wy[j][0][i], b.wy[j][1][i], b.wy[j][2][i], b.wy[j][3][i]};
        if (one_group) {
          v4d val[NV];
          box_read_v<NV>(T, ox, oy, wx, wy, val);
          // a sliver at the face's edge whose dw rounds to <= 0 is skipped (NaN weights propagate)
          if (!(val[0][0] > 0.0) && w == w) continue;
          const double f = w / val[0][0];
          for (int k = 0; k < NV; ++k) acc[k] += f * val[k];
        } else {
          for (int64_t c0 = 0; c0 < cp; c0 += G) {
            v4d val[NV];
            box_read_v<NV>(T + c0, ox, oy, wx, wy, val);
            for (int k = 0; k < NV; ++k) store4(v.data() + c0 + 4 * k, val[k]);
          }
          if (!(v[0] > 0.0) && w == w) continue;
          const double f = w / v[0];
          for (int64_t c = 1; c <= C; ++c) res[c] += f * v[c];
        }
      }
      double r1[G];
      for (int k = 0; k < NV; ++k) store4(r1 + 4 * k, acc[k]);
      const double* out = one_group ? r1 : res.data();
      for (int64_t c = 0; c < C; ++c) op[(n * C + c) * P + s0 + i] = static_cast<F>(out[1 + c]);
    }
    q += cnt;
  }
}

template <int G>
struct ForwardRange {
  template <Simd L, typename D, typename F>
  TS_INLINE static void run(const Args& a, const double* tab, const D* dp, const D* np, F* op, int64_t q0, int64_t q1) {
    forward_range<L, G>(a, tab, dp, np, op, q0, q1);
  }
};

template <int G, typename D, typename F>
void lookups_forward(const Args& a, const double* tab, const D* dp, const D* np, F* op) {
  const Simd level = kernel_level();
  at::parallel_for(0, a.N * a.P, 256, [&](int64_t q0, int64_t q1) {
    dispatch<ForwardRange<G>>(level, a, tab, dp, np, op, q0, q1);
  });
}

template <bool kTent>
std::tuple<at::Tensor, at::Tensor> glossy_lookup_cpu(const at::Tensor& faces, const at::Tensor& solid_angle,
                                                     const at::Tensor& directions, const at::Tensor& exponent,
                                                     double extent, double seam_band, double min_box_texels,
                                                     double max_half_angle, double min_den,
                                                     at::ArrayRef<double> widths, at::ArrayRef<double> weights,
                                                     const c10::optional<at::Tensor>& view) {
  Args a = check_args(faces, solid_angle, directions, exponent, extent, seam_band, min_box_texels, max_half_angle,
                      min_den, widths, weights, view, kTent ? "_glossy_tent_lookup" : "_glossy_lookup", kTent);
  const int64_t M = a.g.M;
  at::Tensor table = at::empty({a.N, 2, M, M, a.cp}, faces.options().dtype(at::kDouble));
  at::Tensor out = at::empty({a.N, a.C, a.P}, faces.options());
  if (table.numel() == 0) return {out, table};
  double* tp = table.mutable_data_ptr<double>();
  AT_DISPATCH_FLOATING_TYPES(faces.scalar_type(), "glossy_lookup_cpu", [&] {
    using face_t = scalar_t;
    if (kTent)
      build_tent_tables<face_t>(a.N, a.C, a.g.S, a.cp, a.faces.const_data_ptr<face_t>(),
                                a.solid_angle.const_data_ptr<double>(), tp);
    else
      build_tables<face_t>(a, a.faces.const_data_ptr<face_t>(), a.solid_angle.const_data_ptr<double>(), tp);
    if (out.numel() == 0) return;
    const double* dp = a.directions.const_data_ptr<double>();
    const double* np = a.exponent.const_data_ptr<double>();
    face_t* op = out.mutable_data_ptr<face_t>();
    if (a.group == 4) lookups_forward<4>(a, tp, dp, np, op);
    else lookups_forward<8>(a, tp, dp, np, op);
  });
  return {out, table};
}

// The backward pass of a block, in three phases like the forward: (A) the forward geometry
// (block_prepare, block_boxes); (B) per direction, the box reads with their edge derivatives, the
// scatter of the table gradient and dL/d(edges) of every box and dL/d(w_own); (C) the adjoint of
// the geometry (block_adjoint), vectorised across directions like (A).
struct BackwardBlock {
  double ge[kMaxBoxes][4][kBlock];  // dL/d(x0, x1, y0, y1) of each box; of a tent, dL/d(X, Y, H)
  double gw[kBlock];                // dL/d(w_own)
};

// Reverse mode through block_prepare and block_boxes (the same arithmetic, recomputed): the
// gradients of the directions (before normalisation) and of the exponents. torch.clamp's
// convention: a value equal to a bound keeps its derivative.
template <bool kView, typename D>
TS_INLINE void block_adjoint_t(const Geometry& g, const D* __restrict dp, const D* __restrict vp, int64_t vs,
                               const D* __restrict np, int cnt, const ForwardBlock& b, const BackwardBlock& bb,
                               D* __restrict gdp, D* __restrict gnp) {
  const double half = 0.5 * static_cast<double>(g.S), Sd = static_cast<double>(g.S);
  const bool seam = g.beta > 0.0;
  const double ib = seam ? 0.5 / g.beta : 0.0;
  double gx[kBlock], gy[kBlock], gaz[kBlock], ga[kBlock];
  for (int i = 0; i < cnt; ++i) {
    const double u = (b.az[i] + g.beta) * ib;
    const bool inside = seam && u >= 0.0 && u <= 1.0;
    gx[i] = gy[i] = ga[i] = 0.0;
    gaz[i] = inside ? bb.gw[i] * 6.0 * u * (1.0 - u) * ib : 0.0;  // w_own = smoothstep(u)
  }
  for (int k = 0; k < g.K; ++k) {
    const double wid = g.wid[k];
    const double cap = wid == 1.0 ? std::numeric_limits<double>::infinity() : g.max_half;
    double ca[kBlock], sa[kBlock], gak[kBlock] = {};
    block_half_angle(g, k, b, cnt, sa, ca);
    for (int which = 0; which < 2 && g.tent; ++which) {
      const int j = which * g.K + k;
      const double sign = which == 0 ? 1.0 : -1.0;
      for (int i = 0; i < cnt; ++i) {
        const double zf = sign * b.az[i];
        const double den = zf + ca[i];
        const bool den_free = den >= g.min_den;
        const double inv = 1.0 / (den_free ? den : g.min_den);
        const double cs = b.x[i] * inv, ct = b.y[i] * inv, hs = sa[i] * inv;
        const double h2 = hs * hs - g.texel2_4;
        const bool h_free = h2 >= g.hmin2;
        const double h = std::sqrt(h_free ? h2 : g.hmin2);
        const double X = cs * g.k + half, Y = half - ct * g.k, H = h * g.k;
        const bool valid = X - H < Sd && X + H > 0.0 && Y - H < Sd && Y + H > 0.0;
        const double gcs = bb.ge[j][0][i] * g.k, gct = -bb.ge[j][1][i] * g.k, gh = bb.ge[j][2][i] * g.k;
        const double ghs = h_free ? gh * hs / h : 0.0;
        const double ginv = gcs * b.x[i] + gct * b.y[i] + ghs * sa[i];
        const double gden = den_free ? -ginv * inv * inv : 0.0;
        gx[i] += valid ? gcs * inv : 0.0;
        gy[i] += valid ? gct * inv : 0.0;
        gaz[i] += valid ? sign * gden : 0.0;
        gak[i] += valid ? ghs * inv * ca[i] - gden * sa[i] : 0.0;
      }
    }
    for (int which = 0; which < 2 && !g.tent; ++which) {
      const int j = which * g.K + k;
      const double sign = which == 0 ? 1.0 : -1.0;
      for (int i = 0; i < cnt; ++i) {
        const double zf = sign * b.az[i];
        const double den = zf + ca[i];
        const bool den_free = den >= g.min_den;
        const double inv = 1.0 / (den_free ? den : g.min_den);
        const double cs = b.x[i] * inv, ct = b.y[i] * inv, hs = sa[i] * inv;
        const double h2 = hs * hs - g.texel2_4;
        const bool h_free = h2 >= g.hmin2;
        const double h = std::sqrt(h_free ? h2 : g.hmin2);
        const double slo = cs - h, shi = cs + h, tlo = ct - h, thi = ct + h;
        const double cslo = slo < -g.ext ? -g.ext : slo, cshi = shi > g.ext ? g.ext : shi;
        const double ctlo = tlo < -g.ext ? -g.ext : tlo, cthi = thi > g.ext ? g.ext : thi;
        const double x0 = cslo * g.k + half, x1 = cshi * g.k + half, y0 = half - cthi * g.k, y1 = half - ctlo * g.k;
        const bool valid = cshi > cslo && cthi > ctlo;
        const double k0 = (x0 >= 0.0 && x0 <= Sd) ? g.k : 0.0, k1 = (x1 >= 0.0 && x1 <= Sd) ? g.k : 0.0;
        const double k2 = (y0 >= 0.0 && y0 <= Sd) ? g.k : 0.0, k3 = (y1 >= 0.0 && y1 <= Sd) ? g.k : 0.0;
        const double gA = slo >= -g.ext ? bb.ge[j][0][i] * k0 : 0.0;   // d/d(cs - h)
        const double gB = shi <= g.ext ? bb.ge[j][1][i] * k1 : 0.0;    // d/d(cs + h)
        const double gD = thi <= g.ext ? -bb.ge[j][2][i] * k2 : 0.0;   // d/d(ct + h)
        const double gC = tlo >= -g.ext ? -bb.ge[j][3][i] * k3 : 0.0;  // d/d(ct - h)
        const double gcs = gA + gB, gct = gC + gD, gh = (gB - gA) + (gD - gC);
        const double ghs = h_free ? gh * hs / h : 0.0;
        const double ginv = gcs * b.x[i] + gct * b.y[i] + ghs * sa[i];
        const double gden = den_free ? -ginv * inv * inv : 0.0;
        gx[i] += valid ? gcs * inv : 0.0;
        gy[i] += valid ? gct * inv : 0.0;
        gaz[i] += valid ? sign * gden : 0.0;
        gak[i] += valid ? ghs * inv * ca[i] - gden * sa[i] : 0.0;  // d sin = cos, d cos = -sin
      }
    }
    for (int i = 0; i < cnt; ++i) ga[i] += b.a[i] * wid > cap ? 0.0 : gak[i] * wid;
  }
  for (int i = 0; i < cnt; ++i) {
    double dx, dy, dz;
    Reflected rf;
    lookup_dir<kView>(dp, vp, vs, i, dx, dy, dz, rf);
    const double n = static_cast<double>(np[i]);
    const double nc = n < g.min_exp ? g.min_exp : n;
    gnp[i] = static_cast<D>(n >= g.min_exp ? ga[i] * (-0.5 * b.a[i] / (nc + 2.0)) : 0.0);
    // az = |z| (derivative 0 at z = 0, as torch.abs)
    const double gz = b.own[i] > 0.0 ? -gaz[i] : (b.az[i] > 0.0 ? gaz[i] : 0.0);
    const double r = std::sqrt(dx * dx + dy * dy + dz * dz);
    const bool big = r >= 1e-30;
    const double z = b.own[i] > 0.0 ? -b.az[i] : b.az[i];
    const double dot = big ? b.x[i] * gx[i] + b.y[i] * gy[i] + z * gz : 0.0;
    const double inv = 1.0 / (big ? r : 1e-30);
    const double grx = (gx[i] - b.x[i] * dot) * inv, gry = (gy[i] - b.y[i] * dot) * inv,
                 grz = (gz - z * dot) * inv;
    if constexpr (!kView) {
      gdp[3 * i] = static_cast<D>(grx);
      gdp[3 * i + 1] = static_cast<D>(gry);
      gdp[3 * i + 2] = static_cast<D>(grz);
    } else {
      // r = v - 2 s n, s = (v . n) / (n . n): dL/dn = -2 (s g + (g . n) / (n . n) r)
      const double nx = static_cast<double>(dp[3 * i]), ny = static_cast<double>(dp[3 * i + 1]),
                   nz = static_cast<double>(dp[3 * i + 2]);
      const double gn = (grx * nx + gry * ny + grz * nz) / rf.nn;
      gdp[3 * i] = static_cast<D>(-2.0 * (rf.s * grx + gn * dx));
      gdp[3 * i + 1] = static_cast<D>(-2.0 * (rf.s * gry + gn * dy));
      gdp[3 * i + 2] = static_cast<D>(-2.0 * (rf.s * grz + gn * dz));
    }
  }
}

template <typename D>
TS_INLINE void block_adjoint(const Geometry& g, const D* __restrict dp, const D* __restrict vp, int64_t vs,
                             const D* __restrict np, int cnt, const ForwardBlock& b, const BackwardBlock& bb,
                             D* __restrict gdp, D* __restrict gnp) {
  if (vp != nullptr) block_adjoint_t<true>(g, dp, vp, vs, np, cnt, b, bb, gdp, gnp);
  else block_adjoint_t<false>(g, dp, vp, vs, np, cnt, b, bb, gdp, gnp);
}

// The output gradient of lookup s of item n in lanes 1..C of the cells gv (lane 0 and the padding
// 0), built in registers (a vector load of gc, stored a lane at a time, cannot take its lanes
// from the pending stores and waits for them to reach the cache).
template <int NV>
TS_INLINE void out_grad(const double* gp, int64_t n, int64_t C, int64_t P, int64_t s, v4d* gv) {
  for (int kk = 0; kk < NV; ++kk) {
    gv[kk] = v4d{};
    for (int l = 0; l < 4; ++l) {
      const int64_t c = 4 * kk + l - 1;
      if (c >= 0 && c < C) gv[kk][l] = gp[(n * C + c) * P + s];
    }
  }
}

// The adjoint of one lookup's normalised read in registers (one group): from its cells val (lane 0
// the weight integral Iw) and the output gradient gv, adds wt * dL/dw to dW and sets qv, the weights
// its table gradient and its read's derivatives take. False where the lookup has no weight (Iw <= 0).
template <int NV>
TS_INLINE bool read_adjoint(const v4d* val, const v4d* gv, double w, double wt, double& dW, v4d* qv) {
  const double Iw = val[0][0];
  if (!(Iw > 0.0)) return false;
  const double f = w / Iw;
  v4d acc = {};
  for (int kk = 0; kk < NV; ++kk) acc += gv[kk] * val[kk];
  const double dot = (acc[0] + acc[1]) + (acc[2] + acc[3]);
  dW += wt * dot / Iw;
  for (int kk = 0; kk < NV; ++kk) qv[kk] = f * gv[kk];
  qv[0][0] = -f * dot / Iw;
  return true;
}

// The sum over the lanes of q times d.
template <int NV>
TS_INLINE double lanes_dot(const v4d* q, const v4d* d) {
  v4d se = {};
  for (int kk = 0; kk < NV; ++kk) se += q[kk] * d[kk];
  return (se[0] + se[1]) + (se[2] + se[3]);
}

template <Simd L, int G, typename D>
TS_INLINE void backward_chunks(const Args& a, const double* tab, const double* gp, const D* dp, const D* np,
                               const std::vector<double*>& gtabs, D* gdp, D* gnp, int64_t t0, int64_t t1) {
  const Geometry& g = a.g;
  const int64_t C = a.C, P = a.P, cp = a.cp, ldc = g.M * cp, face_size = g.M * ldc;
  const int64_t total = a.N * P, chunks = static_cast<int64_t>(gtabs.size());
  const bool geo = gdp != nullptr;  // directions and exponents together (their grads share the work)
  const D* vp = a.view.defined() ? a.view.const_data_ptr<D>() : nullptr;
  const int64_t vs = a.Pv == 1 ? 0 : 3;
  const int nbox = 2 * g.K;
  const double nan = std::numeric_limits<double>::quiet_NaN();
  std::vector<double> gc(cp, 0.0), v(cp), q(cp, 0.0), dv(4 * cp);  // gc: the output gradient at channels 1..C
  std::unique_ptr<ForwardBlock> blk(new ForwardBlock);
  std::unique_ptr<BackwardBlock> bblk(new BackwardBlock);
  ForwardBlock& b = *blk;
  BackwardBlock& bb = *bblk;
  for (int64_t t = t0; t < t1; ++t) {
    double* Gt = gtabs[t];
    const int64_t q1 = total * (t + 1) / chunks;
    for (int64_t qb = total * t / chunks; qb < q1;) {
      const int64_t n = qb / P, s0 = qb % P;
      const int cnt = static_cast<int>(std::min<int64_t>({kBlock, q1 - qb, P - s0}));
      const D* vb = vp ? vp + 3 * n * a.Pv + vs * s0 : nullptr;
      block_prepare(g, dp + 3 * qb, vb, vs, np + qb, cnt, b);
      if (g.tent) block_tents<true>(g, cnt, b);
      else block_boxes(g, cnt, b);
      for (int i = 0; i < cnt; ++i) {
        bool any = false;
        for (int64_t c = 0; c < C; ++c) {
          gc[1 + c] = gp[(n * C + c) * P + s0 + i];
          any |= gc[1 + c] != 0.0;
        }
        double dW[2] = {0.0, 0.0};
        for (int j = 0; j < nbox; ++j) {
          for (int e = 0; e < 4; ++e) bb.ge[j][e][i] = 0.0;
          const double w = b.wgt[j][i];
          if (!any || w == 0.0) continue;
          if (w != w) {  // a NaN input: NaN gradients
            for (int e = 0; e < 4; ++e) bb.ge[j][e][i] = nan;
            continue;
          }
          const int which = j / g.K, k = j % g.K;
          const int64_t fo = (n * 2 + b.face[j][i]) * face_size;
          constexpr int NV = G / 4;
          if (g.tent) {
            TentCells tx, ty;
            tent_cells(b, j, i, ldc, cp, geo, tx, ty);
            if (cp == G) {  // one group: everything in registers
              v4d val[NV], dd[3][NV], gv[NV], qv[NV];
              out_grad<NV>(gp, n, C, P, s0 + i, gv);
              tent_read_v<L, NV>(tab + fo, tx, ty, val, dd, geo);
              if (!read_adjoint<NV>(val, gv, w, g.wt[k], dW[which], qv)) continue;
              if (Gt) tent_scatter_v<L, NV>(Gt + fo, tx, ty, qv);
              if (geo)
                for (int e = 0; e < 3; ++e) bb.ge[j][e][i] = lanes_dot<NV>(qv, dd[e]);
              continue;
            }
            for (int64_t c0 = 0; c0 < cp; c0 += G) {
              v4d val[NV], dd[3][NV];
              tent_read_v<L, NV>(tab + fo + c0, tx, ty, val, dd, geo);
              for (int kk = 0; kk < NV; ++kk) {
                store4(v.data() + c0 + 4 * kk, val[kk]);
                if (geo)
                  for (int e = 0; e < 3; ++e) store4(dv.data() + e * cp + c0 + 4 * kk, dd[e][kk]);
              }
            }
            const double Iw = v[0];
            if (!(Iw > 0.0)) continue;
            const double f = w / Iw;
            double dot = 0.0;
            for (int64_t c = 1; c <= C; ++c) dot += gc[c] * v[c];
            dW[which] += g.wt[k] * dot / Iw;
            q[0] = -f * dot / Iw;
            for (int64_t c = 1; c <= C; ++c) q[c] = f * gc[c];
            if (Gt)
              for (int64_t c0 = 0; c0 < cp; c0 += G) {
                v4d qv[NV];
                for (int kk = 0; kk < NV; ++kk) qv[kk] = load4(q.data() + c0 + 4 * kk);
                tent_scatter_v<L, NV>(Gt + fo + c0, tx, ty, qv);
              }
            if (geo)
              for (int e = 0; e < 3; ++e) {
                double se = 0.0;
                for (int64_t c = 0; c <= C; ++c) se += q[c] * dv[e * cp + c];
                bb.ge[j][e][i] = se;
              }
            continue;
          }
          AxisCells ax, ay;
          ax.i[0] = b.ix1[j][i];
          ax.i[1] = b.ix1[j][i] + 1;
          ax.i[2] = b.ix0[j][i];
          ax.i[3] = b.ix0[j][i] + 1;
          ay.i[0] = b.iy1[j][i];
          ay.i[1] = b.iy1[j][i] + 1;
          ay.i[2] = b.iy0[j][i];
          ay.i[3] = b.iy0[j][i] + 1;
          for (int e = 0; e < 4; ++e) {
            ax.w[e] = b.wx[j][e][i];
            ay.w[e] = b.wy[j][e][i];
          }
          if (cp == G) {  // one group: everything in registers
            v4d val[NV], dd[4][NV], gv[NV], qv[NV];
            out_grad<NV>(gp, n, C, P, s0 + i, gv);
            box_read_grad_v<NV>(tab + fo, ldc, cp, ax, ay, val, dd, geo);
            if (!read_adjoint<NV>(val, gv, w, g.wt[k], dW[which], qv)) continue;
            if (Gt) box_scatter_v<NV>(Gt + fo, ldc, cp, ax, ay, qv);
            if (geo)
              for (int e = 0; e < 4; ++e) bb.ge[j][e][i] = lanes_dot<NV>(qv, dd[e]);
            continue;
          }
          for (int64_t c0 = 0; c0 < cp; c0 += G) {
            v4d val[NV], dd[4][NV];
            box_read_grad_v<NV>(tab + fo + c0, ldc, cp, ax, ay, val, dd, geo);
            for (int kk = 0; kk < NV; ++kk) {
              store4(v.data() + c0 + 4 * kk, val[kk]);
              for (int e = 0; e < 4; ++e) store4(dv.data() + e * cp + c0 + 4 * kk, dd[e][kk]);
            }
          }
          const double Iw = v[0];
          if (!(Iw > 0.0)) continue;
          const double f = w / Iw;
          double dot = 0.0;
          for (int64_t c = 1; c <= C; ++c) dot += gc[c] * v[c];
          dW[which] += g.wt[k] * dot / Iw;
          q[0] = -f * dot / Iw;
          for (int64_t c = 1; c <= C; ++c) q[c] = f * gc[c];
          if (Gt)
            for (int64_t c0 = 0; c0 < cp; c0 += G) {
              v4d qv[NV];
              for (int kk = 0; kk < NV; ++kk) qv[kk] = load4(q.data() + c0 + 4 * kk);
              box_scatter_v<NV>(Gt + fo + c0, ldc, cp, ax, ay, qv);
            }
          if (geo) {
            for (int e = 0; e < 4; ++e) {
              double s = 0.0;
              for (int64_t c = 0; c <= C; ++c) s += q[c] * dv[e * cp + c];
              bb.ge[j][e][i] = s;
            }
          }
        }
        bb.gw[i] = dW[0] - dW[1];
      }
      if (geo) block_adjoint(g, dp + 3 * qb, vb, vs, np + qb, cnt, b, bb, gdp + 3 * qb, gnp + qb);
      qb += cnt;
    }
  }
}

template <int G>
struct BackwardChunks {
  template <Simd L, typename D>
  TS_INLINE static void run(const Args& a, const double* tab, const double* gp, const D* dp, const D* np,
                            const std::vector<double*>& gtabs, D* gdp, D* gnp, int64_t t0, int64_t t1) {
    backward_chunks<L, G>(a, tab, gp, dp, np, gtabs, gdp, gnp, t0, t1);
  }
};

template <int G, typename D>
void lookups_backward(const Args& a, const double* tab, const double* gp, const D* dp, const D* np,
                      const std::vector<double*>& gtabs, D* gdp, D* gnp) {
  const Simd level = kernel_level();
  at::parallel_for(0, static_cast<int64_t>(gtabs.size()), 1, [&](int64_t t0, int64_t t1) {
    dispatch<BackwardChunks<G>>(level, a, tab, gp, dp, np, gtabs, gdp, gnp, t0, t1);
  });
}

// grad_faces[n, f, c, i, j] = dw[i, j] * sum over table cells (u, v) > (i, j) of G[n, f, u, v, 1 + c].
template <typename F>
void reverse_tables(const Args& a, const double* G, const double* sa, F* gf) {
  const int64_t S = a.g.S, C = a.C, cp = a.cp, ldc = (S + 1) * cp, face_size = (S + 1) * ldc;
  at::parallel_for(0, a.N * 2, 1, [&](int64_t f0, int64_t f1) {
    std::vector<double> col((S + 1) * cp), run(cp);
    for (int64_t nf = f0; nf < f1; ++nf) {
      const double* T = G + nf * face_size;
      F* dst = gf + nf * C * S * S;
      std::fill(col.begin(), col.end(), 0.0);
      for (int64_t u = S; u >= 1; --u) {
        std::fill(run.begin(), run.end(), 0.0);
        for (int64_t v = S; v >= 1; --v) {
          const double* cell = T + u * ldc + v * cp;
          double* acc = col.data() + v * cp;
          for (int64_t c = 0; c < cp; ++c) {
            run[c] += cell[c];
            acc[c] += run[c];
          }
          const double w = sa[(u - 1) * S + (v - 1)];
          for (int64_t c = 0; c < C; ++c) dst[(c * S + (u - 1)) * S + (v - 1)] = static_cast<F>(w * acc[1 + c]);
        }
      }
    }
  });
}

template <bool kTent>
std::tuple<at::Tensor, at::Tensor, at::Tensor> glossy_lookup_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& faces, const at::Tensor& table, const at::Tensor& solid_angle,
    const at::Tensor& directions, const at::Tensor& exponent, double extent, double seam_band, double min_box_texels,
    double max_half_angle, double min_den, at::ArrayRef<double> widths, at::ArrayRef<double> weights,
    const c10::optional<at::Tensor>& view, std::array<bool, 3> mask) {
  Args a = check_args(faces, solid_angle, directions, exponent, extent, seam_band, min_box_texels, max_half_angle,
                      min_den, widths, weights, view,
                      kTent ? "_glossy_tent_lookup_backward" : "_glossy_lookup_backward", kTent);
  const int64_t M = a.g.M;
  check_glossy_backward(grad_in, table, a.N, a.C, a.P, a.g.S, kTent);
  const std::vector<int64_t> tshape{a.N, 2, M, M, a.cp};
  const at::Tensor grad = grad_in.to(at::kDouble).contiguous();
  const at::Tensor tab = table.contiguous();
  at::Tensor g_faces = mask[0] ? at::empty(faces.sizes(), faces.options()) : at::empty({0}, faces.options());
  // the direction and exponent gradients come out of one adjoint pass: both are computed if either is asked for
  const bool geo = mask[1] || mask[2];
  const auto f64 = directions.options().dtype(at::kDouble);
  at::Tensor g_dir = geo ? at::empty(directions.sizes(), f64) : at::empty({0}, f64);
  at::Tensor g_exp = geo ? at::empty(exponent.sizes(), f64) : at::empty({0}, f64);
  const int64_t total = a.N * a.P;
  if (!(mask[0] || mask[1] || mask[2]))
    return {g_faces, at::empty({0}, directions.options()), at::empty({0}, exponent.options())};
  // The table gradient is a scatter: chunk t of the lookups adds into buffer t and the buffers
  // are summed in chunk order. The chunks depend only on the thread count (and the sizes), so the
  // result is deterministic for a given thread count.
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), total / 4096));
  std::vector<at::Tensor> bufs;
  std::vector<double*> gtabs(chunks, nullptr);
  if (mask[0]) {
    for (int64_t t = 0; t < chunks; ++t) {
      bufs.push_back(at::zeros(tshape, tab.options()));
      gtabs[t] = bufs.back().mutable_data_ptr<double>();
    }
  }
  const double* tp = tab.const_data_ptr<double>();
  const double* sap = a.solid_angle.const_data_ptr<double>();
  if (total > 0) {
    const double* dp = a.directions.const_data_ptr<double>();
    const double* np = a.exponent.const_data_ptr<double>();
    double* gdp = geo ? g_dir.mutable_data_ptr<double>() : nullptr;
    double* gnp = geo ? g_exp.mutable_data_ptr<double>() : nullptr;
    if (a.group == 4) lookups_backward<4>(a, tp, grad.const_data_ptr<double>(), dp, np, gtabs, gdp, gnp);
    else lookups_backward<8>(a, tp, grad.const_data_ptr<double>(), dp, np, gtabs, gdp, gnp);
  }
  if (mask[0] && g_faces.numel() > 0) {
    double* G = gtabs[0];
    const int64_t size = bufs[0].numel();
    if (chunks > 1) {
      at::parallel_for(0, size, 1 << 14, [&](int64_t b, int64_t e) {
        for (int64_t t = 1; t < chunks; ++t) {
          const double* B = gtabs[t];
          for (int64_t i = b; i < e; ++i) G[i] += B[i];
        }
      });
    }
    AT_DISPATCH_FLOATING_TYPES(faces.scalar_type(), "glossy_lookup_backward_faces", [&] {
      if (kTent) reverse_tent_tables<scalar_t>(a.N, a.C, a.g.S, a.cp, G, sap, g_faces.mutable_data_ptr<scalar_t>());
      else reverse_tables<scalar_t>(a, G, sap, g_faces.mutable_data_ptr<scalar_t>());
    });
  }
  return {g_faces, mask[1] ? g_dir.to(directions.scalar_type()) : at::empty({0}, directions.options()),
          mask[2] ? g_exp.to(exponent.scalar_type()) : at::empty({0}, exponent.options())};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchsat, CPU, m) {
  m.impl("_glossy_lookup", &glossy_lookup_cpu<false>);
  m.impl("_glossy_lookup_backward", &glossy_lookup_backward_cpu<false>);
  m.impl("_glossy_tent_lookup", &glossy_lookup_cpu<true>);
  m.impl("_glossy_tent_lookup_backward", &glossy_lookup_backward_cpu<true>);
}

}  // namespace cpu
}  // namespace torchsat
