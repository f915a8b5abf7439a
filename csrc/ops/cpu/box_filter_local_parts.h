// The parts box_filter's strip-local tables share between the forward pass
// (box_filter_local_forward.cpp) and the backward pass (box_filter_local_backward.cpp): how the
// work is cut (Plan, Groups), the box geometry of a block of pixels, the ring of table rows
// built from the border-extended image, the lane shuffles between cells and channel rows, and
// the geometry and reads of the radius derivatives. See box_filter_local.h for the method.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <type_traits>
#include <utility>
#include <vector>

#include "ops/cpu/box_common.h"
#include "ops/cpu/box_filter_local.h"
#include "ops/cpu/simd.h"

namespace torchsat {
namespace cpu {
namespace local {

constexpr double kMaxLocalRadius = 128.0;
constexpr int kBlk = 64;       // pixels whose box geometry is computed together
constexpr int64_t kAhead = 12; // input rows prefetched ahead of the table rows

// CL doubles: the channels of one table cell (CL = 1, 2 or 4).
template <int CL>
using vec_t = vec<double, CL>;
template <int CL>
TS_INLINE vec_t<CL> vload(const double* p) {
  return loadu<CL>(p);
}
template <int CL>
TS_INLINE void vstore(double* p, vec_t<CL> v) {
  storeu<CL>(p, v);
}

// How the work is cut: strips of S columns, bands of B rows, a ring of M >= 2 Ry + 2 table rows.
struct Plan {
  int64_t Rx = 0, Ry = 0, S = 0, B = 0, M = 0;
  explicit Plan(const LocalFilter& f) {
    // at least 1: r = 0 reads the box of r = 0.5, whose cells reach one column past the pixel's
    Rx = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(f.rx.max)));
    Ry = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(f.ry.max)));
    // per-pixel boxes want the ring in L2; per-plane radii (their gradients: the forward takes
    // box_filter_plane.cpp) prefer long rows
    S = f.per_plane ? 512 : std::min<int64_t>(std::max<int64_t>(128, (8 * Rx + 63) / 64 * 64), 512);
    B = std::max<int64_t>(256, 8 * (2 * Ry + 2));

    M = 1;
    while (M < 2 * Ry + 2) M *= 2;
  }
};

// Box geometry of up to kBlk pixels of a row in a task's local coordinates: the cells and weights
// of each axis (axis_cell_weights), as offsets into the ring (rows) and a table row (columns),
// and 1 / area.
struct Block {
  double wx[4][kBlk], wy[4][kBlk], inv[kBlk], rx[kBlk], ry[kBlk], cx[kBlk], Lx[kBlk], Ly[kBlk];
  int32_t ox0[kBlk], ox1[kBlk], oy[4][kBlk];
};

// Local coordinates: table column u is virtual column ox + u, ring slot (t - oy) & mask holds
// table row t (the integral of the extended image over rows < t).
struct Frame {
  int64_t ox, oy, npx, mask, ld;
  int CL;
};

