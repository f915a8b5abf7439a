// Device-generic box_filter, _box_filter_with_derivs and _box_filter_backward built from ATen ops
// (box_terms.h): the kernels of the public ops on CUDA, MPS and XPU, and the _<op>_generic ops
// on every device (the tests compare them with the CPU kernels).
//
// Forward: the padded table of every plane (cumsum in the work dtype, float64 except on MPS;
// rounded to float32 for table_dtype=torch.float32, as the CPU rounds its float32 tables once),
// then the box terms of every pixel contracted with it, in row chunks of about kChunkBoxes values.
// Radii constant over each plane take a separable contraction (the y-terms combine table rows,
// then the x-terms read columns). Per-pixel radii under the zero and normalize borders read each
// box corner as the table's bilinear interpolation (16 reads and 12 lerps a box); under the other
// borders each box is read from 16 table cells (25 under wrap/reflect) with the weights of
// box_terms.h. The geometry is computed once for the channels that share a radius map, every read
// is one 1D index_select over all planes of a chunk, and on the CPU the chunks are spread over the
// threads (for_chunks). Non-finite inputs stay local as on the CPU: the finite values are summed
// with those zeroed, NaN, +Inf and -Inf are counted in tables of their own.
//
// Backward: the adjoint of every lookup added onto a table-shaped buffer (index_add_), then
// the reverse SAT; radius gradients are the exact derivatives of the table lookups (box_grads).
#include <ATen/ATen.h>
#include <torch/library.h>

#include <cmath>
#include <limits>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/generic/box_terms.h"

