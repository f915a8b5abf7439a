// box_filter from one image-sized table of channel cells: the forward route, with or without the
// radius derivatives, for per-pixel boxes too large for the strip-local rings, under the zero
// extensions (zeros, normalize).
//
// The rings of box_filter_local_forward.cpp hold the 2R + 2 table rows a strip's boxes reach, each
// of strip + 2R cells, and rebuild every row for every strip: for radii of a few hundred pixels
// they outgrow an image-sized table and the rebuilding outgrows the filtering. Under the zero
// extensions a box reaching outside the image reads the table of the image itself at its edges
// clamped to the image (the integral of the zero-extended image is constant outside it), so one
// table of (H + 1) x (W + 1) cells (and one more row and cell on each side, for the derivatives:
// Table), built once, serves boxes of every size. Its cells hold the
// channels that share their radii side by side, as the rings do: a box's 16 reads are 8 pairs of
// adjacent cells, one or two cache lines each for all channels (the planar tables of the
// image-sized route read 16 a channel), and the box geometry is the rings' (block_geometry with
// Clip), computed once for the channels.
//
// The table is built in bands of kBand rows, each summed from zero (build_row, in place on one
// row), and then every band adds the totals of the bands above it: the same sums whatever the
// thread count.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <atomic>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

#include "ops/cpu/box_filter_local_parts.h"
#include "ops/cpu/sat_kernel.h"