//
// Clip: the frame is an image-sized table of the image itself (origin 0, every row, mask ~0), for
// the zero extensions: a box edge outside the image reads the table at the image's edge, where
// the integral of the zero-extended image stays.
template <bool Clip = false>
TS_INLINE void block_geometry(const LocalFilter& f, const Frame& fr, int64_t n, int64_t c, int64_t i, int64_t jb,
                              int cnt, Block& b) {
  for (auto [m, dst] : {std::pair<const RadiusMap*, double*>{&f.rx, b.rx}, std::pair<const RadiusMap*, double*>{&f.ry, b.ry}}) {
    const int64_t o = m->offset(n, c, i, jb), s3 = m->s3;
    // contiguous rows (the usual case) in a loop of their own, which vectorises
    if (m->f32) {
      const float* p = static_cast<const float*>(m->p) + o;
      if (s3 == 1)
        for (int k = 0; k < cnt; ++k) dst[k] = static_cast<double>(p[k]);
      else
        for (int k = 0; k < cnt; ++k) dst[k] = static_cast<double>(p[k * s3]);
    } else {
      const double* p = static_cast<const double*>(m->p) + o;
      if (s3 == 1)
        std::copy(p, p + cnt, dst);
      else
        for (int k = 0; k < cnt; ++k) dst[k] = p[k * s3];
    }
  }
  // normalize divides by the part of the box inside the image, the other borders by all of it
  // (clamps to +-inf rather than a select on the border: the loop then vectorises)
  const bool norm = f.border == Border::Normalize;
  constexpr double inf = std::numeric_limits<double>::infinity();
  const double xlo = norm ? static_cast<double>(-fr.ox) : -inf, xhi = norm ? static_cast<double>(f.W - fr.ox) : inf;
  const double ylo = norm ? static_cast<double>(-fr.oy) : -inf, yhi = norm ? static_cast<double>(f.H - fr.oy) : inf;
  const double cy = static_cast<double>(i - fr.oy) + 0.5, cx0 = static_cast<double>(jb - fr.ox) + 0.5;
  const double cxg = static_cast<double>(jb) + 0.5;  // int64 -> double does not vectorise without AVX512DQ
  const int32_t npx = static_cast<int32_t>(fr.npx), mask = static_cast<int32_t>(fr.mask);
  const int32_t ld = static_cast<int32_t>(fr.ld), CL = fr.CL;
  const double* __restrict rx = b.rx;
  const double* __restrict ry = b.ry;
  double* __restrict gcx = b.cx;
  double* __restrict gLx = b.Lx;
  double* __restrict gLy = b.Ly;
  double* __restrict inv = b.inv;
  double* __restrict wx0 = b.wx[0];
  double* __restrict wx1 = b.wx[1];
  double* __restrict wx2 = b.wx[2];
  double* __restrict wx3 = b.wx[3];
  double* __restrict wy0 = b.wy[0];
  double* __restrict wy1 = b.wy[1];
  double* __restrict wy2 = b.wy[2];
  double* __restrict wy3 = b.wy[3];
  int32_t* __restrict ox0 = b.ox0;
  int32_t* __restrict ox1 = b.ox1;
  int32_t* __restrict oy0 = b.oy[0];
  int32_t* __restrict oy1 = b.oy[1];
  int32_t* __restrict oy2 = b.oy[2];
  int32_t* __restrict oy3 = b.oy[3];
  // two loops (x, then y): one with every store does not vectorise
  for (int k = 0; k < cnt; ++k) {
    // r < 0.5 (r = 0 included) is the limit r -> 0: the pixel itself, i.e. the box of r = 0.5
    const double dx = pixel_half(rx[k]);
    const double cx = cx0 + static_cast<double>(k);
    gcx[k] = cxg + static_cast<double>(k);
    double x0 = cx - dx, x1 = cx + dx;
    gLx[k] = std::min(x1, xhi) - std::max(x0, xlo);
    if constexpr (Clip) {
      x0 = std::max(x0, 0.0);
      x1 = std::min(x1, static_cast<double>(npx));
    }
    int32_t a0, a1;
    double w0, w1, w2, w3;
    axis_cell_weights(x0, x1, npx, a0, a1, w0, w1, w2, w3);
    wx0[k] = w0;
    wx1[k] = w1;
    wx2[k] = w2;
    wx3[k] = w3;
    ox0[k] = a0 * CL;
    ox1[k] = a1 * CL;
  }
  for (int k = 0; k < cnt; ++k) {
    const double dy = pixel_half(ry[k]);
    double y0 = cy - dy, y1 = cy + dy;
    const double Ly = std::min(y1, yhi) - std::max(y0, ylo);
    gLy[k] = Ly;
    inv[k] = 1.0 / (gLx[k] * Ly);
    if constexpr (Clip) {
      y0 = std::max(y0, 0.0);
      y1 = std::min(y1, static_cast<double>(f.H));
    }
    int32_t a0, a1;
    double w0, w1, w2, w3;
    axis_cell_weights(y0, y1, Clip ? static_cast<int32_t>(f.H) : int32_t(1 << 30), a0, a1, w0, w1, w2, w3);
    wy0[k] = w0;
    wy1[k] = w1;
    wy2[k] = w2;
    wy3[k] = w3;
    oy0[k] = (a1 & mask) * ld;
    oy1[k] = ((a1 + 1) & mask) * ld;
    oy2[k] = (a0 & mask) * ld;
    oy3[k] = ((a0 + 1) & mask) * ld;
  }
}

// dst[0 .. CL) = the box mean of pixel k of a block (all CL channels). At the baseline, whose
// registers hold two doubles, in pairs of lanes: GCC assembles wider vectors and their broadcast
// weights there through the stack.
template <Simd L, int CL>
TS_INLINE void box_mean(const double* ring, const Block& b, int k, double* dst) {
  constexpr int V = (L == Simd::Scalar && CL > 2) ? 2 : CL;
  typedef vec<double, V> vv;
  const int32_t a1 = b.ox1[k], a0 = b.ox0[k];
  for (int h = 0; h < CL; h += V) {
    vv r[4];
    for (int q = 0; q < 4; ++q) {
      const double* row = ring + b.oy[q][k] + h;
      r[q] = (b.wx[0][k] * loadu<V>(row + a1) + b.wx[1][k] * loadu<V>(row + a1 + CL)) +
             (b.wx[2][k] * loadu<V>(row + a0) + b.wx[3][k] * loadu<V>(row + a0 + CL));
    }
    storeu<V>(dst + h, ((b.wy[0][k] * r[0] + b.wy[1][k] * r[1]) + (b.wy[2][k] * r[2] + b.wy[3][k] * r[3])) * b.inv[k]);
  }
}

