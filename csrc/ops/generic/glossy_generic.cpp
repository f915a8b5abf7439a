// Device-generic _glossy_lookup and _glossy_lookup_backward built from ATen ops: the kernels of the
// glossy lookup on CUDA, MPS and XPU, and torchsat::_glossy_lookup_generic /
// _glossy_lookup_backward_generic on every device (the tests compare them with the fused CPU
// operator, cpu/glossy_kernel.cpp, whose arithmetic this file repeats step for step as tensor ops:
// the same table layout, box geometry, seam blend and hand-written adjoint). Directions are
// processed in chunks of about kChunkBoxes / C lookups.
#include <ATen/ATen.h>
#include <torch/library.h>

#include <array>
#include <limits>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/generic/box_terms.h"

namespace torchsat {
namespace generic {

namespace {

struct Params {
  int64_t N, C, P, S, cp;
  double ext, k, texel2_4, hmin2, beta, min_exp, max_half, min_den;
  std::vector<double> wid, wt;
  at::ScalarType work;
};

Params params(const at::Tensor& faces, const at::Tensor& directions, double extent, double seam_band,
              double min_box_texels, double max_half_angle, double min_den, at::ArrayRef<double> widths,
              at::ArrayRef<double> weights) {
  Params p;
  p.N = faces.size(0);
  p.C = faces.size(2);
  p.P = directions.size(1);
  p.S = faces.size(3);
  p.cp = glossy_table_channels(p.C);
  p.ext = extent;
  p.k = static_cast<double>(p.S) / (2.0 * extent);
  const double texel = 2.0 * extent / static_cast<double>(p.S);
  p.texel2_4 = 0.25 * texel * texel;
  p.hmin2 = (min_box_texels * texel) * (min_box_texels * texel);
  p.beta = seam_band;
  p.max_half = max_half_angle;
  p.min_exp = 3.0 / (max_half_angle * max_half_angle) - 2.0;
  p.min_den = min_den;
  p.wid.assign(widths.begin(), widths.end());
  p.wt.assign(weights.begin(), weights.end());
  p.work = work_dtype(faces.device());
  return p;
}

// tab (N, 2, S+1, S+1, cp): the padded SATs of (dw, L_0 dw, ..., L_{C-1} dw, 0...) of each face.
at::Tensor build_table(const Params& p, const at::Tensor& faces, const at::Tensor& solid_angle) {
  const auto opts = faces.options().dtype(p.work);
  const at::Tensor w = solid_angle.to(p.work);
  at::Tensor tab = at::zeros({p.N, 2, p.S + 1, p.S + 1, p.cp}, opts);
  at::Tensor inner = tab.narrow(2, 1, p.S).narrow(3, 1, p.S);
  inner.select(4, 0).copy_(w.expand({p.N, 2, p.S, p.S}));
  inner.narrow(4, 1, p.C).copy_((faces.to(p.work) * w).permute({0, 1, 3, 4, 2}));
  tab.cumsum_(3).cumsum_(2);
  return tab;
}

// Per-direction geometry of a chunk (N, m): the lookup direction (reflected about the normal when
// a view is given), normalised; its face, |z|, lobe half-angle and own-face seam weight.
struct Dir {
  at::Tensor dx, dy, dz;       // lookup direction before normalisation
  at::Tensor x, y, az, own;    // normalised; own = 1 for face 1 (z < 0)
  at::Tensor a, w_own, n, r;   // half-angle, seam weight, exponent, |d|
  at::Tensor nx, ny, nz, vx, vy, vz, nn, s;  // with a view: the normal, unit view, n . n, (v . n) / (n . n)
  bool view = false;
};

Dir prepare(const Params& p, const at::Tensor& dirs, const at::Tensor& view, const at::Tensor& expo) {
  Dir d;
  const at::Tensor D = dirs.to(p.work);
  if (view.defined()) {
    d.view = true;
    d.nx = D.select(-1, 0);
    d.ny = D.select(-1, 1);
    d.nz = D.select(-1, 2);
    const at::Tensor U = view.to(p.work);
    const at::Tensor iu = 1.0 / at::clamp_min(U.mul(U).sum(-1).sqrt(), 1e-30);
    d.vx = U.select(-1, 0) * iu;
    d.vy = U.select(-1, 1) * iu;
    d.vz = U.select(-1, 2) * iu;
    d.nn = at::clamp_min(d.nx * d.nx + d.ny * d.ny + d.nz * d.nz, 1e-60);
    d.s = (d.vx * d.nx + d.vy * d.ny + d.vz * d.nz) / d.nn;
    d.dx = d.vx - 2.0 * d.s * d.nx;
    d.dy = d.vy - 2.0 * d.s * d.ny;
    d.dz = d.vz - 2.0 * d.s * d.nz;
  } else {
    d.dx = D.select(-1, 0);
    d.dy = D.select(-1, 1);
    d.dz = D.select(-1, 2);
  }
  d.n = expo.to(p.work);
  d.r = (d.dx * d.dx + d.dy * d.dy + d.dz * d.dz).sqrt();
  const at::Tensor inv = 1.0 / at::where(d.r < 1e-30, 1e-30, d.r);
  const at::Tensor z = d.dz * inv;
  d.x = d.dx * inv;
  d.y = d.dy * inv;
  const at::Tensor neg = z < 0.0;
  d.own = neg.to(p.work);
  d.az = at::where(neg, -z, z);
  d.a = at::sqrt(3.0 / (at::where(d.n < p.min_exp, p.min_exp, d.n) + 2.0));
  if (p.beta > 0.0) {
    at::Tensor u = (d.az + p.beta) * (0.5 / p.beta);
    u = at::where(u < 0.0, 0.0, at::where(u > 1.0, 1.0, u));
    d.w_own = u * u * (3.0 - 2.0 * u);
  } else {
    d.w_own = at::ones_like(d.az);
  }
  return d;
}

// sin and cos of the half-angle of box k: the lobe's times the width factor, capped at
// max_half_angle (the single box of width 1 is not capped).
void half_angle(const Params& p, int k, const Dir& d, at::Tensor& sa, at::Tensor& ca) {
  at::Tensor ak = d.a * p.wid[k];
  if (p.wid[k] != 1.0) ak = at::where(ak > p.max_half, p.max_half, ak);
  sa = at::sin(ak);
  ca = at::cos(ak);
}

// One box of every direction: its weight (0: not needed, NaN: a NaN input), face, and the table
// cells and weights of each axis (i1, i1 + 1, i0, i0 + 1).
struct Box {
  at::Tensor wgt, face;
  std::array<at::Tensor, 4> ix, iy, wx, wy;
};

void cells(const at::Tensor& e0, const at::Tensor& e1, int64_t S, std::array<at::Tensor, 4>& idx,
           std::array<at::Tensor, 4>& w) {
  const double last = static_cast<double>(S - 1);
  const at::Tensor i0 = at::clamp_max(at::trunc(e0), last), i1 = at::clamp_max(at::trunc(e1), last);
  const at::Tensor f0 = e0 - i0, f1 = e1 - i1, same = i0 == i1, zero = at::zeros({}, e0.options());
  const at::Tensor l0 = i0.to(at::kLong), l1 = i1.to(at::kLong);
  idx = {l1, l1 + 1, l0, l0 + 1};
  w = {at::where(same, e0 - e1, 1.0 - f1), at::where(same, e1 - e0, f1), at::where(same, zero, f0 - 1.0),
       at::where(same, zero, -f0)};
}

std::vector<Box> boxes(const Params& p, const Dir& d) {
  const double half = 0.5 * static_cast<double>(p.S), Sd = static_cast<double>(p.S);
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const int K = static_cast<int>(p.wid.size());
  std::vector<Box> out(2 * K);
  auto clamp = [](const at::Tensor& v, double lo, double hi) {  // NaN stays NaN
    return at::where(v < lo, lo, at::where(v > hi, hi, v));
  };
  for (int k = 0; k < K; ++k) {
    at::Tensor sa, ca;
    half_angle(p, k, d, sa, ca);
    for (int which = 0; which < 2; ++which) {
      Box& b = out[which * K + k];
      const double sign = which == 0 ? 1.0 : -1.0, base = which == 0 ? 0.0 : 1.0;
      const at::Tensor den = sign * d.az + ca;
      const at::Tensor inv = 1.0 / at::where(den < p.min_den, p.min_den, den);
      const at::Tensor cs = d.x * inv, ct = d.y * inv, hs = sa * inv;
      at::Tensor h2 = hs * hs - p.texel2_4;
      const at::Tensor h = at::where(h2 < p.hmin2, p.hmin2, h2).sqrt();
      const at::Tensor slo = at::where(cs - h < -p.ext, -p.ext, cs - h), shi = at::where(cs + h > p.ext, p.ext, cs + h);
      const at::Tensor tlo = at::where(ct - h < -p.ext, -p.ext, ct - h), thi = at::where(ct + h > p.ext, p.ext, ct + h);
      const at::Tensor x0 = clamp(slo * p.k + half, 0.0, Sd), x1 = clamp(shi * p.k + half, 0.0, Sd);
      const at::Tensor y0 = clamp(half - thi * p.k, 0.0, Sd), y1 = clamp(half - tlo * p.k, 0.0, Sd);
      const at::Tensor valid = (shi > slo) & (thi > tlo) & (x1 > x0) & (y1 > y0);
      b.wgt = at::where(valid, base * p.wt[k] + sign * p.wt[k] * d.w_own, which == 0 ? nan : 0.0);
      // an invalid box reads harmless cells (its weight is 0 or NaN)
      const at::Tensor zero = at::zeros({}, x0.options()), one = at::ones({}, x0.options());
      cells(at::where(valid, x0, zero), at::where(valid, x1, one), p.S, b.ix, b.wx);
      cells(at::where(valid, y0, zero), at::where(valid, y1, one), p.S, b.iy, b.wy);
      b.face = (base + sign * d.own).to(at::kLong);
    }
  }
  return out;
}

// The cp channels of the 16 table cells of a box: rows[b][a] (N, m, cp) for y cell b, x cell a.
using Cells = std::array<std::array<at::Tensor, 4>, 4>;

Cells read_cells(const Params& p, const at::Tensor& flat, const at::Tensor& nb, const Box& b) {
  const at::Tensor face_base = (nb * 2 + b.face) * (p.S + 1);
  Cells c;
  for (int yb = 0; yb < 4; ++yb) {
    const at::Tensor row = (face_base + b.iy[yb]) * (p.S + 1);
    for (int xa = 0; xa < 4; ++xa) {
      const at::Tensor idx = row + b.ix[xa];
      c[yb][xa] = flat.index_select(0, idx.reshape({-1})).view({idx.size(0), idx.size(1), p.cp});
    }
  }
  return c;
}

// The box integral (N, m, cp) and, with grads, its derivatives with respect to x0, x1, y0, y1.
at::Tensor integral(const Cells& c, const Box& b, std::array<at::Tensor, 4>* d) {
  std::array<at::Tensor, 4> t;
  for (int yb = 0; yb < 4; ++yb)
    t[yb] = (b.wx[0].unsqueeze(-1) * c[yb][0] + b.wx[1].unsqueeze(-1) * c[yb][1]) +
            (b.wx[2].unsqueeze(-1) * c[yb][2] + b.wx[3].unsqueeze(-1) * c[yb][3]);
  auto wy = [&](int yb) { return b.wy[yb].unsqueeze(-1); };
  const at::Tensor v = (wy(0) * t[0] + wy(1) * t[1]) + (wy(2) * t[2] + wy(3) * t[3]);
  if (d != nullptr) {
    at::Tensor dx0, dx1;
    for (int yb = 0; yb < 4; ++yb) {
      const at::Tensor a0 = wy(yb) * (c[yb][2] - c[yb][3]), a1 = wy(yb) * (c[yb][1] - c[yb][0]);
      dx0 = yb == 0 ? a0 : dx0 + a0;
      dx1 = yb == 0 ? a1 : dx1 + a1;
    }
    *d = {dx0, dx1, t[2] - t[3], t[1] - t[0]};
  }
  return v;
}

std::tuple<at::Tensor, at::Tensor> glossy_lookup_generic(const at::Tensor& faces, const at::Tensor& solid_angle,
                                                         const at::Tensor& directions, const at::Tensor& exponent,
                                                         double extent, double seam_band, double min_box_texels,
                                                         double max_half_angle, double min_den,
                                                         at::ArrayRef<double> widths, at::ArrayRef<double> weights,
                                                         const c10::optional<at::Tensor>& view) {
  check_glossy_args(faces, solid_angle, directions, exponent, extent, seam_band, min_box_texels, max_half_angle,
                    min_den, widths, weights, view, "_glossy_lookup");
  const Params p = params(faces, directions, extent, seam_band, min_box_texels, max_half_angle, min_den, widths,
                          weights);
  at::Tensor out = at::empty({p.N, p.C, p.P}, faces.options());
  if (p.N == 0) return {out, at::empty({p.N, 2, p.S + 1, p.S + 1, p.cp}, faces.options().dtype(at::kDouble))};
  const at::Tensor table = build_table(p, faces, solid_angle);
  if (out.numel() == 0) return {out, table};
  const at::Tensor flat = table.view({-1, p.cp});
  const at::Tensor nb = at::arange(p.N, faces.options().dtype(at::kLong)).view({p.N, 1});
  const at::Tensor v = view.has_value() && view->defined() ? *view : at::Tensor();
  const int64_t step = std::max<int64_t>(1, kChunkBoxes / (16 * p.N * p.cp));
  for_chunks(faces.device(), (p.P + step - 1) / step, [&](int64_t c0, int64_t c1) {
    for (int64_t k = c0; k < c1; ++k) {
      const int64_t q0 = k * step, m = std::min(step, p.P - q0);
      const at::Tensor vc = !v.defined() ? v : (v.size(1) == 1 ? v : v.narrow(1, q0, m));
      const Dir d = prepare(p, directions.narrow(1, q0, m), vc, exponent.narrow(1, q0, m));
      at::Tensor acc = at::zeros({p.N, m, p.cp}, flat.options());
      for (const Box& b : boxes(p, d)) {
        const at::Tensor val = integral(read_cells(p, flat, nb, b), b, nullptr);
        const at::Tensor Iw = val.select(-1, 0);
        // a sliver at the face's edge whose dw rounds to <= 0 is skipped (NaN weights propagate)
        const at::Tensor skip = (b.wgt == 0.0) | (((Iw <= 0.0) | Iw.isnan()) & (b.wgt == b.wgt));
        acc = acc + at::where(skip.unsqueeze(-1), 0.0, (b.wgt / Iw).unsqueeze(-1) * val);
      }
      out.narrow(2, q0, m).copy_(acc.narrow(2, 1, p.C).permute({0, 2, 1}));
    }
  });
  return {out, table};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> glossy_lookup_backward_generic(
    const at::Tensor& grad_in, const at::Tensor& faces, const at::Tensor& table, const at::Tensor& solid_angle,
    const at::Tensor& directions, const at::Tensor& exponent, double extent, double seam_band, double min_box_texels,
    double max_half_angle, double min_den, at::ArrayRef<double> widths, at::ArrayRef<double> weights,
    const c10::optional<at::Tensor>& view, std::array<bool, 3> mask) {
  check_glossy_args(faces, solid_angle, directions, exponent, extent, seam_band, min_box_texels, max_half_angle,
                    min_den, widths, weights, view, "_glossy_lookup_backward");
  const Params p = params(faces, directions, extent, seam_band, min_box_texels, max_half_angle, min_den, widths,
                          weights);
  check_glossy_backward(grad_in, table, p.N, p.C, p.P, p.S);
  const bool geo = mask[1] || mask[2];
  at::Tensor g_faces = at::empty({0}, faces.options());
  at::Tensor g_dir = geo ? at::zeros(directions.sizes(), directions.options()) : at::empty({0}, directions.options());
  at::Tensor g_exp = geo ? at::zeros(exponent.sizes(), exponent.options()) : at::empty({0}, exponent.options());
  if (!(mask[0] || geo)) return {g_faces, g_dir, g_exp};
  const at::Tensor flat = table.to(p.work).contiguous().view({-1, p.cp});
  at::Tensor G = mask[0] ? at::zeros_like(flat) : at::Tensor();
  const at::Tensor grad = grad_in.to(p.work);
  const at::Tensor nb = at::arange(p.N, faces.options().dtype(at::kLong)).view({p.N, 1});
  const at::Tensor v = view.has_value() && view->defined() ? *view : at::Tensor();
  const int K = static_cast<int>(p.wid.size());
  const double half = 0.5 * static_cast<double>(p.S), Sd = static_cast<double>(p.S);
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const int64_t step = std::max<int64_t>(1, kChunkBoxes / (16 * std::max<int64_t>(p.N, 1) * p.cp));
  for (int64_t q0 = 0; q0 < p.P && p.N > 0; q0 += step) {
    const int64_t m = std::min(step, p.P - q0);
    const at::Tensor vc = !v.defined() ? v : (v.size(1) == 1 ? v : v.narrow(1, q0, m));
    const Dir d = prepare(p, directions.narrow(1, q0, m), vc, exponent.narrow(1, q0, m));
    const at::Tensor gc = grad.narrow(2, q0, m).permute({0, 2, 1});  // (N, m, C)
    const at::Tensor any = (gc != 0.0).any(-1);
    const std::vector<Box> bx = boxes(p, d);
    std::vector<std::array<at::Tensor, 4>> ge(bx.size());  // dL/d(x0, x1, y0, y1) of each box
    at::Tensor dW0 = at::zeros_like(d.az), dW1 = at::zeros_like(d.az);
    for (size_t j = 0; j < bx.size(); ++j) {
      const Box& b = bx[j];
      const int which = static_cast<int>(j) / K, k = static_cast<int>(j) % K;
      const Cells cl = read_cells(p, flat, nb, b);
      std::array<at::Tensor, 4> dd;
      const at::Tensor val = integral(cl, b, &dd);
      const at::Tensor Iw = val.select(-1, 0);
      const at::Tensor nanw = b.wgt != b.wgt;
      const at::Tensor live = any & (b.wgt != 0.0) & ~nanw & (Iw > 0.0);
      const at::Tensor f = at::where(live, b.wgt / Iw, 0.0);
      const at::Tensor dot = (gc * val.narrow(-1, 1, p.C)).sum(-1);
      const at::Tensor term = at::where(live, p.wt[k] * dot / Iw, 0.0);
      if (which == 0) dW0 = dW0 + term;
      else dW1 = dW1 + term;
      at::Tensor q = at::zeros_like(val);
      q.select(-1, 0).copy_(-f * dot / at::where(live, Iw, 1.0));
      q.narrow(-1, 1, p.C).copy_(f.unsqueeze(-1) * gc);
      if (mask[0]) {
        const at::Tensor face_base = (nb * 2 + b.face) * (p.S + 1);
        for (int yb = 0; yb < 4; ++yb) {
          const at::Tensor row = (face_base + b.iy[yb]) * (p.S + 1);
          for (int xa = 0; xa < 4; ++xa)
            G.index_add_(0, (row + b.ix[xa]).reshape({-1}),
                         ((b.wy[yb] * b.wx[xa]).unsqueeze(-1) * q).reshape({-1, p.cp}));
        }
      }
      if (geo) {
        const at::Tensor bad = any & (b.wgt != 0.0) & nanw;  // a NaN input: NaN gradients
        for (int e = 0; e < 4; ++e)
          ge[j][e] = at::where(bad, nan, at::where(live, (q * dd[e]).sum(-1), 0.0));
      }
    }
    if (!geo) continue;
    // the adjoint of the geometry (prepare and boxes, recomputed); torch.clamp's convention: a
    // value equal to a bound keeps its derivative
    const at::Tensor gw = dW0 - dW1;
    const auto zero = at::zeros({}, d.az.options());
    at::Tensor gx = at::zeros_like(d.az), gy = at::zeros_like(d.az), ga = at::zeros_like(d.az), gaz;
    if (p.beta > 0.0) {
      const double ib = 0.5 / p.beta;
      const at::Tensor u = (d.az + p.beta) * ib;
      gaz = at::where((u >= 0.0) & (u <= 1.0), gw * 6.0 * u * (1.0 - u) * ib, zero);
    } else {
      gaz = at::zeros_like(d.az);
    }
    for (int k = 0; k < K; ++k) {
      at::Tensor sa, ca, gak = at::zeros_like(d.az);
      half_angle(p, k, d, sa, ca);
      for (int which = 0; which < 2; ++which) {
        const auto& g = ge[which * K + k];
        const double sign = which == 0 ? 1.0 : -1.0;
        const at::Tensor den = sign * d.az + ca;
        const at::Tensor den_free = den >= p.min_den;
        const at::Tensor inv = 1.0 / at::where(den_free, den, p.min_den);
        const at::Tensor cs = d.x * inv, ct = d.y * inv, hs = sa * inv;
        const at::Tensor h2 = hs * hs - p.texel2_4;
        const at::Tensor h_free = h2 >= p.hmin2;
        const at::Tensor h = at::where(h_free, h2, p.hmin2).sqrt();
        const at::Tensor slo = cs - h, shi = cs + h, tlo = ct - h, thi = ct + h;
        const at::Tensor cslo = at::where(slo < -p.ext, -p.ext, slo), cshi = at::where(shi > p.ext, p.ext, shi);
        const at::Tensor ctlo = at::where(tlo < -p.ext, -p.ext, tlo), cthi = at::where(thi > p.ext, p.ext, thi);
        const at::Tensor x0 = cslo * p.k + half, x1 = cshi * p.k + half, y0 = half - cthi * p.k,
                         y1 = half - ctlo * p.k;
        const at::Tensor valid = (cshi > cslo) & (cthi > ctlo);
        // the edge's scale: k inside [0, S], 0 where the edge was clamped (NaN gradients stay NaN)
        auto kk = [&](const at::Tensor& e) { return ((e >= 0.0) & (e <= Sd)).to(p.work) * p.k; };
        const at::Tensor gA = at::where(slo >= -p.ext, g[0] * kk(x0), zero);
        const at::Tensor gB = at::where(shi <= p.ext, g[1] * kk(x1), zero);
        const at::Tensor gD = at::where(thi <= p.ext, -g[2] * kk(y0), zero);
        const at::Tensor gC = at::where(tlo >= -p.ext, -g[3] * kk(y1), zero);
        const at::Tensor gcs = gA + gB, gct = gC + gD, gh = (gB - gA) + (gD - gC);
        const at::Tensor ghs = at::where(h_free, gh * hs / h, zero);
        const at::Tensor ginv = gcs * d.x + gct * d.y + ghs * sa;
        const at::Tensor gden = at::where(den_free, -ginv * inv * inv, zero);
        gx = gx + at::where(valid, gcs * inv, zero);
        gy = gy + at::where(valid, gct * inv, zero);
        gaz = gaz + at::where(valid, sign * gden, zero);
        gak = gak + at::where(valid, ghs * inv * ca - gden * sa, zero);
      }
      const at::Tensor ak = d.a * p.wid[k];
      ga = ga + (p.wid[k] == 1.0 ? gak * p.wid[k] : at::where(ak > p.max_half, zero, gak * p.wid[k]));
    }
    const at::Tensor nc = at::where(d.n < p.min_exp, p.min_exp, d.n);
    const at::Tensor gn = at::where(d.n >= p.min_exp, ga * (-0.5 * d.a / (nc + 2.0)), zero);
    // az = |z| (derivative 0 at z = 0, as torch.abs)
    const at::Tensor own = d.own > 0.0;
    const at::Tensor gz = at::where(own, -gaz, at::where(d.az > 0.0, gaz, zero));
    const at::Tensor big = d.r >= 1e-30;
    const at::Tensor z = at::where(own, -d.az, d.az);
    const at::Tensor dotg = at::where(big, d.x * gx + d.y * gy + z * gz, zero);
    const at::Tensor inv = 1.0 / at::where(big, d.r, 1e-30);
    at::Tensor grx = (gx - d.x * dotg) * inv, gry = (gy - d.y * dotg) * inv, grz = (gz - z * dotg) * inv;
    if (d.view) {
      // r = v - 2 s n, s = (v . n) / (n . n): dL/dn = -2 (s g + (g . n) / (n . n) r)
      const at::Tensor gnn = (grx * d.nx + gry * d.ny + grz * d.nz) / d.nn;
      const at::Tensor rx = -2.0 * (d.s * grx + gnn * d.dx), ry = -2.0 * (d.s * gry + gnn * d.dy),
                       rz = -2.0 * (d.s * grz + gnn * d.dz);
      grx = rx;
      gry = ry;
      grz = rz;
    }
    g_dir.narrow(1, q0, m).copy_(at::stack({grx, gry, grz}, -1));
    g_exp.narrow(1, q0, m).copy_(gn);
  }
  if (mask[0]) {
    // grad_faces[n, f, c, i, j] = dw[i, j] * sum over table cells (u, v) > (i, j) of G[n, f, u, v, 1 + c]
    const at::Tensor G5 = G.view({p.N, 2, p.S + 1, p.S + 1, p.cp}).narrow(2, 1, p.S).narrow(3, 1, p.S);
    const at::Tensor rev = G5.narrow(4, 1, p.C).flip({2, 3}).cumsum(3).cumsum(2).flip({2, 3});
    g_faces = (rev * solid_angle.to(p.work).view({1, 1, p.S, p.S, 1})).permute({0, 1, 4, 2, 3}).to(faces.scalar_type())
                  .contiguous();
  }
  return {g_faces, mask[1] ? g_dir : at::empty({0}, directions.options()),
          mask[2] ? g_exp : at::empty({0}, exponent.options())};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  m.def(
      "_glossy_lookup_generic(Tensor faces, Tensor solid_angle, Tensor directions, Tensor exponent, float extent, "
      "float seam_band, float min_box_texels, float max_half_angle, float min_den, float[] widths, "
      "float[] weights, Tensor? view=None) -> (Tensor, Tensor)");
  m.def(
      "_glossy_lookup_backward_generic(Tensor grad, Tensor faces, Tensor table, Tensor solid_angle, "
      "Tensor directions, Tensor exponent, float extent, float seam_band, float min_box_texels, "
      "float max_half_angle, float min_den, float[] widths, float[] weights, Tensor? view, bool[3] output_mask) -> "
      "(Tensor, Tensor, Tensor)");
}

#define TORCHSAT_GLOSSY_GENERIC(KEY)                                            \
  TORCH_LIBRARY_IMPL(torchsat, KEY, m) {                                        \
    m.impl("_glossy_lookup_generic", &glossy_lookup_generic);                   \
    m.impl("_glossy_lookup_backward_generic", &glossy_lookup_backward_generic); \
  }
TORCHSAT_GLOSSY_GENERIC(CPU)
TORCHSAT_GLOSSY_GENERIC(CUDA)
TORCHSAT_GLOSSY_GENERIC(MPS)
TORCHSAT_GLOSSY_GENERIC(XPU)

#define TORCHSAT_GLOSSY_DEVICE(KEY)                                     \
  TORCH_LIBRARY_IMPL(torchsat, KEY, m) {                                \
    m.impl("_glossy_lookup", &glossy_lookup_generic);                   \
    m.impl("_glossy_lookup_backward", &glossy_lookup_backward_generic); \
  }
TORCHSAT_GLOSSY_DEVICE(CUDA)
TORCHSAT_GLOSSY_DEVICE(MPS)
TORCHSAT_GLOSSY_DEVICE(XPU)

}  // namespace generic
}  // namespace torchsat