namespace torchsat {
namespace cpu {

namespace {

using namespace local;

constexpr int64_t kBand = 64;  // table rows a build task sums from zero
// Pixels between the prefetch of a box's table cells and their use: the boxes of a row land on
// rows far apart, so each read (or read-modify-write) misses; fetched 32 pixels ahead, the misses
// overlap. Measured (2048^2 x 3, r in [0, 1024], 1 thread): forward 207 -> 131 ms, with
// derivatives 449 -> ~190 ms, image gradient (8 ahead before) 204 -> 165 ms; 24 and 48 no better.
constexpr int kCellsAhead = 32;

// The table of a channel group, cells of CL lanes: rows -1 .. H + 1 of ld doubles, each with
// cells -1 .. W + 1. Rows 0 .. H and cells 0 .. W are the summed-area table; row -1 and cell -1
// are 0, row H + 1 and cell W + 1 copies of row H and cell W (the table's values outside the
// image under the zero extensions, which give an edge outside the image a derivative of 0,
// grad_cells<Clip>). p: cell 0 of row 0.
struct Table {
  double* p;
  int64_t ld;
  int CL;
  double* row(int64_t r) const { return p - CL + r * ld; }  // cell -1 of row r
};

// Rows t0 + 1 .. t1 of the table of channels c0 .. c0 + cl - 1 of item n: the image rows t0 .. t1 - 1
// summed from zero at row t0 (the band's share; the carry comes after).
template <Simd L, int CL, typename T>
TS_INLINE void build_band(const LocalFilter& f, const T* x, int64_t n, int64_t c0, int cl, Table tb, int64_t t0,
                          int64_t t1, Scratch& s) {
  const Frame fr{0, 0, f.W, /*mask: one row, summed in place*/ 0, tb.ld, CL};
  double* acc = s.ring.assign(static_cast<size_t>(tb.ld), 0.0);  // cell -1 stays 0
  s.ext.assign(static_cast<size_t>(f.W * CL), 0.0);
  s.cols.resize(static_cast<size_t>(f.W));  // every column is inside the frame: never read
  Planes<T> src;
  src.cl = cl;
  src.sy = f.sh;
  src.sx = f.sw;
  for (int c = 0; c < cl; ++c) src.p[c] = x + f.at(n, c0 + c, 0, 0);
  for (int64_t t = t0; t < t1; ++t) {
    build_row<L, CL, T>(fr, src, f.H, f.W, f.border, s.cols.data(), s.ext.data(), acc + CL, t + 1, 1);
    for (int c = 0; c < CL; ++c) acc[(f.W + 2) * CL + c] = acc[(f.W + 1) * CL + c];
    std::memcpy(tb.row(t + 1), acc, static_cast<size_t>(tb.ld) * sizeof(double));
  }
}

// Output rows [i0, i1) of channels c0 .. c0 + cl - 1 of item n from their table; with DER also
// dV/dry and dV/drx into vy and vx (shaped like out; vx null: their sum into vy), as the rings'
// forward_task computes them.
template <Simd L, int CL, typename T, bool DER>
TS_INLINE void filter_rows(const LocalFilter& f, Table tb, T* out, T* vy, T* vx, int64_t n, int64_t c0, int cl,
                           int64_t i0, int64_t i1, Scratch& s) {
  const Frame fr{0, 0, f.W, /*mask: every row*/ -1, tb.ld, CL};
  s.vals.resize(static_cast<size_t>(kBlk * CL));
  double* vals = s.vals.data();
  Block& b = s.blk;
  GradBlock gb;
  double dvals[DER ? 2 * kBlk * CL : 1];
  for (int64_t i = i0; i < i1; ++i) {
    if (i + kAhead < f.H) prefetch_radii(f, n, c0, i + kAhead, 0, f.W);
    for (int64_t jb = 0; jb < f.W; jb += kBlk) {
      const int cnt = static_cast<int>(std::min<int64_t>(kBlk, f.W - jb));
      block_geometry<true>(f, fr, n, c0, i, jb, cnt, b);
      T* o[4];
      if constexpr (DER) {
        const bool usual = grad_geometry<true>(f, fr, i, cnt, b, gb);
        double* dyv = dvals;
        double* dxv = dvals + kBlk * CL;
        block_derivs<CL>(tb.p, b, gb, usual, 0, cnt, vals, dyv, vx ? dxv : nullptr, kCellsAhead);
        for (int c = 0; c < cl; ++c) o[c] = vy + f.at(n, c0 + c, i, jb);
        store_lanes<L, CL, T, true>(dyv, cnt, cl, o, f.sw);
        if (vx) {
          for (int c = 0; c < cl; ++c) o[c] = vx + f.at(n, c0 + c, i, jb);
          store_lanes<L, CL, T, true>(dxv, cnt, cl, o, f.sw);
        }
      } else {
        block_means<L, CL>(tb.p, b, cnt, vals, kCellsAhead);
      }
      for (int c = 0; c < cl; ++c) o[c] = out + f.at(n, c0 + c, i, jb);
      store_lanes<L, CL, T, true>(vals, cnt, cl, o, f.sw);
    }
  }
  stream_fence();
}

template <int CL, typename T>
struct BuildBand {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    if constexpr (compiled_lanes<L, CL>()) build_band<L, CL, T>(std::forward<A>(a)...);
    return true;
  }
};

template <int CL, typename T, bool DER>
struct FilterRows {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    if constexpr (compiled_lanes<L, CL>()) filter_rows<L, CL, T, DER>(std::forward<A>(a)...);
    return true;
  }
};

// The image gradient, the adjoint of filter_rows without derivatives: every box scatters
// g / area onto its 16 table cells (box_scatter), into a table gradient G of channel cells laid
// out as the table (rows 0 .. H); the adjoint of the table, a reverse SAT, then gives the image
// gradient: pixel (i, j) receives the sum of G over rows > i and cells > j.
//
// The scatter is "owner computes": a task owns a range of table rows [t0, t1) and visits every
// pixel whose box can reach them (rows within R of the range), adding only into its own rows. A
// cell's sum is then added in pixel order whatever the tasks, and the random read-modify-writes
// of a task stay in its own rows; the price is the box geometry of the overlap, computed by every
// task that reaches it.
template <Simd L, int CL, typename T>
TS_INLINE void scatter_rows(const LocalFilter& f, Table G, const T* g, int64_t n, int64_t c0, int cl, int64_t t0,
                            int64_t t1, Scratch& s) {
  const Frame fr{0, 0, f.W, /*mask: every row*/ -1, G.ld, CL};
  std::fill(G.row(t0), G.row(t1), 0.0);
  // a box of pixel row i reaches table rows i - R .. i + R + 1 (block_geometry's cells), clipped
  // to the table: R past the image's height reaches every row (and stays an int64_t)
  const double rh = std::ceil(pixel_half(f.ry.max));
  const int64_t R = rh > static_cast<double>(f.H) ? f.H + 1 : static_cast<int64_t>(rh);
  const int64_t i0 = std::max<int64_t>(0, t0 - R - 1), i1 = std::min<int64_t>(f.H, t1 + R);
  const int32_t lo = static_cast<int32_t>(t0 * G.ld), hi = static_cast<int32_t>(t1 * G.ld);
  Planes<T> gsrc;
  gsrc.cl = cl;
  gsrc.sy = f.sh;
  gsrc.sx = f.sw;
  for (int c = 0; c < cl; ++c) gsrc.p[c] = g + f.at(n, c0 + c, 0, 0);
  Block& b = s.blk;
  double gbuf[kBlk * CL] = {};  // the lanes past cl stay 0
  for (int64_t i = i0; i < i1; ++i) {
    if (i + kAhead < i1) {
      prefetch_radii(f, n, c0, i + kAhead, 0, f.W);
      prefetch_row(gsrc, i + kAhead, 0, f.W);
    }
    for (int64_t jb = 0; jb < f.W; jb += kBlk) {
      const int cnt = static_cast<int>(std::min<int64_t>(kBlk, f.W - jb));
      block_geometry<true>(f, fr, n, c0, i, jb, cnt, b);
      const T* grows[4];
      for (int c = 0; c < cl; ++c) grows[c] = gsrc.p[c] + i * f.sh + jb * f.sw;
      load_lanes<L, CL, T>(grows, cl, 0, cnt, gbuf, f.sw);
      // the cells of pixel k + kCellsAhead fetched while pixel k's are written
      for (int k = 0; k < std::min(cnt, kCellsAhead); ++k) prefetch_cells<CL, 1>(G.p, b, k, lo, hi);
      for (int k = 0; k < cnt; ++k) {
        if (k + kCellsAhead < cnt) prefetch_cells<CL, 1>(G.p, b, k + kCellsAhead, lo, hi);
        box_scatter<CL, true>(G.p, b, k, vload<CL>(gbuf + k * CL) * b.inv[k], lo, hi);
      }
    }
  }
}

// Image rows [i0, i1) of the gradient from G: acc starts as the column sums of G's rows
// > i1 (the carry) and takes row i + 1 before image row i is its suffix sums.
template <Simd L, int CL, typename T>
TS_INLINE void reverse_rows(const LocalFilter& f, Table G, const double* carry, T* gin, int64_t n, int64_t c0, int cl,
                            int64_t i0, int64_t i1, Scratch& s) {
  const int64_t ld = G.ld;
  double* acc = s.ring.resize(static_cast<size_t>(ld));
  std::copy(carry, carry + ld, acc);
  s.vals.resize(static_cast<size_t>(f.W * CL));
  double* vals = s.vals.data();
  for (int64_t i = i1 - 1; i >= i0; --i) {
    const double* Gt = G.row(i + 1);
    for (int64_t q = 0; q < ld; ++q) acc[q] += Gt[q];
    // cell k of the row at acc + (k + 1) CL (the row starts at cell -1)
    vec_t<CL> sfx = {};
    for (int64_t k = f.W; k >= 1; --k) {
      sfx += vload<CL>(acc + (k + 1) * CL);
      vstore<CL>(vals + (k - 1) * CL, sfx);
    }
    T* o[4];
    for (int c = 0; c < cl; ++c) o[c] = gin + f.at(n, c0 + c, i, 0);
    store_lanes<L, CL, T, true>(vals, static_cast<int>(f.W), cl, o, f.sw);
  }
  stream_fence();
}

template <int CL, typename T>
struct ScatterRows {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    if constexpr (compiled_lanes<L, CL>()) scatter_rows<L, CL, T>(std::forward<A>(a)...);
    return true;
  }
};