// The adjoint of box_mean (without the 1 / area): add s * d(box integral)/d(table) to a table
// gradient of the same layout. Own: only to the rows whose offsets lie in [lo, hi) (a task that
// owns those rows of an image-sized table gradient), skipping the rows of weight 0.
template <int CL, bool Own = false>
TS_INLINE void box_scatter(double* G, const Block& b, int k, vec_t<CL> s, int32_t lo = 0, int32_t hi = 0) {
  // the geometry in locals first: the stores below may alias the block's arrays for the compiler,
  // which would otherwise reload every weight after every store
  const int32_t a1 = b.ox1[k], a0 = b.ox0[k];
  const double w0 = b.wx[0][k], w1 = b.wx[1][k], w2 = b.wx[2][k], w3 = b.wx[3][k];
  int32_t oq[4];
  double wq[4];
  for (int q = 0; q < 4; ++q) {
    oq[q] = b.oy[q][k];
    wq[q] = b.wy[q][k];
  }
  for (int q = 0; q < 4; ++q) {
    if constexpr (Own)
      if (oq[q] < lo || oq[q] >= hi || wq[q] == 0.0) continue;
    double* row = G + oq[q];
    const vec_t<CL> sq = s * wq[q];
    vstore<CL>(row + a1, vload<CL>(row + a1) + sq * w0);
    vstore<CL>(row + a1 + CL, vload<CL>(row + a1 + CL) + sq * w1);
    vstore<CL>(row + a0, vload<CL>(row + a0) + sq * w2);
    vstore<CL>(row + a0 + CL, vload<CL>(row + a0 + CL) + sq * w3);
  }
}

// Prefetch the cells box_mean reads (RW = 0) or box_scatter<CL, true> updates (RW = 1, rows with
// offsets in [lo, hi)) for pixel k: both ends of each pair of cells (a pair of 2- or 4-lane cells
// can straddle two cache lines).
template <int CL, int RW>
TS_INLINE void prefetch_cells(const double* G, const Block& b, int k, int32_t lo, int32_t hi) {
  for (int q = 0; q < 4; ++q) {
    const int32_t o = b.oy[q][k];
    if (o < lo || o >= hi) continue;
    for (const int32_t a : {b.ox1[k], b.ox0[k]}) {
      __builtin_prefetch(G + o + a, RW);
      __builtin_prefetch(G + o + a + 2 * CL - 1, RW);
    }
  }
}

// The box means of pixels 0 .. cnt - 1 of a block into vals (CL lanes each), the cells of pixel
// k + ahead prefetched before pixel k's reads (ahead 0: none).
template <Simd L, int CL>
TS_INLINE void block_means(const double* ring, const Block& b, int cnt, double* vals, int ahead) {
  constexpr int32_t all = std::numeric_limits<int32_t>::max();
  for (int k = 0; k < std::min(cnt, ahead); ++k) prefetch_cells<CL, 0>(ring, b, k, -all, all);
  for (int k = 0; k < cnt; ++k) {
    if (ahead > 0 && k + ahead < cnt) prefetch_cells<CL, 0>(ring, b, k + ahead, -all, all);
    box_mean<L, CL>(ring, b, k, vals + k * CL);
  }
}

// Fetch a row of the radius maps ahead of use (they are read in runs the prefetchers miss).
inline void prefetch_radii(const LocalFilter& f, int64_t n, int64_t c, int64_t i, int64_t j0, int64_t j1) {
  for (const RadiusMap* m : {&f.ry, &f.rx}) {
    if (m->s3 != 1 || (m == &f.rx && f.rx.p == f.ry.p)) continue;
    const int64_t size = m->f32 ? 4 : 8;
    const char* p = static_cast<const char*>(m->p) + m->offset(n, c, i, 0) * size;
    for (int64_t j = j0; j < j1; j += 64 / size) __builtin_prefetch(p + j * size);
  }
}

// A float64 buffer that starts on a cache line: with table rows of whole lines, a cell of 2 or 4
// lanes never straddles two lines (a plain vector's large blocks start 16 bytes into a page).
class LineBuf {
 public:
  double* resize(size_t n) {
    v_.resize(n + 7);
    off_ = (64 - reinterpret_cast<uintptr_t>(v_.data()) % 64) % 64 / sizeof(double);
    return data();
  }
  double* assign(size_t n, double value) {
    double* p = resize(n);
    std::fill(p, p + n, value);
    return p;
  }
  double* data() { return v_.data() + off_; }

 private:
  std::vector<double> v_;
  size_t off_ = 0;
};

// The row length of a ring of npx cells of CL lanes: table cells 0 .. npx in an odd number of
// cache lines, so that rows never sit a multiple of 4 KiB apart (all in the same L1 sets).
inline int64_t ring_ld(int64_t npx, int CL) { return (((npx + 1) * CL + 7) / 8 | 1) * 8; }

// Per-task buffers, reused from task to task of a thread.
struct Scratch {
  LineBuf ring;
  std::vector<double> ext, vals;
  std::vector<int64_t> cols;
  Block blk;
};

// The rows of the extended image a task reads: sources of up to four planes sharing radii, pixel
// (i, j) of plane c at p[c][i * sy + j * sx] (contiguous: sx = 1; channels-last: sx = C).
template <typename T>
struct Planes {
  const T* p[4];
  int cl;
  int64_t sy, sx;
};

