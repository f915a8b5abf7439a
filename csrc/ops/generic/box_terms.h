// Exact box integrals from a padded summed-area table as ATen ops, for the device-generic kernels
// (box_sample_generic.cpp, box_filter_generic.cpp, glossy_generic.cpp): the tensor form of the
// per-element rules of cpu/box_common.h, and the one place where the generic path applies a
// border mode.
//
// Along one axis of n pixels the table row T[0..n] is the integral F of the image at integer
// positions. One box edge x contributes G(x) = wa T[i] + wb T[i + 1] + k T[n] (the border's
// extension: zero/normalize clamp x to [0, n]; replicate continues linearly; wrap and reflect
// reduce x modulo n or 2n and count the whole periods in k), so the box integral G(x1) - G(x0)
// along an axis is 4 terms (5 with the T[n] term of wrap/reflect), and the 2D box integral is
// the contraction of the two axes' terms with the table (16 or 25 gathers). Where both edges lie
// in one cell inside [0, n] the weights are +-(x1 - x0) exactly, as on the CPU. Every value
// check happens on the host (a reduction and .item()); indices are clamped to the table, so a
// bad value can never become an out-of-range gather (a device-side assert).
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/LegacyTypeDispatch.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <utility>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"

namespace torchsat {
namespace generic {

// Under replicate/reflect/wrap, radii beyond 2^40 pixels are clamped (cpu/box_common.h).
constexpr double kMaxExtendedRadius = 1099511627776.0;

// Boxes per chunk of the per-box temporaries (each term's index and weight tensors hold one value
// per box of the chunk, about 40 of them are alive at a time): 2^16 boxes keep a chunk's
// temporaries near 20 MiB whatever the image size (and each of them within a core's L2 cache).
constexpr int64_t kChunkBoxes = int64_t{1} << 16;

// Runs body(c0, c1) over the chunks [0, n) of a call. On the CPU the chunks are spread over the
// threads and each chunk's ATen ops run on one thread (a parallel region inside another runs
// inline): one parallel region per call instead of one per op. Thousands of small parallel ops,
// each ending in a barrier that waits for every thread, made two threads 5-12x slower than one on
// a loaded machine (docs/devices.md). Elsewhere the ops are kernels queued in order from this
// thread (their streams and devices are this thread's), so the chunks run in turn. The body writes
// disjoint parts of its outputs and reads shared tensors only.
template <class F>
void for_chunks(const at::Device& device, int64_t n, const F& body) {
  const int64_t threads = at::get_num_threads();
  if (device.is_cpu() && n > 1 && threads > 1 && !at::in_parallel_region()) {
    // each thread takes the next chunk when it is done with one: a thread that the OS deschedules
    // delays only its own chunk, not a fixed half of them
    std::atomic<int64_t> next{0};
    at::parallel_for(0, std::min(threads, n), 1, [&](int64_t, int64_t) {
      at::AutoDispatchBelowADInplaceOrView below;  // plain tensors: no autograd bookkeeping per op
      for (int64_t q = next++; q < n; q = next++) body(q, q + 1);
    });
  } else {
    body(0, n);
  }
}

// The dtype of coordinates, weights and tables: float64, except on MPS, which has no float64.
inline at::ScalarType work_dtype(const at::Device& device) {
  return device.type() == at::kMPS ? at::kFloat : at::kDouble;
}

// Checks on the host that r is finite and >= 0 (two reductions, one synchronisation: NaN
// propagates into both extremes, an infinity shows in one of them). Returns whether every value is > 0.
inline bool check_nonnegative(const at::Tensor& r, const char* fn, const char* name) {
  check_floating_size(r, fn, name);
  if (r.numel() == 0) return true;
  const at::Tensor ext = at::stack({r.min(), r.max()}).to(at::kDouble).cpu();
  const double lo = ext[0].item<double>(), hi = ext[1].item<double>();
  const bool nonfinite = !std::isfinite(lo) || !std::isfinite(hi);
  if (nonfinite || lo < 0.0) fail_nonnegative(fn, name, nonfinite, lo);
  return lo > 0.0;
}

// One axis of a batch of boxes [c - r, c + r] (all tensors of one shape).
struct Axis {
  std::vector<at::Tensor> idx, w;  // terms: positions along the axis (int64, in [0, n]) and weights
  at::Tensor L;                    // length entering the area (normalize: the part inside the image)
  at::Tensor Lin;                  // length inside the image (value offsets under the zero border)
  at::Tensor ok;                   // c and r finite (else the box is NaN, with zero gradients)
  at::Tensor deg;                  // a box inside one cell (r == 0 included): that cell, zero gradients
  // with grads: G'(x0) = s0 (T[j0 + 1] - T[j0]), G'(x1) likewise, dL/dx0, dL/dx1
  at::Tensor j0, j1, s0, s1, dL0, dL1;
};

namespace detail {

// floor(u) clamped to the cells [0, n - 1] (u in [0, n]).
inline at::Tensor cell(const at::Tensor& u, int64_t n) {
  return at::clamp(at::floor(u), 0.0, static_cast<double>(n - 1));
}

// x reduced to [0, period) and the number of whole periods below it (cpu::reduce).
inline void reduce(const at::Tensor& x, double period, at::Tensor& r, at::Tensor& k) {
  k = at::floor(x / period);
  r = x - k * period;
  r = at::clamp_min(r, 0.0);
  const at::Tensor over = r >= period;
  r = at::where(over, at::zeros_like(r), r);
  k = at::where(over, k + 1.0, k);
}

// G(x) = wa T[i] + wb T[i + 1] + sum of w T[index] over the extra terms (whole periods of the
// periodic borders: T[n] for circular and symmetric, T[n] + T[n - 1] - T[1] for reflect).
struct Edge {
  at::Tensor i, wa, wb;
  std::vector<std::pair<int64_t, at::Tensor>> extra;
};

inline Edge edge(const at::Tensor& x, int64_t n, Border b) {
  const double nd = static_cast<double>(n);
  Edge e;
  switch (b) {
    case Border::Zero:
    case Border::Normalize: {
      const at::Tensor u = at::clamp(x, 0.0, nd);
      e.i = cell(u, n);
      e.wb = u - e.i;
      e.wa = 1.0 - e.wb;
      break;
    }
    case Border::Replicate: {
      // F continued linearly beyond both ends (with T[0] = 0 below 0, as on the CPU)
      e.i = cell(x, n);
      e.wb = x - e.i;
      e.wa = at::where(x < 0.0, -x, 1.0 - e.wb);
      break;
    }
    case Border::Wrap: {
      at::Tensor r, k;
      reduce(x, nd, r, k);
      e.i = cell(r, n);
      e.wb = r - e.i;
      e.wa = 1.0 - e.wb;
      e.extra = {{n, k}};
      break;
    }
    case Border::Symmetric: {
      at::Tensor r, k;
      reduce(x, 2.0 * nd, r, k);
      const at::Tensor hi = r > nd;  // the mirrored half: 2 T[n] - F(2n - r)
      const at::Tensor u = at::where(hi, 2.0 * nd - r, r);
      e.i = cell(u, n);
      const at::Tensor f = u - e.i;
      const at::Tensor sg = at::where(hi, -1.0, 1.0).to(x.scalar_type());
      e.wa = sg * (1.0 - f);
      e.wb = sg * f;
      e.extra = {{n, 2.0 * k + at::where(hi, 2.0, 0.0).to(x.scalar_type())}};
      break;
    }
    case Border::Reflect: {
      // n >= 2 (make_axis takes n = 1 as replicate): period 2n - 2, [n, 2n - 2] is [1, n - 1]
      // mirrored about n - 1/2: G = T[n] + T[n - 1] - F(2n - 1 - r) there (cpu::add_G)
      at::Tensor r, k;
      reduce(x, 2.0 * nd - 2.0, r, k);
      const at::Tensor hi = r > nd;
      const at::Tensor u = at::where(hi, 2.0 * nd - 1.0 - r, r);
      e.i = cell(u, n);
      const at::Tensor f = u - e.i;
      const at::Tensor sg = at::where(hi, -1.0, 1.0).to(x.scalar_type());
      e.wa = sg * (1.0 - f);
      e.wb = sg * f;
      const at::Tensor top = k + hi.to(x.scalar_type());
      e.extra = {{n, top}, {n - 1, top}, {1, -k}};
      break;
    }
  }
  return e;
}

// The cell j of G'(x) = T[j + 1] - T[j] and whether it is nonzero (cpu::add_dG).
inline void edge_derivative(const at::Tensor& x, int64_t n, Border b, at::Tensor& j, at::Tensor& s) {
  const double nd = static_cast<double>(n);
  switch (b) {
    case Border::Zero:
    case Border::Normalize:
      // edges exactly on the image boundary count as inside (as torch.clamp's gradient does)
      j = cell(at::clamp(x, 0.0, nd), n);
      s = ((x >= 0.0) & (x <= nd)).to(x.scalar_type());
      return;
    case Border::Replicate:
      j = cell(at::clamp(x, 0.0, nd), n);
      break;
    case Border::Wrap: {
      at::Tensor r, k;
      reduce(x, nd, r, k);
      j = cell(at::where(x == nd, x, r), n);  // x == n: the left derivative, as inside the image
      break;
    }
    case Border::Symmetric: {
      at::Tensor r, k;
      reduce(x, 2.0 * nd, r, k);
      j = cell(at::where(r < nd, r, 2.0 * nd - r), n);
      break;
    }
    case Border::Reflect: {  // as symmetric: the left derivative at the integers of the mirrored half
      at::Tensor r, k;
      reduce(x, 2.0 * nd - 2.0, r, k);
      j = cell(at::where(r < nd, r, 2.0 * nd - 1.0 - r), n);
      break;
    }
  }
  s = at::ones_like(x);
}

}  // namespace detail

// What the caller knows of a batch of boxes: c and r finite, r > 0 everywhere (each fact saves the
// passes that handle its exceptions).
struct Known {
  bool finite = false, positive = false;
};

// The terms of boxes [c - r, c + r] along an axis of n >= 1 pixels (cpu::make_axis).
inline Axis make_axis(at::Tensor c, at::Tensor r, int64_t n, Border b, bool grads, Known known = {}) {
  const double nd = static_cast<double>(n);
  Axis a;
  if (known.finite) {
    a.ok = at::ones({}, c.options().dtype(at::kBool));
  } else {
    a.ok = at::isfinite(c) & at::isfinite(r);
    c = at::where(a.ok, c, 0.0);
    r = at::where(a.ok, r, 0.0);
  }
  if (b == Border::Reflect && n == 1) b = Border::Replicate;  // the mirror of one pixel is that pixel
  if (b == Border::Wrap || b == Border::Symmetric || b == Border::Reflect) {
    // far-away centres moved to an equivalent place (exact: the extension is periodic)
    r = at::clamp_max(r, kMaxExtendedRadius);
    const double period = b == Border::Wrap ? nd : b == Border::Symmetric ? 2.0 * nd : 2.0 * nd - 2.0;
    c = at::fmod(c, period);
    c = at::where(c < 0.0, c + period, c);
  } else if (b == Border::Replicate) {
    r = at::clamp_max(r, kMaxExtendedRadius);
    c = at::maximum(at::minimum(c, nd + r), -r);
  }
  at::Tensor x0 = c - r, x1 = c + r;
  // r == 0, or both edges in one cell (tiny boxes included, whose edges may round to one value):
  // the cell containing c, zero gradients on this axis (cpu::one_cell)
  a.deg = at::floor(x0) == at::floor(x1);
  if (!known.positive) a.deg = a.deg | (r <= 0.0);
  const at::Tensor fl = at::floor(c);
  x0 = at::where(a.deg, fl, x0);
  x1 = at::where(a.deg, fl + 1.0, x1);
  const at::Tensor i0f = at::floor(x0);
  const at::Tensor same = (x0 >= 0.0) & (x1 <= nd) & (i0f == detail::cell(x1, n));
  const at::Tensor len = x1 - x0;
  const detail::Edge e1 = detail::edge(x1, n, b), e0 = detail::edge(x0, n, b);
  const at::Tensor zero = at::zeros_like(len);
  const at::Tensor i1 = at::where(same, i0f, e1.i).to(at::kLong), i0 = at::where(same, i0f, e0.i).to(at::kLong);
  a.idx = {i1, i1 + 1, i0, i0 + 1};
  a.w = {at::where(same, -len, e1.wa), at::where(same, len, e1.wb), at::where(same, zero, -e0.wa),
         at::where(same, zero, -e0.wb)};
  for (size_t t = 0; t < e1.extra.size(); ++t) {
    a.idx.push_back(at::full_like(i1, e1.extra[t].first));
    a.w.push_back(at::where(same, zero, e1.extra[t].second - e0.extra[t].second));
  }
  const at::Tensor lo = at::clamp(x0, 0.0, nd), hi = at::clamp(x1, 0.0, nd);
  a.Lin = hi - lo;
  a.L = b == Border::Normalize ? a.Lin : len;
  if (grads) {
    detail::edge_derivative(x0, n, b, a.j0, a.s0);
    detail::edge_derivative(x1, n, b, a.j1, a.s1);
    a.j0 = a.j0.to(at::kLong);
    a.j1 = a.j1.to(at::kLong);
    if (b == Border::Normalize) {
      a.dL0 = -((x0 >= 0.0) & (x0 <= nd)).to(len.scalar_type());
      a.dL1 = ((x1 >= 0.0) & (x1 <= nd)).to(len.scalar_type());
    } else {
      a.dL0 = at::full_like(len, -1.0);
      a.dL1 = at::ones_like(len);
    }
  }
  return a;
}

// The derivative terms G'(x) = s (T[j + 1] - T[j]) of an axis, as a term list.
inline void derivative_terms(const at::Tensor& j, const at::Tensor& s, std::vector<at::Tensor>& idx,
                             std::vector<at::Tensor>& w) {
  idx = {j, j + 1};
  w = {-s, s};
}

// sum_b sum_a wy[b] wx[a] tab[..., iy[b] * ld + ix[a]]: tab (G, C, L) flattened planes; the term
// tensors (G, 1 or C, M) are broadcast over the channels. Result (G, C, M) in the weights' dtype.
// Each cell is one 1D index_select of the flat table over every plane (the planes' offsets added to
// the indices): on the CPU 2 ns an element, against 5-40 for take or advanced indexing and 50 for a
// gather over the channels (measured, docs/devices.md).
inline at::Tensor contract(const at::Tensor& tab, int64_t ld, const std::vector<at::Tensor>& iy,
                           const std::vector<at::Tensor>& wy, const std::vector<at::Tensor>& ix,
                           const std::vector<at::Tensor>& wx) {
  const int64_t G = tab.size(0), C = tab.size(1), L = tab.size(2), M = iy[0].size(-1);
  const at::ScalarType wt = wx[0].scalar_type();
  const at::Tensor flat = tab.reshape({-1});
  const at::Tensor base = (at::arange(G * C, iy[0].options()) * L).view({G, C, 1});
  at::Tensor out;
  for (size_t b = 0; b < iy.size(); ++b) {
    const at::Tensor row = iy[b] * ld + base;
    for (size_t a = 0; a < ix.size(); ++a) {
      // the weight of a cell once per box, not per channel
      const at::Tensor w = wy[b] * wx[a];
      const at::Tensor v = flat.index_select(0, (row + ix[a]).view({-1})).view({G, C, M}).to(wt);
      out = out.defined() ? out.addcmul_(v, w) : v.mul_(w);
    }
  }
  return out;
}

// The adjoint of contract: add s (G, C, M) times d(contract)/d(tab) into grad (G, C, L), contiguous.
// One 1D index_add_ of the flat buffer per cell, the adjoint of contract's index_select
// (deterministic on the CPU).
inline void scatter(at::Tensor& grad, int64_t ld, const std::vector<at::Tensor>& iy, const std::vector<at::Tensor>& wy,
                    const std::vector<at::Tensor>& ix, const std::vector<at::Tensor>& wx, const at::Tensor& s) {
  const int64_t G = grad.size(0), C = grad.size(1), L = grad.size(2);
  at::Tensor flat = grad.view({-1});
  const at::Tensor base = (at::arange(G * C, iy[0].options()) * L).view({G, C, 1});
  for (size_t b = 0; b < iy.size(); ++b) {
    const at::Tensor row = iy[b] * ld + base;
    const at::Tensor sb = s * wy[b];
    for (size_t a = 0; a < ix.size(); ++a)
      flat.index_add_(0, (row + ix[a]).view({-1}), (sb * wx[a]).to(grad.scalar_type()).reshape({-1}));
  }
}

// A box's mean and its derivatives with respect to the centre and the half sizes along x and y
// (cpu::box_grad), from B = contract(D, D) and the table: (dc_x, dr_x, dc_y, dr_y), each (G, C, M).
struct BoxGrads {
  at::Tensor dc_x, dr_x, dc_y, dr_y;
};

inline BoxGrads box_grads(const at::Tensor& tab, int64_t ld, const Axis& ax, const Axis& ay, const at::Tensor& V,
                          const at::Tensor& inv_area) {
  std::vector<at::Tensor> pi, pw;
  BoxGrads g;
  derivative_terms(ax.j1, ax.s1, pi, pw);
  const at::Tensor dx1 = (contract(tab, ld, ay.idx, ay.w, pi, pw) - V * (ay.L * ax.dL1)) * inv_area;
  derivative_terms(ax.j0, ax.s0, pi, pw);
  const at::Tensor dx0 = (-contract(tab, ld, ay.idx, ay.w, pi, pw) - V * (ay.L * ax.dL0)) * inv_area;
  derivative_terms(ay.j1, ay.s1, pi, pw);
  const at::Tensor dy1 = (contract(tab, ld, pi, pw, ax.idx, ax.w) - V * (ax.L * ay.dL1)) * inv_area;
  derivative_terms(ay.j0, ay.s0, pi, pw);
  const at::Tensor dy0 = (-contract(tab, ld, pi, pw, ax.idx, ax.w) - V * (ax.L * ay.dL0)) * inv_area;
  // r == 0 on an axis: zero gradients there
  const at::Tensor zero = at::zeros({}, V.options());
  g.dc_x = at::where(ax.deg, zero, dx1 + dx0);
  g.dr_x = at::where(ax.deg, zero, dx1 - dx0);
  g.dc_y = at::where(ay.deg, zero, dy1 + dy0);
  g.dr_y = at::where(ay.deg, zero, dy1 - dy0);
  return g;
}

}  // namespace generic
}  // namespace torchsat