template <int CL, typename T>
struct ReverseRows {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    if constexpr (compiled_lanes<L, CL>()) reverse_rows<L, CL, T>(std::forward<A>(a)...);
    return true;
  }
};

// The lanes of a group's cells: its channel count, three taking four.
int group_lanes(int cl) { return cl == 1 ? 1 : (cl == 2 ? 2 : 4); }

// The lanes of every channel group's cells.
std::vector<int> group_lanes(const LocalFilter& f, const Groups& gr) {
  std::vector<int> lanes(static_cast<size_t>(gr.count));
  for (int64_t q = 0; q < gr.count; ++q) {
    int64_t n, c0;
    int cl;
    gr.get(f, q, n, c0, cl);
    lanes[q] = group_lanes(cl);
  }
  return lanes;
}

// Calls body(std::integral_constant<int, CL>) for the lanes of cl channels.
template <typename F>
TS_INLINE void with_lanes(int cl, F&& body) {
  if (cl == 1)
    body(std::integral_constant<int, 1>{});
  else if (cl == 2)
    body(std::integral_constant<int, 2>{});
  else
    body(std::integral_constant<int, 4>{});
}

}  // namespace

// Per-pixel boxes above these radii take the table of channel cells rather than the rings: the
// value forward, and the derivatives and the image gradient (whose rings cost more a cell). The
// rings rebuild strip + 2 R cells a row for each strip, in rings of 2 R + 2 rows rounded up to a
// power of two, so their cost jumps at R = 127 and 255; the table builds W cells a row once and
// its reads miss the caches at any R. Measured (docs/design/box_filter.md, "Where the cost still
// depends on the box"): 2048^2 x 3 float32, random radii in [0, r_max], 2 threads, both routes
// alternated in one process, rings / table in ms:
//   avx512f  value   128: 68 / 75    160: 84 / 86    192: 139 / 96   224: 94 / 85
//            grads   116: 95 / 130   126: 214 / 144  128: 155 / 103 (image gradient)
//   avx2     value   160: 84 / 102   192: 88 / 99    255: 167 / 134
//            grads   124: 99 / 114   140: 191 / 124 (image gradient; derivatives 135 / 124)
//   scalar   value   126: 145 / 180  200: 282 / 248;  grads 126: 201 / 205, 200: 368 / 184
namespace {
struct CellTableRadii {
  double value, grad;
};
constexpr CellTableRadii kCellTableRadii[] = {{192.0, 160.0}, {224.0, 126.0}, {160.0, 126.0}};  // scalar, avx2, avx512f

double cell_table_radius(const LocalFilter& f, bool grad) {
  const CellTableRadii& r = kCellTableRadii[static_cast<int>(f.level)];
  return grad ? r.grad : r.value;
}
}  // namespace