// Whether cells of CL lanes are stored as they are in memory: channels-last with the task's cl
// planes adjacent and filling the lanes (C = CL), so that lane c of pixel k is src[0][k * CL + c].
template <int CL, typename T>
TS_INLINE bool packed_lanes(const T* const* src, int cl, int64_t sx) {
  return sx == CL && cl == CL && src[CL - 1] == src[0] + (CL - 1);
}

// dst[k * CL + c] = src[c][k] for k in [k0, k1) and the cl lanes (with four lanes, eight cells at
// a time at AVX-512, four at AVX2, in registers; plain loops at the baseline, whose two-double
// registers would take the shuffles through the stack; the other lanes of dst are left as they
// are, except that the vector loop writes zeros to lanes >= cl).
//
// sx: the pixel stride of the sources (channels-last: C). Channels-last cells whose lanes are
// the pixel's channels are converted as one run (packed_lanes); others are gathered pixel by
// pixel, each pixel's channels adjacent in memory.
template <Simd L, int CL, typename T>
TS_INLINE void load_lanes(const T* const* src, int cl, int64_t k0, int64_t k1, double* dst, int64_t sx = 1) {
  if (sx != 1) {
    if (packed_lanes<CL>(src, cl, sx)) {
      const T* s = src[0];
      for (int64_t q = k0 * CL; q < k1 * CL; ++q) dst[q] = static_cast<double>(s[q]);
      return;
    }
    for (int64_t kk = k0; kk < k1; ++kk)
      for (int c = 0; c < cl; ++c) dst[kk * CL + c] = static_cast<double>(src[c][kk * sx]);
    return;
  }
  int64_t k = k0;
  if constexpr (L != Simd::Scalar && CL == 4 && (std::is_same_v<T, float> || std::is_same_v<T, double>)) {
    if constexpr (lanes8<L>()) {
      for (; k + 8 <= k1; k += 8) {
        v8d ch[4];
        for (int c = 0; c < 4; ++c) ch[c] = c < cl ? loadu_f64<8>(src[c] + k) : v8d{};
        interleave8(ch, dst + k * 4);
      }
    } else {
      for (; k + 4 <= k1; k += 4) {
        v4d ch[4];
        for (int c = 0; c < 4; ++c) ch[c] = c < cl ? loadu_f64<4>(src[c] + k) : v4d{};
        interleave4(ch, dst + k * 4);
      }
    }
  }
  for (int c = 0; c < cl; ++c)
    for (int64_t kk = k; kk < k1; ++kk) dst[kk * CL + c] = static_cast<double>(src[c][kk]);
}

// Prefetch pixels [lo, hi) of row y of the sources (channels-last: the planes share the lines).
template <typename T>
TS_INLINE void prefetch_row(const Planes<T>& src, int64_t y, int64_t lo, int64_t hi) {
  constexpr int64_t line = 64 / static_cast<int64_t>(sizeof(T));
  if (src.sx == 1) {
    for (int c = 0; c < src.cl; ++c)
      for (int64_t m = lo; m < hi; m += line) __builtin_prefetch(src.p[c] + y * src.sy + m);
    return;
  }
  const T* a = src.p[0] + y * src.sy + lo * src.sx;
  const T* b = src.p[src.cl - 1] + y * src.sy + (hi - 1) * src.sx;
  for (const T* q = a; q <= b; q += line) __builtin_prefetch(q);
}