namespace torchsat {
namespace generic {

namespace {

// Overlaps smaller than this (in pixel^2) do not count as covering a non-finite pixel (as on the CPU).
constexpr double kCoverEps = 1e-9;

struct Filter {
  at::Tensor x;       // (N, C, H, W)
  at::Tensor ry, rx;  // (N, C, H, W) views of the radii in their own dtypes
  int64_t N = 0, C = 0, H = 0, W = 0;
  bool per_plane = false;  // radii constant over each plane
  bool shared = false;     // radii shared by the channels (geometry once per (n, pixel))
  at::ScalarType work = at::kDouble;
  Known known;  // what make_axis may rely on
};

Filter prepare(const at::Tensor& input, const at::Tensor& radius_y, const at::Tensor& radius_x, const char* fn) {
  check_filter_shapes(input, radius_y, radius_x, fn);
  Filter f;
  f.known.finite = true;  // centres j + 0.5, radii checked
  f.known.positive = check_nonnegative(radius_y, fn, "radius_y");
  if (!radius_x.is_same(radius_y)) f.known.positive &= check_nonnegative(radius_x, fn, "radius_x");
  f.x = to4d(input);
  f.N = f.x.size(0);
  f.C = f.x.size(1);
  f.H = f.x.size(2);
  f.W = f.x.size(3);
  f.ry = to4d(radius_y.expand(input.sizes()));
  f.rx = to4d(radius_x.expand(input.sizes()));
  f.per_plane = f.ry.stride(2) == 0 && f.ry.stride(3) == 0 && f.rx.stride(2) == 0 && f.rx.stride(3) == 0;
  f.shared = f.ry.stride(1) == 0 && f.rx.stride(1) == 0;
  f.work = work_dtype(input.device());
  return f;
}

// Padded table (N, C, H+1, W+1) of x: a cumsum in the work dtype, rounded once to dtype.
at::Tensor table_of(const at::Tensor& x, at::ScalarType work, at::ScalarType dtype) {
  at::Tensor t = at::empty({x.size(0), x.size(1), x.size(2) + 1, x.size(3) + 1}, x.options().dtype(work));
  // zero the first row and column only, then sum in place: no temporary of the table's size
  // (cumsum_out from x would convert x to the work dtype first, and write a strided out through
  // a proxy: up to 2 more tables at the peak)
  t.select(2, 0).zero_();
  t.narrow(2, 1, x.size(2)).select(3, 0).zero_();
  t.narrow(2, 1, x.size(2)).narrow(3, 1, x.size(3)).copy_(x);
  t.cumsum_(-1).cumsum_(-2);
  return t.to(dtype);
}

struct Tables {
  at::Tensor value;  // (N, C, H+1, W+1)
  std::vector<at::Tensor> counts;  // NaN, +Inf and -Inf count tables (non-finite input only)
  bool nonfinite = false;
};

Tables build_tables(const Filter& f, at::ScalarType tdt, const at::Tensor& off4) {
  Tables t;
  at::Tensor x = f.x;
  {  // two reductions, one synchronisation (NaN propagates into both extremes)
    const at::Tensor ext = at::stack({x.min(), x.max()}).to(at::kDouble).cpu();
    t.nonfinite = !std::isfinite(ext[0].item<double>()) || !std::isfinite(ext[1].item<double>());
  }
  if (t.nonfinite) {
    t.counts = {table_of(at::isnan(x), f.work, f.work), table_of(at::isposinf(x), f.work, f.work),
                table_of(at::isneginf(x), f.work, f.work)};
    x = at::where(at::isfinite(x), x, at::zeros({}, x.options()));
  }
  if (off4.defined()) x = x.to(f.work) - off4;
  if (tdt == at::kFloat && x.scalar_type() != at::kFloat) x = x.to(at::kFloat);  // values rounded as on the CPU
  t.value = table_of(x, f.work, tdt);
  return t;
}

// Under the zero and normalize borders each box edge is a position clamped to [0, n], and a
// corner of the box reads the table's bilinear interpolation there: exact, because the integral of
// a piecewise-constant image is bilinear inside each cell. Along an axis the two edges are a cell
// (int64) and a fraction in [0, 1] each: (N, Cr, M) tensors.
struct Edges {
  at::Tensor i0, i1, f0, f1;
};

// The edges of boxes of half size r about the pixel centres c = j + 0.5 (fl = j) along an axis of n
// pixels; fills a.L and a.Lin. A box inside one cell (r < 0.5, r == 0 included, and radii below
// the centre's rounding) is that cell, as in make_axis: its corners are integers, so it reads the
// pixel's four table entries with weights 1 and a radius of 1e-20 gives the pixel value.
Edges bilinear_edges(const at::Tensor& c, const at::Tensor& fl, const at::Tensor& r, int64_t n, Border b, Axis& a,
                     at::ScalarType index_dtype) {
  const double nd = static_cast<double>(n);
  at::Tensor x0 = c - r, x1 = c + r;
  const at::Tensor deg = at::floor(x0) == at::floor(x1);
  x0 = at::where(deg, fl, x0);
  x1 = at::where(deg, fl + 1.0, x1);
  if (b == Border::Zero) a.L = x1 - x0;
  x0.clamp_(0.0, nd);
  x1.clamp_(0.0, nd);
  a.Lin = x1 - x0;
  if (b != Border::Zero) a.L = a.Lin;
  Edges e;
  const at::Tensor i0 = at::floor(x0).clamp_max_(nd - 1.0), i1 = at::floor(x1).clamp_max_(nd - 1.0);
  e.f0 = x0.sub_(i0);
  e.f1 = x1.sub_(i1);
  e.i0 = i0.to(index_dtype);
  e.i1 = i1.to(index_dtype);
  return e;
}

// The boxes of a row chunk [i0, i0 + h) of every plane (or of the planes' shared radii).
struct Chunk {
  Axis ax, ay;
  at::Tensor A, inv, live;  // area, 1 / area (0 where there is no box), box present and finite
  bool separable = false;   // per-plane radii: ax (N, C, 1, W), ay (N, C, h, 1)
  bool bilinear = false;    // zero/normalize borders, per-pixel radii: the edges in bx, by (ax, ay hold L, Lin)
  Edges bx, by;
  int64_t i0 = 0, h = 0;    // rows [i0, i0 + h)
  int64_t j0 = 0, w = 0;    // columns [j0, j0 + w) (bilinear chunks are tiles; others span every column)
};

// Up to this many planes (N * C) bilinear_integral reads plane by plane from each plane's views of
// the table; beyond, one read over every plane, the planes' offsets added to the indices.
constexpr int64_t kPlaneReads = 16;

// The box integrals of a bilinear chunk from tab (N, K, H+1, W+1): (N, K, M) in the work dtype.
// Each corner is 4 index_select reads of the flat table (the table and its views shifted by 1, ld
// and ld + 1, so one index of every plane serves the 4 cells; a shift never leaves a plane, as the
// cells are at most H - 1, W - 1) and 3 lerps: 16 reads and 12 lerps a box, each one op over every
// plane of the chunk. A 1D index_select is the fastest read ATen has on the CPU (2 ns an element,
// against 5-40 for take or advanced indexing, 50 for gather over the channels).
at::Tensor bilinear_integral(const Chunk& ch, const at::Tensor& tab, at::ScalarType wt) {
  const int64_t N = tab.size(0), K = tab.size(1), ld = tab.size(3), L = tab.size(2) * ld;
  const int64_t Cr = ch.bx.i0.size(1), M = ch.bx.i0.size(2);
  const at::Tensor flat = tab.reshape({-1});
  // corners (y1, x1), (y1, x0), (y0, x1), (y0, x0), signs + - - +
  const at::Tensor ry1 = ch.by.i1 * ld, ry0 = ch.by.i0 * ld;
  const at::Tensor* ix[4] = {&ch.bx.i1, &ch.bx.i0, &ch.bx.i1, &ch.bx.i0};
  const at::Tensor* ry[4] = {&ry1, &ry1, &ry0, &ry0};
  const at::Tensor* fx[4] = {&ch.bx.f1, &ch.bx.f0, &ch.bx.f1, &ch.bx.f0};
  const at::Tensor* fy[4] = {&ch.by.f1, &ch.by.f1, &ch.by.f0, &ch.by.f0};
  // few planes: each plane's reads from its own views of the table (no int64 pass adding the
  // planes' offsets to the indices, 16% of a 2048^2 forward); many: one read over every plane
  const bool per_plane = N * K <= kPlaneReads;
  const at::Tensor base =
      per_plane ? at::Tensor() : (at::arange(N * K, ch.bx.i0.options().dtype(at::kLong)) * L).view({N, K, 1});
  const int64_t offs[4] = {0, 1, ld, ld + 1};
  at::Tensor v[4];
  for (int q = 0; q < 4; ++q) {
    const at::Tensor k = *ry[q] + *ix[q];  // (N, Cr, M)
    at::Tensor cell[4];
    if (per_plane) {
      for (int e = 0; e < 4; ++e) {
        cell[e] = at::empty({N, K, M}, tab.options());
        for (int64_t g = 0; g < N; ++g)
          for (int64_t c = 0; c < K; ++c) {
            at::Tensor dst = cell[e][g][c];
            at::index_select_out(dst, flat.narrow(0, (g * K + c) * L + offs[e], L - ld - 1), 0,
                                 k[g][Cr == 1 ? 0 : c]);
          }
        cell[e] = cell[e].to(wt);
      }
    } else {
      const at::Tensor idx = (k.to(at::kLong) + base).view({-1});
      for (int e = 0; e < 4; ++e)
        cell[e] = flat.narrow(0, offs[e], flat.numel() - ld - 1).index_select(0, idx).view({N, K, M}).to(wt);
    }
    cell[0].lerp_(cell[1], *fx[q]);
    cell[2].lerp_(cell[3], *fx[q]);
    v[q] = cell[0].lerp_(cell[2], *fy[q]);
  }
  return v[0].sub_(v[1]).sub_(v[2].sub_(v[3]));
}

// The adjoint of bilinear_integral: add s (N, K, M) times d(integral)/d(tab) into the flat buffer G
// (N, K, H+1, W+1): 16 index_add_ a box, the weights of its 16 reads.
void bilinear_scatter(const Chunk& ch, at::Tensor& G, const at::Tensor& s) {
  const int64_t N = G.size(0), K = G.size(1), ld = G.size(3), L = G.size(2) * ld;
  at::Tensor flat = G.view({-1});
  const int64_t span = flat.numel() - ld - 1;
  at::Tensor t[4] = {flat.narrow(0, 0, span), flat.narrow(0, 1, span), flat.narrow(0, ld, span),
                     flat.narrow(0, ld + 1, span)};
  const at::Tensor base = (at::arange(N * K, ch.bx.i0.options().dtype(at::kLong)) * L).view({N, K, 1});
  const at::Tensor ry1 = ch.by.i1.to(at::kLong) * ld + base, ry0 = ch.by.i0.to(at::kLong) * ld + base;
  const at::Tensor* ix[4] = {&ch.bx.i1, &ch.bx.i0, &ch.bx.i1, &ch.bx.i0};
  const at::Tensor* ry[4] = {&ry1, &ry1, &ry0, &ry0};
  const at::Tensor* fx[4] = {&ch.bx.f1, &ch.bx.f0, &ch.bx.f1, &ch.bx.f0};
  const at::Tensor* fy[4] = {&ch.by.f1, &ch.by.f1, &ch.by.f0, &ch.by.f0};
  const at::Tensor neg = -s;
  for (int q = 0; q < 4; ++q) {
    const at::Tensor idx = (*ry[q] + *ix[q]).view({-1});
    const at::Tensor& u = q == 0 || q == 3 ? s : neg;  // signs + - - +
    const at::Tensor b = u * *fy[q], a = u - b;        // weights of the rows i and i + 1
    const at::Tensor bx = b * *fx[q], ax = a * *fx[q];
    t[0].index_add_(0, idx, (a - ax).reshape({-1}));
    t[1].index_add_(0, idx, ax.reshape({-1}));
    t[2].index_add_(0, idx, (b - bx).reshape({-1}));
    t[3].index_add_(0, idx, bx.reshape({-1}));
  }
}

// Per-plane radii: the axis terms of all columns / all rows (computed once per call).
struct PlaneAxes {
  Axis ax, ay;  // ax (N, C, 1, W), ay (N, C, H, 1)
};

PlaneAxes plane_axes(const Filter& f, Border border, bool grads) {
  const auto opts = f.x.options().dtype(f.work);
  const at::Tensor rx = f.rx.select(3, 0).select(2, 0).to(f.work).view({f.N, f.C, 1, 1});
  const at::Tensor ry = f.ry.select(3, 0).select(2, 0).to(f.work).view({f.N, f.C, 1, 1});
  const at::Tensor cx = (at::arange(f.W, opts) + 0.5).view({1, 1, 1, f.W});
  const at::Tensor cy = (at::arange(f.H, opts) + 0.5).view({1, 1, f.H, 1});
  PlaneAxes p;
  p.ax = make_axis(cx.expand({f.N, f.C, 1, f.W}), rx.expand({f.N, f.C, 1, f.W}), f.W, border, grads, f.known);
  p.ay = make_axis(cy.expand({f.N, f.C, f.H, 1}), ry.expand({f.N, f.C, f.H, 1}), f.H, border, grads, f.known);
  return p;
}

Axis narrow_axis(const Axis& a, int64_t dim, int64_t start, int64_t len) {
  Axis o;
  for (const auto& t : a.idx) o.idx.push_back(t.narrow(dim, start, len));
  for (const auto& t : a.w) o.w.push_back(t.narrow(dim, start, len));
  for (auto [src, dst] : {std::pair<const at::Tensor*, at::Tensor*>{&a.L, &o.L}, {&a.Lin, &o.Lin}, {&a.ok, &o.ok},
                          {&a.deg, &o.deg}, {&a.j0, &o.j0}, {&a.j1, &o.j1}, {&a.s0, &o.s0}, {&a.s1, &o.s1},
                          {&a.dL0, &o.dL0}, {&a.dL1, &o.dL1}})
    if (src->defined()) *dst = src->dim() > dim ? src->narrow(dim, start, len) : *src;
  return o;
}

int64_t rows_per_chunk(const Filter& f) {
  const int64_t per_row = f.N * (f.shared ? 1 : f.C) * f.W;
  return std::max<int64_t>(1, std::min<int64_t>(f.H, kChunkBoxes / std::max<int64_t>(per_row, 1)));
}

// Whether the forward chunks take the bilinear form: zero/normalize borders and radii that vary
// within a plane (radii constant over each plane take the separable contraction).
bool use_bilinear(const Filter& f, Border border) {
  return (border == Border::Zero || border == Border::Normalize) && !f.per_plane;
}

bool bilinear_per_plane(const Filter& f) { return f.N * f.C <= kPlaneReads; }

// The tiles of the bilinear form: about kChunkBoxes values of every plane, at most kTileCols
// columns wide, so that the table cells a tile's boxes read (its rows and columns widened by the
// radii) stay in a core's cache while one read runs over a plane: 256 columns of boxes of radius
// 31 read 320 x 150 cells, 370 KiB of float64 a plane.
constexpr int64_t kTileCols = 256;

struct Tiling {
  int64_t rows = 1, cols = 1, row_blocks = 1, col_blocks = 1;
};

// The chunks of a call: tiles for the bilinear form; whole rows otherwise (the per-plane form's
// values of every plane, the term form's boxes of the planes' radius maps).
Tiling chunk_tiling(const Filter& f, bool bilinear) {
  Tiling t;
  t.cols = bilinear && f.W > kTileCols + kTileCols / 2 ? kTileCols : f.W;
  const int64_t planes = bilinear || f.per_plane ? f.N * f.C : f.N * (f.shared ? 1 : f.C);
  t.rows = std::max<int64_t>(1, std::min<int64_t>(f.H, kChunkBoxes / std::max<int64_t>(planes * t.cols, 1)));
  t.row_blocks = (f.H + t.rows - 1) / t.rows;
  t.col_blocks = (f.W + t.cols - 1) / t.cols;
  return t;
}

Chunk make_chunk(const Filter& f, const PlaneAxes* planes, int64_t i0, int64_t h, Border border, bool grads,
                 bool bilinear = false, int64_t j0 = 0, int64_t w = -1) {
  Chunk ch;
  ch.i0 = i0;
  ch.h = h;
  ch.j0 = j0;
  ch.w = w < 0 ? f.W : w;
  if (bilinear) {
    // (N, Cr, h, w) geometry from the centres' broadcast views, flattened to (N, Cr, h * w)
    const auto opts = f.x.options().dtype(f.work);
    const int64_t Cr = f.shared ? 1 : f.C;
    w = ch.w;
    auto tile = [&](const at::Tensor& r) {
      return r.narrow(1, 0, Cr).narrow(2, i0, h).narrow(3, j0, w).to(f.work).contiguous();
    };
    const at::Tensor fx = at::arange(j0, j0 + w, opts).view({1, 1, 1, w});
    const at::Tensor fy = at::arange(i0, i0 + h, opts).view({1, 1, h, 1});
    ch.bilinear = true;
    // int32 cells where bilinear_integral reads plane by plane and a plane's flat index fits (AVX2
    // converts float64 to int32 in vector registers, to int64 one value at a time)
    const at::ScalarType index_dtype =
        bilinear_per_plane(f) && (f.H + 1) * (f.W + 1) < (int64_t{1} << 31) ? at::kInt : at::kLong;
    ch.bx = bilinear_edges(fx + 0.5, fx, tile(f.rx), f.W, border, ch.ax, index_dtype);
    ch.by = bilinear_edges(fy + 0.5, fy, tile(f.ry), f.H, border, ch.ay, index_dtype);
    const std::vector<int64_t> flat = {f.N, Cr, h * w};
    for (at::Tensor* t : {&ch.bx.i0, &ch.bx.i1, &ch.bx.f0, &ch.bx.f1, &ch.by.i0, &ch.by.i1, &ch.by.f0, &ch.by.f1,
                          &ch.ax.L, &ch.ax.Lin, &ch.ay.L, &ch.ay.Lin})
      *t = t->reshape(flat);
    ch.A = ch.ax.L * ch.ay.L;
    ch.live = ch.A > 0.0;
    ch.inv = at::where(ch.live, ch.A.reciprocal(), 0.0);
    return ch;
  }
  if (planes != nullptr) {
    ch.separable = true;
    ch.ax = planes->ax;
    ch.ay = narrow_axis(planes->ay, 2, i0, h);
  } else {
    // (N, Cr, h * W) terms, Cr = 1 for radii shared by the channels
    const auto opts = f.x.options().dtype(f.work);
    const int64_t Cr = f.shared ? 1 : f.C;
    auto rows = [&](const at::Tensor& r) {
      return r.narrow(1, 0, Cr).narrow(2, i0, h).to(f.work).reshape({f.N, Cr, h * f.W});
    };
    const at::Tensor jj = at::arange(f.W, opts).add_(0.5).repeat({h});
    const at::Tensor ii = at::arange(i0, i0 + h, opts).add_(0.5).repeat_interleave(f.W);
    ch.ax = make_axis(jj.expand({f.N, Cr, h * f.W}), rows(f.rx), f.W, border, grads, f.known);
    ch.ay = make_axis(ii.expand({f.N, Cr, h * f.W}), rows(f.ry), f.H, border, grads, f.known);
  }
  ch.A = ch.ax.L * ch.ay.L;
  ch.live = f.known.finite ? ch.A > 0.0 : (ch.A > 0.0) & ch.ax.ok & ch.ay.ok;
  ch.inv = at::where(ch.live, ch.A.reciprocal(), 0.0);
  return ch;
}

// Box integrals of a chunk from tab (N, K, H+1, W+1): (N, K, h, W) for separable chunks, (N, K, h * W)
// otherwise.
at::Tensor integral(const Chunk& ch, const at::Tensor& tab) {
  const int64_t N = tab.size(0), K = tab.size(1), ld = tab.size(3), W = ld - 1;
  if (ch.bilinear) return bilinear_integral(ch, tab, ch.inv.scalar_type());
  if (!ch.separable) return contract(tab.reshape({N, K, -1}), ld, ch.ay.idx, ch.ay.w, ch.ax.idx, ch.ax.w);
  // y-terms combine table rows, then x-terms read columns: 1D index_selects over every plane (the
  // planes' offsets added to the indices; on the CPU far faster than gathers, docs/devices.md)
  const at::ScalarType wt = ch.ay.w[0].scalar_type();
  const int64_t h = ch.h, rows_per_plane = tab.size(2);
  const auto lopts = ch.ay.idx[0].options();
  const at::Tensor rows2 = tab.reshape({N * K * rows_per_plane, ld});
  const at::Tensor pbase = (at::arange(N * K, lopts) * rows_per_plane).view({N, K, 1, 1});
  at::Tensor R;
  for (size_t b = 0; b < ch.ay.idx.size(); ++b) {
    const at::Tensor idx = (ch.ay.idx[b] + pbase).view({-1});  // (N, K, h, 1)
    const at::Tensor rows = rows2.index_select(0, idx).view({N, K, h, ld}).to(wt);
    R = b == 0 ? rows.mul_(ch.ay.w[b]) : R.addcmul_(rows, ch.ay.w[b]);
  }
  const at::Tensor flat = R.view({-1});
  const at::Tensor rbase = (at::arange(N * K * h, lopts) * ld).view({N, K, h, 1});
  at::Tensor B;
  for (size_t a = 0; a < ch.ax.idx.size(); ++a) {
    const at::Tensor cols = flat.index_select(0, (ch.ax.idx[a] + rbase).view({-1})).view({N, K, h, W});
    B = a == 0 ? cols.mul_(ch.ax.w[a]) : B.addcmul_(cols, ch.ax.w[a]);
  }
  return B;
}

// The adjoint of integral: add s (the chunk's shape) times d(integral)/d(tab) into G (N, C, H+1, W+1).
void scatter_chunk(const Chunk& ch, at::Tensor& G, const at::Tensor& s) {
  const int64_t N = G.size(0), C = G.size(1), ld = G.size(3);
  if (ch.bilinear) return bilinear_scatter(ch, G, s);
  if (!ch.separable) {
    at::Tensor G3 = G.view({N, C, -1});
    scatter(G3, ld, ch.ay.idx, ch.ay.w, ch.ax.idx, ch.ax.w, s);
    return;
  }
  // the adjoint of integral's index_selects: index_add_ of columns into the rows' adjoint, then of
  // those rows into G
  const int64_t h = ch.h, rows_per_plane = G.size(2);
  const auto lopts = ch.ax.idx[0].options();
  at::Tensor Radj = at::zeros({N, C, h, ld}, G.options());
  at::Tensor flat = Radj.view({-1});
  const at::Tensor rbase = (at::arange(N * C * h, lopts) * ld).view({N, C, h, 1});
  for (size_t a = 0; a < ch.ax.idx.size(); ++a)
    flat.index_add_(0, (ch.ax.idx[a] + rbase).view({-1}), (s * ch.ax.w[a]).reshape({-1}));
  at::Tensor G2 = G.view({N * C * rows_per_plane, ld});
  const at::Tensor pbase = (at::arange(N * C, lopts) * rows_per_plane).view({N, C, 1, 1});
  for (size_t b = 0; b < ch.ay.idx.size(); ++b)
    G2.index_add_(0, (ch.ay.idx[b] + pbase).view({-1}), (Radj * ch.ay.w[b]).view({N * C * h, ld}));
}

// Where a chunk's box overlaps non-finite pixels: NaN, +Inf or -Inf (else undefined: finite).
void apply_counts(const Chunk& ch, const Tables& t, at::Tensor& v) {
  auto covered = [&](const at::Tensor& tab) { return integral(ch, tab).abs() > kCoverEps; };
  const at::Tensor nan = covered(t.counts[0]), pos = covered(t.counts[1]), neg = covered(t.counts[2]);
  const auto o = v.options();
  const double inf = std::numeric_limits<double>::infinity();
  v = at::where(pos, at::full({}, inf, o), v);
  v = at::where(neg, at::full({}, -inf, o), v);
  v = at::where(nan | (pos & neg), at::full({}, std::numeric_limits<double>::quiet_NaN(), o), v);
}

// A chunk's result (N, C, ...) as (N, C, h, w): its rows [i0, i0 + h) and columns [j0, j0 + w).
at::Tensor as_rows(const Chunk& ch, const at::Tensor& v, int64_t N, int64_t C) {
  return ch.separable ? v : v.view({N, C, ch.h, ch.w});
}

at::Tensor box_filter_generic(const at::Tensor& input, const at::Tensor& radius_y, const at::Tensor& radius_x,
                              c10::string_view border_name, c10::optional<at::ScalarType> table_dtype,
                              const c10::optional<at::Tensor>& offset_in) {
  const Border border = parse_border(border_name, "box_filter");
  const Filter f = prepare(input, radius_y, radius_x, "box_filter");
  // float64 tables where the device has float64; on MPS float32 tables with the per-plane mean
  // offset (docs/devices.md)
  const bool f64 = f.work == at::kDouble;
  const at::ScalarType tdt = check_table_dtype(table_dtype, f64 ? at::kDouble : at::kFloat);
  c10::optional<at::Tensor> offset = offset_in;
  at::Tensor off4;
  if (offset.has_value()) {
    const std::vector<int64_t> osz = check_offset_shape(input, *offset);
    off4 = to4d(offset->to(f.work).expand(osz));
  }
  // a channels-last image gives a channels-last result, as on the CPU
  at::Tensor out = at::empty(input.sizes(), input.options().memory_format(result_format(input)));
  if (out.numel() == 0) return out;
  if (!f64 && !offset.has_value() && !table_dtype.has_value()) {
    const at::Tensor x = f.x.to(f.work);
    off4 = at::where(at::isfinite(x), x, 0.0).mean({2, 3}, true);
    offset = off4;
  }
  const Tables t = build_tables(f, tdt, off4);
  at::Tensor out4 = to4d(out);
  PlaneAxes planes;
  if (f.per_plane) planes = plane_axes(f, border, false);
  const bool bilinear = use_bilinear(f, border);
  const Tiling tl = chunk_tiling(f, bilinear);
  for_chunks(input.device(), tl.row_blocks * tl.col_blocks, [&](int64_t c0, int64_t c1) {
    for (int64_t q = c0; q < c1; ++q) {
      const int64_t i0 = q / tl.col_blocks * tl.rows, h = std::min(tl.rows, f.H - i0);
      const int64_t j0 = q % tl.col_blocks * tl.cols, w = std::min(tl.cols, f.W - j0);
      const Chunk ch = make_chunk(f, f.per_plane ? &planes : nullptr, i0, h, border, false, bilinear, j0, w);
      at::Tensor v = integral(ch, t.value);
      at::Tensor dst = out4.narrow(2, i0, h).narrow(3, j0, w);
      if (!offset.has_value() && !t.nonfinite) {
        // B / A rounded once to the output's dtype, straight into its rows
        at::mul_out(dst, as_rows(ch, v, f.N, f.C), as_rows(ch, ch.inv, f.N, ch.inv.size(1)));
        continue;
      }
      v.mul_(ch.inv);
      if (offset.has_value()) {
        // the paper's signed storage: under the zero border only the part inside the image had o removed
        const at::Tensor o = ch.separable ? off4 : off4.reshape({f.N, f.C, 1});
        v = border == Border::Zero ? v + o * (ch.ax.Lin * ch.ay.Lin) * ch.inv : v + o;
        v = at::where(ch.A > 0.0, v, 0.0);  // no box: 0 (without an offset B / A is already 0 there)
      }
      if (t.nonfinite) apply_counts(ch, t, v);
      dst.copy_(as_rows(ch, v, f.N, f.C));
    }
  });
  return out;
}

// d(output)/d(radius_y) and d(output)/d(radius_x) per element times g (N, C, H, W), zero where g is
// zero or the box is not finite: (N, C, H, W) maps in the work dtype.
std::pair<at::Tensor, at::Tensor> radius_derivs(const Filter& f, Border border, const at::Tensor& g4) {
  const Tables t = build_tables(f, f.work, at::Tensor());
  Filter fe = f;  // geometry per pixel, the radii expanded
  fe.per_plane = false;
  at::Tensor gy = at::zeros({f.N, f.C, f.H, f.W}, f.x.options().dtype(f.work));
  at::Tensor gx = at::zeros_like(gy);
  const at::Tensor tab = t.value.reshape({f.N, f.C, -1});
  const int64_t ld = f.W + 1, step = rows_per_chunk(fe);
  const at::Tensor zero = at::zeros({}, gy.options());
  for_chunks(f.x.device(), (f.H + step - 1) / step, [&](int64_t c0, int64_t c1) {
    for (int64_t q = c0; q < c1; ++q) {
      const int64_t i0 = q * step, h = std::min(step, f.H - i0);
      const Chunk ch = make_chunk(fe, nullptr, i0, h, border, true);
      const at::Tensor g = g4.narrow(2, i0, h).reshape({f.N, f.C, h * f.W}).to(f.work);
      const at::Tensor V = contract(tab, ld, ch.ay.idx, ch.ay.w, ch.ax.idx, ch.ax.w) * ch.inv;
      const BoxGrads bg = box_grads(tab, ld, ch.ax, ch.ay, V, ch.inv);
      at::Tensor keep = ch.live & (g != 0.0);
      if (t.nonfinite) {
        at::Tensor probe = at::zeros_like(V);
        apply_counts(ch, t, probe);
        keep = keep & at::isfinite(probe);
      }
      gy.narrow(2, i0, h).copy_(at::where(keep, g * bg.dr_y, zero).view({f.N, f.C, h, f.W}));
      gx.narrow(2, i0, h).copy_(at::where(keep, g * bg.dr_x, zero).view({f.N, f.C, h, f.W}));
    }
  });
  return {gy, gx};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_filter_backward_generic(
    const at::Tensor& grad_in, const c10::optional<at::Tensor>& input, const at::Tensor& radius_y,
    const at::Tensor& radius_x, c10::string_view border_name, std::array<bool, 3> mask,
    const c10::optional<at::Tensor>& deriv_y, const c10::optional<at::Tensor>& deriv_x) {
  const char* fn = "_box_filter_backward";
  const Border border = parse_border(border_name, fn);
  check_filter_backward_args(grad_in, input, deriv_y, deriv_x, mask, fn);
  auto none = [&](const at::Tensor& like) { return at::empty({0}, grad_in.options().dtype(like.scalar_type())); };
  if (deriv_y.has_value() || deriv_x.has_value()) {
    const at::ScalarType work = work_dtype(grad_in.device());
    auto from_derivs = [&](const at::Tensor& d, const at::Tensor& r) {
      return at::sum_to(grad_in.to(work) * d.to(work), r.sizes()).to(r.scalar_type());
    };
    at::Tensor gi = mask[0] ? std::get<0>(box_filter_backward_generic(grad_in, input, radius_y, radius_x,
                                                                      border_name, {true, false, false},
                                                                      c10::nullopt, c10::nullopt))
                            : none(grad_in);
    return {gi, mask[1] ? from_derivs(*deriv_y, radius_y) : none(radius_y),
            mask[2] ? from_derivs(*deriv_x, radius_x) : none(radius_x)};
  }
  // the output gradient stands in for the input when only the image gradient is needed
  const Filter f = prepare(input.has_value() ? *input : grad_in, radius_y, radius_x, fn);
  at::Tensor g_input = none(grad_in), g_ry = none(radius_y), g_rx = none(radius_x);
  const at::Tensor g4 = to4d(grad_in);
  const bool empty = grad_in.numel() == 0;
  if (mask[0]) {
    at::Tensor G = at::zeros({f.N, f.C, f.H + 1, f.W + 1}, grad_in.options().dtype(f.work));
    if (!empty) {
      PlaneAxes planes;
      if (f.per_plane) planes = plane_axes(f, border, false);
      const bool bilinear = use_bilinear(f, border);
      const Tiling tl = chunk_tiling(f, bilinear);
      // one buffer for every chunk: the chunks run in turn
      for (int64_t q = 0; q < tl.row_blocks * tl.col_blocks; ++q) {
        const int64_t i0 = q / tl.col_blocks * tl.rows, h = std::min(tl.rows, f.H - i0);
        const int64_t j0 = q % tl.col_blocks * tl.cols, w = std::min(tl.cols, f.W - j0);
        const Chunk ch = make_chunk(f, f.per_plane ? &planes : nullptr, i0, h, border, false, bilinear, j0, w);
        at::Tensor g = g4.narrow(2, i0, h).narrow(3, j0, w).to(f.work);
        if (!ch.separable) g = g.reshape({f.N, f.C, h * w});
        scatter_chunk(ch, G, g * ch.inv);
      }
    }
    // the adjoint of the table: grad_input[i, j] = sum of G over rows > i and columns > j
    const at::Tensor sub = G.narrow(2, 1, f.H).narrow(3, 1, f.W);
    g_input = sub.flip({-2, -1})
                  .cumsum(-1)
                  .cumsum(-2)
                  .flip({-2, -1})
                  .to(grad_in.scalar_type())
                  .view(grad_in.sizes())
                  .contiguous(result_format(grad_in));
  }
  if (mask[1] || mask[2]) {
    if (empty) {
      if (mask[1]) g_ry = at::zeros(radius_y.sizes(), grad_in.options().dtype(radius_y.scalar_type()));
      if (mask[2]) g_rx = at::zeros(radius_x.sizes(), grad_in.options().dtype(radius_x.scalar_type()));
    } else {
      const auto [gy, gx] = radius_derivs(f, border, g4);
      if (mask[1]) g_ry = at::sum_to(gy.view(grad_in.sizes()), radius_y.sizes()).to(radius_y.scalar_type());
      if (mask[2]) g_rx = at::sum_to(gx.view(grad_in.sizes()), radius_x.sizes()).to(radius_x.scalar_type());
    }
  }
  return {g_input, g_ry, g_rx};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_filter_with_derivs_generic(
    const at::Tensor& input, const at::Tensor& radius_y, const c10::optional<at::Tensor>& radius_x,
    c10::string_view border_name) {
  const char* fn = "_box_filter_with_derivs";
  const Border border = parse_border(border_name, fn);
  const bool iso = !radius_x.has_value();  // one radius for both axes: one derivative, their sum
  const at::Tensor& rx = iso ? radius_y : *radius_x;
  const Filter f = prepare(input, radius_y, rx, fn);
  const at::ScalarType ddt = input.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  const at::MemoryFormat fmt = result_format(input);
  const auto opts = input.options().memory_format(fmt);
  if (input.numel() == 0)
    return {at::empty(input.sizes(), opts), at::empty(input.sizes(), opts.dtype(ddt)),
            iso ? at::empty({0}, input.options().dtype(ddt)) : at::empty(input.sizes(), opts.dtype(ddt))};
  at::Tensor out = box_filter_generic(input, radius_y, rx, border_name, c10::nullopt, c10::nullopt);
  const auto [dy, dx] = radius_derivs(f, border, at::ones_like(f.x));
  if (iso) return {out, (dy + dx).to(ddt).view(input.sizes()).contiguous(fmt), at::empty({0}, input.options().dtype(ddt))};
  return {out, dy.to(ddt).view(input.sizes()).contiguous(fmt), dx.to(ddt).view(input.sizes()).contiguous(fmt)};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  m.def(
      "_box_filter_generic(Tensor input, Tensor radius_y, Tensor radius_x, str border='normalize', "
      "ScalarType? table_dtype=None, Tensor? offset=None) -> Tensor");
  m.def(
      "_box_filter_with_derivs_generic(Tensor input, Tensor radius_y, Tensor? radius_x, str border='normalize') -> "
      "(Tensor, Tensor, Tensor)");
  m.def(
      "_box_filter_backward_generic(Tensor grad, Tensor? input, Tensor radius_y, Tensor radius_x, str border, "
      "bool[3] output_mask, Tensor? deriv_y=None, Tensor? deriv_x=None) -> (Tensor, Tensor, Tensor)");
}

#define TORCHSAT_BOX_FILTER_GENERIC(KEY)                                          \
  TORCH_LIBRARY_IMPL(torchsat, KEY, m) {                                          \
    m.impl("_box_filter_generic", &box_filter_generic);                           \
    m.impl("_box_filter_with_derivs_generic", &box_filter_with_derivs_generic);   \
    m.impl("_box_filter_backward_generic", &box_filter_backward_generic);         \
  }
TORCHSAT_BOX_FILTER_GENERIC(CPU)
TORCHSAT_BOX_FILTER_GENERIC(CUDA)
TORCHSAT_BOX_FILTER_GENERIC(MPS)
TORCHSAT_BOX_FILTER_GENERIC(XPU)

#define TORCHSAT_BOX_FILTER_DEVICE(KEY)                                   \
  TORCH_LIBRARY_IMPL(torchsat, KEY, m) {                                  \
    m.impl("box_filter", &box_filter_generic);                            \
    m.impl("_box_filter_with_derivs", &box_filter_with_derivs_generic);   \
    m.impl("_box_filter_backward", &box_filter_backward_generic);         \
  }
TORCHSAT_BOX_FILTER_DEVICE(CUDA)
TORCHSAT_BOX_FILTER_DEVICE(MPS)
TORCHSAT_BOX_FILTER_DEVICE(XPU)

}  // namespace generic
}  // namespace torchsat