FilterRoute forward_route(const LocalFilter& f, bool derivs) {
  const bool local = local_filter_applies(f, /*forward=*/!derivs), table = table_filter_applies(f);
  if (!f.per_plane && table && std::max(f.rx.max, f.ry.max) > cell_table_radius(f, derivs))
    return FilterRoute::CellTable;
  if (local) return FilterRoute::Local;
  return table ? FilterRoute::CellTable : FilterRoute::Tables;
}

FilterRoute backward_route(const LocalFilter& f) {
  const bool local = local_filter_applies(f), table = !f.per_plane && table_filter_applies(f);
  if (table && std::max(f.rx.max, f.ry.max) > cell_table_radius(f, /*grad=*/true)) return FilterRoute::CellTable;
  if (local) return FilterRoute::Local;
  return table ? FilterRoute::CellTable : FilterRoute::Tables;
}

const char* route_name(int64_t N, int64_t C, int64_t H, int64_t W, double ry_max, double rx_max,
                       const std::string& border, bool backward) {
  LocalFilter f;
  f.N = N;
  f.C = C;
  f.H = H;
  f.W = W;
  f.ry.max = ry_max;
  f.rx.max = rx_max;
  f.border = parse_border(border, backward ? "backward_route" : "forward_route");
  f.level = kernel_level();
  switch (backward ? backward_route(f) : forward_route(f)) {
    case FilterRoute::Local: return "local";
    case FilterRoute::CellTable: return "cell table";
    default: return "tables";
  }
}

namespace {

// The lanes of f's widest channel group and the row length of its tables (cells -1 .. W + 1).
int table_lanes(const LocalFilter& f) {
  const Groups gr(f);
  return gr.shared ? group_lanes(static_cast<int>(std::min<int64_t>(f.lanes(), f.C))) : 1;
}
int64_t table_ld(const LocalFilter& f) { return ring_ld(f.W + 2, table_lanes(f)); }

}  // namespace

bool table_filter_applies(const LocalFilter& f) {
  if (f.border != Border::Zero && f.border != Border::Normalize) return false;
  if (!local_tables_enabled() || f.H == 0 || f.W == 0) return false;
  // the cells' offsets from cell 0 of row 0 are int32 (block_geometry, grad_cells)
  return static_cast<double>(f.H + 2) * static_cast<double>(table_ld(f)) <
         static_cast<double>(std::numeric_limits<int32_t>::max());
}