// Table row t = table row t - 1 + the prefix sums of extended row t - 1 (all lanes at once).
template <Simd L, int CL, typename T>
TS_INLINE void build_row(const Frame& fr, const Planes<T>& src, int64_t H, int64_t W, Border border,
                         const int64_t* cols, double* ext, double* ring, int64_t t, int64_t dir) {
  const double* prev = ring + ((t - dir - fr.oy) & fr.mask) * fr.ld;
  double* cur = ring + ((t - fr.oy) & fr.mask) * fr.ld;
  const int64_t ys = border_index(dir > 0 ? t - 1 : t, H, border);
  const int64_t npx = fr.npx;
  // The input rows are read in short runs, which the hardware prefetchers do not follow: fetch
  // the row needed kAhead rows later now.
  const int64_t yp = border_index(dir > 0 ? t - 1 + kAhead : t - kAhead, H, border);
  if (yp >= 0) {
    const int64_t lo = std::max<int64_t>(fr.ox, 0), hi = std::min<int64_t>(fr.ox + npx, W);
    prefetch_row(src, yp, lo, hi);
  }
  if (ys < 0) {
    std::copy(prev, prev + fr.ld, cur);
    return;
  }
  // inside the image the extended row is the row itself: [ua, ub) in local columns
  const int64_t ua = std::min(std::max<int64_t>(-fr.ox, 0), npx), ub = std::max(std::min(W - fr.ox, npx), ua);
  const T* rows[4];
  const int64_t sx = src.sx;
  for (int c = 0; c < src.cl; ++c) rows[c] = src.p[c] + ys * src.sy + fr.ox * sx;
  load_lanes<L, CL, T>(rows, src.cl, ua, ub, ext, sx);
  for (int c = 0; c < src.cl; ++c) {
    const T* row = src.p[c] + ys * src.sy;
    for (int64_t u = 0; u < ua; ++u) {
      const int64_t m = cols[u];
      ext[u * CL + c] = m >= 0 ? static_cast<double>(row[m * sx]) : 0.0;
    }
    for (int64_t u = ub; u < npx; ++u) {
      const int64_t m = cols[u];
      ext[u * CL + c] = m >= 0 ? static_cast<double>(row[m * sx]) : 0.0;
    }
  }
  // The prefix sum is a chain of dependent additions: two chains, over the two halves of the row,
  // run interleaved, and the second half then adds the first half's total.
  const vec_t<CL> zero = {};
  vstore<CL>(cur, zero);
  const int64_t h = npx / 2;
  const vec_t<CL> sign = zero + static_cast<double>(dir);
  vec_t<CL> a0 = zero, a1 = zero;
  for (int64_t u = 0; u < h; ++u) {
    a0 += vload<CL>(ext + u * CL);
    a1 += vload<CL>(ext + (h + u) * CL);
    vstore<CL>(cur + (u + 1) * CL, vload<CL>(prev + (u + 1) * CL) + sign * a0);
    vstore<CL>(cur + (h + u + 1) * CL, vload<CL>(prev + (h + u + 1) * CL) + sign * a1);
  }
  if (npx % 2) {
    a1 += vload<CL>(ext + (npx - 1) * CL);
    vstore<CL>(cur + npx * CL, vload<CL>(prev + npx * CL) + sign * a1);
  }
  const vec_t<CL> carry = sign * a0;
  for (int64_t u = h + 1; u <= npx; ++u) vstore<CL>(cur + u * CL, vload<CL>(cur + u * CL) + carry);
}

// out[k] = the sum of the CL lanes of cell k (in lane order), for cnt cells.
template <Simd L, int CL, typename T>
TS_INLINE void store_lane_sums(const double* vals, int cnt, T* out) {
  int k = 0;
  if constexpr (L != Simd::Scalar && CL == 4) {
    if constexpr (lanes8<L>()) {
      for (; k + 8 <= cnt; k += 8) {
        v8d ch[4];
        deinterleave8(vals + k * 4, ch);
        storeu<8>(out + k, __builtin_convertvector(((ch[0] + ch[1]) + ch[2]) + ch[3], vec<T, 8>));
      }
    } else {
      for (; k + 4 <= cnt; k += 4) {
        v4d ch[4];
        deinterleave4(vals + k * 4, ch);
        storeu<4>(out + k, __builtin_convertvector(((ch[0] + ch[1]) + ch[2]) + ch[3], vec<T, 4>));
      }
    }
  }
  for (; k < cnt; ++k) {
    double v = vals[k * CL];
    for (int c = 1; c < CL; ++c) v += vals[k * CL + c];
    out[k] = static_cast<T>(v);
  }
}

// out[c][k] = vals[k * CL + c] for the cl lanes of cnt cells (with four lanes, eight cells at a
// time at AVX-512, four at AVX2, in registers; plain loops at the baseline). NT: float32 rows bypass the caches (the output
// is written once, not read; stream_fence() before the task ends).
// os: the pixel stride of the outputs (channels-last: C), packed or gathered as in load_lanes.
template <Simd L, int CL, typename T, bool NT = false>
TS_INLINE void store_lanes(const double* vals, int cnt, int cl, T* const* out, int64_t os = 1) {
  if (os != 1) {
    if (packed_lanes<CL>(out, cl, os)) {
      T* o = out[0];
      for (int q = 0; q < cnt * CL; ++q) o[q] = static_cast<T>(vals[q]);
      return;
    }
    for (int kk = 0; kk < cnt; ++kk)
      for (int c = 0; c < cl; ++c) out[c][kk * os] = static_cast<T>(vals[kk * CL + c]);
    return;
  }
  int k = 0;
  if constexpr (L != Simd::Scalar && CL == 4 && (std::is_same_v<T, float> || std::is_same_v<T, double>)) {
    constexpr bool stream = NT && std::is_same_v<T, float>;
    if constexpr (lanes8<L>()) {
      for (; k + 8 <= cnt; k += 8) {
        v8d ch[4];
        deinterleave8(vals + k * 4, ch);
        for (int c = 0; c < cl; ++c) {
          const vec<T, 8> v = __builtin_convertvector(ch[c], vec<T, 8>);
          if constexpr (stream) stream8(out[c] + k, v);
          else storeu<8>(out[c] + k, v);
        }
      }
    } else {
      for (; k + 4 <= cnt; k += 4) {
        v4d ch[4];
        deinterleave4(vals + k * 4, ch);
        for (int c = 0; c < cl; ++c) {
          const vec<T, 4> v = __builtin_convertvector(ch[c], vec<T, 4>);
          if constexpr (stream) stream4(out[c] + k, v);
          else storeu<4>(out[c] + k, v);
        }
      }
    }
  }
  for (int c = 0; c < cl; ++c)
    for (int kk = k; kk < cnt; ++kk) out[c][kk] = static_cast<T>(vals[kk * CL + c]);
}