bool table_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out, at::Tensor* vy,
                          at::Tensor* vx) {
  const Groups gr(f);
  const int64_t ld = table_ld(f), rows = f.H + 3, bands = (f.H + kBand - 1) / kBand;
  at::Tensor tables = at::empty({gr.count, rows * ld}, x.options().dtype(at::kDouble));
  advise_huge_pages(tables);
  double* tp = tables.mutable_data_ptr<double>();
  const std::vector<int> lanes = group_lanes(f, gr);
  auto table = [&](int64_t g) { return Table{tp + g * rows * ld + ld + lanes[g], ld, lanes[g]}; };
  const Simd level = f.level;
  std::atomic<bool> finite{true};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "box_filter_table", [&] {
    const scalar_t* xp = x.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    constexpr bool der_ok = std::is_same_v<scalar_t, float> || std::is_same_v<scalar_t, double>;
    TORCH_INTERNAL_ASSERT(!vy || der_ok, "box_filter_table: derivatives need float32 or float64 input");
    scalar_t* dyp = vy ? vy->mutable_data_ptr<scalar_t>() : nullptr;
    scalar_t* dxp = vx ? vx->mutable_data_ptr<scalar_t>() : nullptr;
    // body(g, n, c0, cl, rows [r0, r1), scratch) for every band of kBand rows of every group
    auto each_band = [&](auto&& body) {
      at::parallel_for(0, gr.count * bands, 1, [&](int64_t t0, int64_t t1) {
        Scratch s;
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t g = t / bands, r0 = (t % bands) * kBand;
          int64_t n, c0;
          int cl;
          gr.get(f, g, n, c0, cl);
          with_lanes(cl, [&](auto cl_tag) { body(cl_tag, g, n, c0, cl, r0, std::min(f.H, r0 + kBand), s); });
        }
      });
    };
    // 1. every band of every group, summed from zero; rows -1 and 0 are 0
    each_band([&](auto cl_tag, int64_t g, int64_t n, int64_t c0, int cl, int64_t r0, int64_t r1, Scratch& s) {
      constexpr int CL = decltype(cl_tag)::value;
      if (r0 == 0) std::fill(table(g).row(-1), table(g).row(1), 0.0);
      dispatch<BuildBand<CL, scalar_t>>(level, f, xp, n, c0, cl, table(g), r0, r1, s);
    });
    // 2. the carry of band b: the totals of bands 0 .. b - 1 (their last rows summed in band
    // order, one group at a time), then added to its rows, all bands at once; row H + 1 last
    std::vector<double> carry(static_cast<size_t>(gr.count * bands * ld), 0.0);
    at::parallel_for(0, gr.count, 1, [&](int64_t g0, int64_t g1) {
      for (int64_t g = g0; g < g1; ++g) {
        double* cg = carry.data() + g * bands * ld;
        for (int64_t bd = 1; bd < bands; ++bd) {
          const double* last = table(g).row(bd * kBand);  // band bd - 1's last row, from zero
          for (int64_t q = 0; q < ld; ++q) cg[bd * ld + q] = cg[(bd - 1) * ld + q] + last[q];
        }
      }
    });
    at::parallel_for(0, gr.count * bands, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t t = t0; t < t1; ++t) {
        const int64_t g = t / bands, bd = t % bands;
        if (bd == 0) continue;
        const double* cb = carry.data() + t * ld;
        const int64_t r0 = bd * kBand + 1, r1 = std::min(f.H, (bd + 1) * kBand) + 1;
        for (int64_t r = r0; r < r1; ++r) {
          double* row = table(g).row(r);
          for (int64_t q = 0; q < ld; ++q) row[q] += cb[q];
        }
      }
    });
    for (int64_t g = 0; g < gr.count; ++g) {
      const Table tb = table(g);
      std::copy(tb.row(f.H), tb.row(f.H) + ld, tb.row(f.H + 1));
      // a non-finite input (or an overflow) shows in a group's total
      int64_t n, c0;
      int cl;
      gr.get(f, g, n, c0, cl);
      const double* total = tb.p + f.H * ld + f.W * tb.CL;
      for (int c = 0; c < cl; ++c)
        if (!std::isfinite(total[c])) finite = false;
    }
    if (!finite) return;
    // 3. the boxes, in the same bands of output rows
    each_band([&](auto cl_tag, int64_t g, int64_t n, int64_t c0, int cl, int64_t i0, int64_t i1, Scratch& s) {
      constexpr int CL = decltype(cl_tag)::value;
      if constexpr (der_ok)
        if (dyp) return dispatch<FilterRows<CL, scalar_t, true>>(level, f, table(g), op, dyp, dxp, n, c0, cl, i0, i1, s);
      scalar_t* none = nullptr;
      return dispatch<FilterRows<CL, scalar_t, false>>(level, f, table(g), op, none, none, n, c0, cl, i0, i1, s);
    });
  });
  return finite;
}

void table_filter_backward(const LocalFilter& f, const at::Tensor& g, at::Tensor& gin) {
  const Groups gr(f);
  const int64_t ld = table_ld(f), rows = f.H + 1, bands = (f.H + kBand - 1) / kBand;
  at::Tensor grads = at::empty({gr.count, rows * ld}, g.options().dtype(at::kDouble));
  advise_huge_pages(grads);
  double* tp = grads.mutable_data_ptr<double>();
  const std::vector<int> lanes = group_lanes(f, gr);
  // rows 0 .. H of a group's table gradient (row 0, which no pixel's gradient reads, is not written)
  auto table = [&](int64_t q) { return Table{tp + q * rows * ld + lanes[q], ld, lanes[q]}; };
  // each group's rows 1 .. H in as many slices as it takes to occupy the threads
  const int64_t threads = at::get_num_threads();
  const int64_t slices = std::max<int64_t>(1, std::min<int64_t>(f.H, (threads + gr.count - 1) / gr.count));
  const Simd level = f.level;
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "box_filter_table_backward", [&] {
    const scalar_t* gp = g.const_data_ptr<scalar_t>();
    scalar_t* op = gin.mutable_data_ptr<scalar_t>();
    // 1. the scatter, each task into the rows it owns
    at::parallel_for(0, gr.count * slices, 1, [&](int64_t t0, int64_t t1) {
      Scratch s;
      for (int64_t t = t0; t < t1; ++t) {
        const int64_t q = t / slices, sl = t % slices;
        int64_t n, c0;
        int cl;
        gr.get(f, q, n, c0, cl);
        const int64_t r0 = 1 + sl * f.H / slices, r1 = 1 + (sl + 1) * f.H / slices;
        with_lanes(cl, [&](auto cl_tag) {
          constexpr int CL = decltype(cl_tag)::value;
          dispatch<ScatterRows<CL, scalar_t>>(level, f, table(q), gp, n, c0, cl, r0, r1, s);
        });
      }
    });
    // 2. the column sums of every band's rows, then the carry of each band (the sums of the bands
    // below it, in band order): the same sums whatever the thread count
    std::vector<double> carry(static_cast<size_t>(gr.count * bands * ld), 0.0);
    std::vector<double> sums(carry.size(), 0.0);
    at::parallel_for(0, gr.count * bands, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t t = t0; t < t1; ++t) {
        const int64_t q = t / bands, bd = t % bands;
        double* cs = sums.data() + t * ld;
        for (int64_t r = std::min(f.H, (bd + 1) * kBand); r > bd * kBand; --r) {
          const double* row = table(q).row(r);
          for (int64_t k = 0; k < ld; ++k) cs[k] += row[k];
        }
      }
    });
    at::parallel_for(0, gr.count, 1, [&](int64_t q0, int64_t q1) {
      for (int64_t q = q0; q < q1; ++q) {
        double* cq = carry.data() + q * bands * ld;
        const double* sq = sums.data() + q * bands * ld;
        for (int64_t bd = bands - 2; bd >= 0; --bd)
          for (int64_t k = 0; k < ld; ++k) cq[bd * ld + k] = cq[(bd + 1) * ld + k] + sq[(bd + 1) * ld + k];
      }
    });
    // 3. every band's image rows, from the bottom up
    at::parallel_for(0, gr.count * bands, 1, [&](int64_t t0, int64_t t1) {
      Scratch s;
      for (int64_t t = t0; t < t1; ++t) {
        const int64_t q = t / bands, bd = t % bands;
        int64_t n, c0;
        int cl;
        gr.get(f, q, n, c0, cl);
        const int64_t i0 = bd * kBand, i1 = std::min(f.H, i0 + kBand);
        with_lanes(cl, [&](auto cl_tag) {
          constexpr int CL = decltype(cl_tag)::value;
          dispatch<ReverseRows<CL, scalar_t>>(level, f, table(q), carry.data() + t * ld, op, n, c0, cl, i0, i1, s);
        });
      }
    });
  });
}

}  // namespace cpu
}  // namespace torchsat