// True when the last cell of table row t (the sum of the task's whole window, the last row a
// task builds) is finite in the cl lanes: a non-finite input or an overflow shows there.
inline bool total_finite(const Frame& fr, const double* ring, int64_t t, int cl) {
  const double* last = ring + ((t - fr.oy) & fr.mask) * fr.ld + fr.npx * fr.CL;
  bool ok = true;
  for (int c = 0; c < cl; ++c) ok &= std::isfinite(last[c]);
  return ok;
}

// The geometry of the radius derivatives of a block. ix, iy: 1 / area A, or 0 for r = 0 (the pixel
// itself, whose radius gradient is 0); kx, ky: ix (dA/drx) / A and iy (dA/dry) / A (normalize:
// only the edges inside the image move), so that dV/drx = ix dB/drx - kx B for the box integral
// B. dx*, dy*: the derivative cells of the box edges (a box edge on a kink of the extension takes
// the one-sided derivative box_common.h's add_dG takes), set only where they may differ from the
// value's cells.
struct GradBlock {
  int32_t dx0[kBlk], dx1[kBlk], dy0[2][kBlk], dy1[2][kBlk];
  double kx[kBlk], ky[kBlk], ix[kBlk], iy[kBlk];
};

// The cell whose table difference is G'(x) at edge x (local cell a = floor(x - origin)): the
// right derivative, except the left one at x == n (zero, normalize, wrap) and, under reflect and
// symmetric, at the integers of the mirrored half periods. Branch-free; the mirror test (a
// division) is only compiled into the mirror instance.
template <bool Reflect>
TS_INLINE int32_t deriv_cell(double xg, int32_t a, double nd, double period, bool left_at_n) {
  bool left = left_at_n && xg == nd;
  if constexpr (Reflect) {
    const bool integral = xg == std::floor(xg);
    const double r = xg - period * std::floor(xg / period);
    left = left || (integral && r >= nd);
  }
  return left ? a - 1 : a;
}

// The period of a mirrored extension of n pixels: 2n (symmetric) or 2n - 2 (reflect; 2 for n = 1,
// whose extension is constant, so that either derivative cell reads the same value).
inline double mirror_period(Border b, int64_t n) {
  return b == Border::Symmetric ? 2.0 * static_cast<double>(n) : std::max(2.0, 2.0 * static_cast<double>(n) - 2.0);
}

// ix, iy, kx, ky of a block, from the global box edges (as box_common.h computes them); x, then y
// (one loop with every store does not vectorise). Returns true when no box edge lies exactly on
// the far image edge (x = W or y = H), the only kink of the borders other than reflect.
TS_INLINE bool grad_terms(const LocalFilter& f, int64_t i, int cnt, const Block& b, GradBlock& gb) {
  const bool norm = f.border == Border::Normalize;
  const double Wd = static_cast<double>(f.W), Hd = static_cast<double>(f.H);
  const double cy = static_cast<double>(i) + 0.5;
  int32_t at_n = 0;
  for (int k = 0; k < cnt; ++k) {
    const double rx = b.rx[k], dx = pixel_half(rx);
    gb.ix[k] = within_pixel(rx) ? 0.0 : b.inv[k];
    const double x0 = b.cx[k] - dx, x1 = b.cx[k] + dx;
    const double e1 = (!norm || (x1 >= 0.0 && x1 <= Wd)) ? 1.0 : 0.0;
    const double e0 = (!norm || (x0 >= 0.0 && x0 <= Wd)) ? 1.0 : 0.0;
    gb.kx[k] = gb.ix[k] * b.inv[k] * (b.Ly[k] * (e1 + e0));
    at_n |= x1 == Wd ? 1 : 0;
  }
  for (int k = 0; k < cnt; ++k) {
    const double ry = b.ry[k], dy = pixel_half(ry);
    gb.iy[k] = within_pixel(ry) ? 0.0 : b.inv[k];
    const double y0 = cy - dy, y1 = cy + dy;
    const double e1 = (!norm || (y1 >= 0.0 && y1 <= Hd)) ? 1.0 : 0.0;
    const double e0 = (!norm || (y0 >= 0.0 && y0 <= Hd)) ? 1.0 : 0.0;
    gb.ky[k] = gb.iy[k] * b.inv[k] * (b.Lx[k] * (e1 + e0));
    at_n |= y1 == Hd ? 1 : 0;
  }
  return f.border == Border::Replicate || at_n == 0;
}

// The derivative cells of a block. Returns true when every pixel's are the cells its value reads.
// Clip (block_geometry's): the table has one more cell before and after each row and one more row
// before and after (zeros before, copies of the edge after), and an edge outside the image reads
// two equal cells there: its derivative is 0, as the zero-extended image's.
template <bool Reflect, bool Clip = false>
TS_INLINE bool grad_cells(const LocalFilter& f, const Frame& fr, int64_t i, int cnt, const Block& b,
                          GradBlock& gb) {
  const bool left_at_n = !Reflect && f.border != Border::Replicate;
  const double oxd = static_cast<double>(fr.ox), oyd = static_cast<double>(fr.oy);
  const double Wd = static_cast<double>(f.W), Hd = static_cast<double>(f.H);
  const int32_t mask = static_cast<int32_t>(fr.mask), ld = static_cast<int32_t>(fr.ld), CL = fr.CL;
  const int32_t last = static_cast<int32_t>(fr.npx) - 1;
  const double px = mirror_period(f.border, f.W), py = mirror_period(f.border, f.H);
  const double cy = static_cast<double>(i) + 0.5;
  for (int k = 0; k < cnt; ++k) {
    const double dx = pixel_half(b.rx[k]);
    const double x0 = b.cx[k] - dx, x1 = b.cx[k] + dx;
    const int32_t a1 = static_cast<int32_t>(std::floor(x1 - oxd)), a0 = static_cast<int32_t>(std::floor(x0 - oxd));
    // kept inside the table row (only the r = 0 limit, whose gradient is 0, reaches its end)
    const int32_t d1 = deriv_cell<Reflect>(x1, a1, Wd, px, left_at_n), d0 = deriv_cell<Reflect>(x0, a0, Wd, px, left_at_n);
    constexpr int32_t first = Clip ? -1 : 0;
    const int32_t end = Clip ? last + 1 : last;
    gb.dx1[k] = std::min(std::max(d1, first), end) * CL;
    gb.dx0[k] = std::min(std::max(d0, first), end) * CL;
  }
  for (int k = 0; k < cnt; ++k) {
    const double dy = pixel_half(b.ry[k]);
    const double y0 = cy - dy, y1 = cy + dy;
    const int32_t a1 = static_cast<int32_t>(std::floor(y1 - oyd)), a0 = static_cast<int32_t>(std::floor(y0 - oyd));
    int32_t r1 = deriv_cell<Reflect>(y1, a1, Hd, py, left_at_n), r0 = deriv_cell<Reflect>(y0, a0, Hd, py, left_at_n);
    if constexpr (Clip) {
      const int32_t h = static_cast<int32_t>(f.H);
      r1 = std::min(std::max(r1, -1), h);
      r0 = std::min(std::max(r0, -1), h);
    }
    gb.dy1[0][k] = (r1 & mask) * ld;
    gb.dy1[1][k] = ((r1 + 1) & mask) * ld;
    gb.dy0[0][k] = (r0 & mask) * ld;
    gb.dy0[1][k] = ((r0 + 1) & mask) * ld;
  }
  int32_t odd = 0;
  for (int k = 0; k < cnt; ++k)
    odd |= (gb.dx1[k] ^ b.ox1[k]) | (gb.dx0[k] ^ b.ox0[k]) | (gb.dy1[0][k] ^ b.oy[0][k]) | (gb.dy0[0][k] ^ b.oy[2][k]);
  return odd == 0;
}

// grad_terms, and grad_cells where a kink is possible. Returns true when every pixel's derivative
// cells are the cells its value reads.
template <bool Clip = false>
TS_INLINE bool grad_geometry(const LocalFilter& f, const Frame& fr, int64_t i, int cnt, const Block& b,
                             GradBlock& gb) {
  const bool plain = grad_terms(f, i, cnt, b, gb);
  if constexpr (Clip) {  // the zero extensions: kinks at the image's edges, none outside it
    const double Wd = static_cast<double>(f.W), Hd = static_cast<double>(f.H), cy = static_cast<double>(i) + 0.5;
    int32_t out = 0;
    for (int k = 0; k < cnt; ++k) {
      const double dx = pixel_half(b.rx[k]), dy = pixel_half(b.ry[k]);
      out |= (b.cx[k] - dx < 0.0) | (b.cx[k] + dx > Wd) | (cy - dy < 0.0) | (cy + dy > Hd);
    }
    return (plain && out == 0) || grad_cells<false, true>(f, fr, i, cnt, b, gb);
  }
  if (f.border == Border::Reflect || f.border == Border::Symmetric) return grad_cells<true>(f, fr, i, cnt, b, gb);
  return plain || grad_cells<false>(f, fr, i, cnt, b, gb);
}

// The box integral B of pixel k (all lanes) and the sums px, py of its table derivatives at the
// box edges along x and y (their weights included): dB/drx and dB/dry. Usual: the derivative
// cells are the value's (grad_geometry's test).
template <int CL, bool Usual>
TS_INLINE void box_derivs(const double* ring, const Block& b, const GradBlock& gb, int k, vec_t<CL>& B,
                          vec_t<CL>& px, vec_t<CL>& py) {
  vec_t<CL> r[4];
  px = vec_t<CL>{};
  const int32_t a1 = b.ox1[k], a0 = b.ox0[k];
  if constexpr (Usual) {
    for (int q = 0; q < 4; ++q) {
      const double* row = ring + b.oy[q][k];
      const vec_t<CL> c0 = vload<CL>(row + a1), c1 = vload<CL>(row + a1 + CL);
      const vec_t<CL> c2 = vload<CL>(row + a0), c3 = vload<CL>(row + a0 + CL);
      r[q] = (b.wx[0][k] * c0 + b.wx[1][k] * c1) + (b.wx[2][k] * c2 + b.wx[3][k] * c3);
      px += b.wy[q][k] * ((c1 - c0) + (c3 - c2));
    }
    py = (r[1] - r[0]) + (r[3] - r[2]);
  } else {
    const int32_t d1 = gb.dx1[k], d0 = gb.dx0[k];
    auto xsum = [&](const double* row) TS_INLINE_LAMBDA {
      return (b.wx[0][k] * vload<CL>(row + a1) + b.wx[1][k] * vload<CL>(row + a1 + CL)) +
             (b.wx[2][k] * vload<CL>(row + a0) + b.wx[3][k] * vload<CL>(row + a0 + CL));
    };
    for (int q = 0; q < 4; ++q) {
      const double* row = ring + b.oy[q][k];
      r[q] = xsum(row);
      px += b.wy[q][k] * ((vload<CL>(row + d1 + CL) - vload<CL>(row + d1)) +
                          (vload<CL>(row + d0 + CL) - vload<CL>(row + d0)));
    }
    py = (xsum(ring + gb.dy1[1][k]) - xsum(ring + gb.dy1[0][k])) +
         (xsum(ring + gb.dy0[1][k]) - xsum(ring + gb.dy0[0][k]));
  }
  B = (b.wy[0][k] * r[0] + b.wy[1][k] * r[1]) + (b.wy[2][k] * r[2] + b.wy[3][k] * r[3]);
}

// For pixels k0 .. k1 - 1 of a block: the box means V (unless V is null) and dV/dry, dV/drx into
// lane arrays, or with vx null dV/dry + dV/drx into vy. dV/dr = (dB/dr - V dA/dr) / A, and 0 on an axis whose radius
// is 0 (the cells read there are finite: products with 0 suffice).
template <int CL>
TS_INLINE void block_derivs(const double* ring, const Block& b, const GradBlock& gb, bool usual, int k0, int k1,
                            double* V, double* vy, double* vx, int ahead = 0) {
  auto finish = [&](int k, vec_t<CL> B, vec_t<CL> px, vec_t<CL> py) TS_INLINE_LAMBDA {
    if (V) vstore<CL>(V + k * CL, B * b.inv[k]);
    if (vx) {
      vstore<CL>(vy + k * CL, py * gb.iy[k] - B * gb.ky[k]);
      vstore<CL>(vx + k * CL, px * gb.ix[k] - B * gb.kx[k]);
    } else {
      vstore<CL>(vy + k * CL, (py * gb.iy[k] + px * gb.ix[k]) - B * (gb.kx[k] + gb.ky[k]));
    }
  };
  // Two loops rather than a test per pixel: with one, GCC shares the value reads of both variants
  // and keeps all 16 cells on the stack across the branch.
  constexpr int32_t all = std::numeric_limits<int32_t>::max();
  for (int k = k0; k < std::min(k1, k0 + ahead); ++k) prefetch_cells<CL, 0>(ring, b, k, -all, all);
  if (usual) {
    for (int k = k0; k < k1; ++k) {
      if (ahead > 0 && k + ahead < k1) prefetch_cells<CL, 0>(ring, b, k + ahead, -all, all);
      vec_t<CL> B, px, py;
      box_derivs<CL, true>(ring, b, gb, k, B, px, py);
      finish(k, B, px, py);
    }
    return;
  }
  for (int k = k0; k < k1; ++k) {
    if (ahead > 0 && k + ahead < k1) prefetch_cells<CL, 0>(ring, b, k + ahead, -all, all);
    vec_t<CL> B, px, py;
    box_derivs<CL, false>(ring, b, gb, k, B, px, py);
    finish(k, B, px, py);
  }
}


// Channel groups: radii shared by the channels give chunks of up to f.lanes() channels per task.
struct Groups {
  int64_t count = 0, per_item = 0;
  bool shared = false;
  Groups(const LocalFilter& f) {
    shared = f.ry.s1 == 0 && f.rx.s1 == 0;
    per_item = shared ? (f.C + f.lanes() - 1) / f.lanes() : f.C;
    count = f.N * per_item;
  }
  // item n, first channel c0 and channel count cl of group g
  void get(const LocalFilter& f, int64_t g, int64_t& n, int64_t& c0, int& cl) const {
    n = g / per_item;
    const int64_t k = g % per_item;
    c0 = shared ? f.lanes() * k : k;
    cl = shared ? static_cast<int>(std::min<int64_t>(f.lanes(), f.C - c0)) : 1;
  }
};

// Whether a task body of CL lanes is compiled for level L: 4-lane cells only above the scalar
// level, which takes two channels a task (LocalFilter::lanes()).
template <Simd L, int CL>
constexpr bool compiled_lanes() {
  return CL < 4 || L != Simd::Scalar;
}


}  // namespace local
}  // namespace cpu
}  // namespace torchsat
