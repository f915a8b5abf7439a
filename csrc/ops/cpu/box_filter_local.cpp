// box_filter with strip-local summed-area tables: see box_filter_local.h.
#include "ops/cpu/box_filter_local.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <type_traits>
#include <utility>
#include <vector>

#include "ops/cpu/box_common.h"
#include "ops/cpu/clones.h"

namespace torchsat {
namespace cpu {

namespace {

constexpr double kMaxLocalRadius = 128.0;
constexpr int kBlk = 64;       // pixels whose box geometry is computed together
constexpr int64_t kAhead = 12; // input rows prefetched ahead of the table rows

typedef float v8f_t __attribute__((vector_size(32)));

// CL doubles: the channels of one table cell (CL = 1, 2 or 4).
template <int CL>
struct Lanes {
  typedef double v __attribute__((vector_size(8 * CL)));
  typedef double vu __attribute__((vector_size(8 * CL), aligned(8), may_alias));
};
template <int CL>
using vec_t = typename Lanes<CL>::v;
template <int CL>
TS_INLINE vec_t<CL> vload(const double* p) {
  return *reinterpret_cast<const typename Lanes<CL>::vu*>(p);
}
template <int CL>
TS_INLINE void vstore(double* p, vec_t<CL> v) {
  *reinterpret_cast<typename Lanes<CL>::vu*>(p) = v;
}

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
    case Border::Reflect: {
      int64_t r = m % (2 * n);
      if (r < 0) r += 2 * n;
      return r < n ? r : 2 * n - 1 - r;
    }
  }
  return -1;
}

// How the work is cut: strips of S columns, bands of B rows, a ring of M >= 2 Ry + 2 table rows.
struct Plan {
  int64_t Rx = 0, Ry = 0, S = 0, B = 0, M = 0;
  explicit Plan(const LocalFilter& f) {
    // at least 1: r = 0 reads the box of r = 0.5, whose cells reach one column past the pixel's
    // (the per-plane path shifts one set of cells along the strip, so it cannot clamp them)
    Rx = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(f.rx.max)));
    Ry = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(f.ry.max)));
    // per-pixel boxes want the ring in L2; the row-combined pass of per-plane radii streams
    // through it and prefers long rows (measured: 512 vs 128 columns, 9.5 vs 10.7 ms at r = 7.5)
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

TS_INLINE void block_geometry(const LocalFilter& f, const Frame& fr, int64_t n, int64_t c, int64_t i, int64_t jb,
                              int cnt, Block& b) {
  for (auto [m, dst] : {std::pair<const RadiusMap*, double*>{&f.rx, b.rx}, std::pair<const RadiusMap*, double*>{&f.ry, b.ry}}) {
    const int64_t o = m->offset(n, c, i, jb), s3 = m->s3;
    if (m->f32) {
      const float* p = static_cast<const float*>(m->p) + o;
      for (int k = 0; k < cnt; ++k) dst[k] = static_cast<double>(p[k * s3]);
    } else {
      const double* p = static_cast<const double*>(m->p) + o;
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
    // r = 0 is the limit r -> 0: the pixel itself, i.e. the box of r = 0.5
    const double dx = rx[k] > 0.0 ? rx[k] : 0.5;
    const double cx = cx0 + static_cast<double>(k);
    gcx[k] = cxg + static_cast<double>(k);
    const double x0 = cx - dx, x1 = cx + dx;
    gLx[k] = std::min(x1, xhi) - std::max(x0, xlo);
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
    const double dy = ry[k] > 0.0 ? ry[k] : 0.5;
    const double y0 = cy - dy, y1 = cy + dy;
    const double Ly = std::min(y1, yhi) - std::max(y0, ylo);
    gLy[k] = Ly;
    inv[k] = 1.0 / (gLx[k] * Ly);
    int32_t a0, a1;
    double w0, w1, w2, w3;
    axis_cell_weights(y0, y1, int32_t(1 << 30), a0, a1, w0, w1, w2, w3);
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

// The box integral of pixel k of a block (all CL channels).
template <int CL>
TS_INLINE vec_t<CL> box_read(const double* ring, const Block& b, int k) {
  vec_t<CL> r[4];
  const int32_t a1 = b.ox1[k], a0 = b.ox0[k];
  for (int q = 0; q < 4; ++q) {
    const double* row = ring + b.oy[q][k];
    r[q] = (b.wx[0][k] * vload<CL>(row + a1) + b.wx[1][k] * vload<CL>(row + a1 + CL)) +
           (b.wx[2][k] * vload<CL>(row + a0) + b.wx[3][k] * vload<CL>(row + a0 + CL));
  }
  return (b.wy[0][k] * r[0] + b.wy[1][k] * r[1]) + (b.wy[2][k] * r[2] + b.wy[3][k] * r[3]);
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
  std::vector<double> row, inv_x;  // per-plane radii: the row-combined table row, 1 / Lx per cell
  std::vector<int64_t> cols;
  Block blk;
};

// The rows of the extended image a task reads: sources of up to four planes sharing radii.
template <typename T>
struct Planes {
  const T* p[4];
  int cl;
};

// dst[k * CL + c] = src[c][k] for k in [k0, k1) and the cl lanes (eight cells at a time in
// registers for float32 and four lanes; the other lanes of dst are left as they are).
template <int CL, typename T>
TS_INLINE void load_lanes(const T* const* src, int cl, int64_t k0, int64_t k1, double* dst) {
  int64_t k = k0;
  if constexpr (CL == 4 && std::is_same_v<T, float>) {
    typedef double v8d __attribute__((vector_size(64)));
    typedef double v8du __attribute__((vector_size(64), aligned(8), may_alias));
    typedef float v8fu __attribute__((vector_size(32), aligned(4), may_alias));
    typedef int64_t v8i __attribute__((vector_size(64)));
    const v8d z = {};
    for (; k + 8 <= k1; k += 8) {
      v8d ch[4];
      for (int c = 0; c < 4; ++c)
        ch[c] = c < cl ? __builtin_convertvector(*reinterpret_cast<const v8fu*>(src[c] + k), v8d) : z;
      const v8i lo = {0, 8, 1, 9, 2, 10, 3, 11}, hi = {4, 12, 5, 13, 6, 14, 7, 15};
      const v8i c01 = {0, 1, 8, 9, 2, 3, 10, 11}, c23 = {4, 5, 12, 13, 6, 7, 14, 15};
      const v8d ab0 = __builtin_shuffle(ch[0], ch[1], lo), ab1 = __builtin_shuffle(ch[0], ch[1], hi);
      const v8d cd0 = __builtin_shuffle(ch[2], ch[3], lo), cd1 = __builtin_shuffle(ch[2], ch[3], hi);
      v8du* e = reinterpret_cast<v8du*>(dst + k * 4);
      e[0] = __builtin_shuffle(ab0, cd0, c01);
      e[1] = __builtin_shuffle(ab0, cd0, c23);
      e[2] = __builtin_shuffle(ab1, cd1, c01);
      e[3] = __builtin_shuffle(ab1, cd1, c23);
    }
  }
  for (int c = 0; c < cl; ++c)
    for (int64_t kk = k; kk < k1; ++kk) dst[kk * CL + c] = static_cast<double>(src[c][kk]);
}

// Table row t = table row t - 1 + the prefix sums of extended row t - 1 (all lanes at once).
template <int CL, typename T>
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
    for (int c = 0; c < src.cl; ++c)
      for (int64_t m = lo; m < hi; m += 64 / static_cast<int64_t>(sizeof(T)))
        __builtin_prefetch(src.p[c] + yp * W + m);
  }
  if (ys < 0) {
    std::copy(prev, prev + fr.ld, cur);
    return;
  }
  // inside the image the extended row is the row itself: [ua, ub) in local columns
  const int64_t ua = std::min(std::max<int64_t>(-fr.ox, 0), npx), ub = std::max(std::min(W - fr.ox, npx), ua);
  const T* rows[4];
  for (int c = 0; c < src.cl; ++c) rows[c] = src.p[c] + ys * W + fr.ox;
  load_lanes<CL, T>(rows, src.cl, ua, ub, ext);
  for (int c = 0; c < src.cl; ++c) {
    const T* row = src.p[c] + ys * W;
    for (int64_t u = 0; u < ua; ++u) {
      const int64_t m = cols[u];
      ext[u * CL + c] = m >= 0 ? static_cast<double>(row[m]) : 0.0;
    }
    for (int64_t u = ub; u < npx; ++u) {
      const int64_t m = cols[u];
      ext[u * CL + c] = m >= 0 ? static_cast<double>(row[m]) : 0.0;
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

typedef double v8d_t __attribute__((vector_size(64)));

// ch[c][m] = vals[m * 4 + c]: the four lanes of eight cells, de-interleaved in registers.
TS_INLINE void deinterleave8(const double* vals, v8d_t ch[4]) {
  typedef double v8du __attribute__((vector_size(64), aligned(8), may_alias));
  typedef int64_t v8i __attribute__((vector_size(64)));
  const v8i ev = {0, 4, 8, 12, 2, 6, 10, 14}, od = {1, 5, 9, 13, 3, 7, 11, 15};
  const v8i lo = {0, 1, 2, 3, 8, 9, 10, 11}, hi = {4, 5, 6, 7, 12, 13, 14, 15};
  const v8du* p = reinterpret_cast<const v8du*>(vals);
  const v8d_t q0 = p[0], q1 = p[1], q2 = p[2], q3 = p[3];  // cells 0..1, 2..3, ...
  // lanes 0/2 and 1/3 of cells 0..3, then of 4..7
  const v8d_t e01 = __builtin_shuffle(q0, q1, ev), o01 = __builtin_shuffle(q0, q1, od);
  const v8d_t e23 = __builtin_shuffle(q2, q3, ev), o23 = __builtin_shuffle(q2, q3, od);
  ch[0] = __builtin_shuffle(e01, e23, lo);
  ch[2] = __builtin_shuffle(e01, e23, hi);
  ch[1] = __builtin_shuffle(o01, o23, lo);
  ch[3] = __builtin_shuffle(o01, o23, hi);
}

// out[k] = the sum of the CL lanes of cell k (in lane order), for cnt cells.
template <int CL, typename T>
TS_INLINE void store_lane_sums(const double* vals, int cnt, T* out) {
  int k = 0;
  if constexpr (CL == 4) {
    for (; k + 8 <= cnt; k += 8) {
      v8d_t ch[4];
      deinterleave8(vals + k * 4, ch);
      const v8d_t sum = ((ch[0] + ch[1]) + ch[2]) + ch[3];
      for (int m = 0; m < 8; ++m) out[k + m] = static_cast<T>(sum[m]);
    }
  }
  for (; k < cnt; ++k) {
    double v = vals[k * CL];
    for (int c = 1; c < CL; ++c) v += vals[k * CL + c];
    out[k] = static_cast<T>(v);
  }
}

// out[c][k] = vals[k * CL + c] for the cl lanes of cnt cells (eight at a time in registers for
// float32 and four lanes).
template <int CL, typename T, bool NT = false>
TS_INLINE void store_lanes(const double* vals, int cnt, int cl, T* const* out) {
  int k = 0;
  if constexpr (CL == 4 && std::is_same_v<T, float>) {
    typedef float v8fu __attribute__((vector_size(32), aligned(4), may_alias));
    for (; k + 8 <= cnt; k += 8) {
      v8d_t ch[4];
      deinterleave8(vals + k * 4, ch);
      for (int c = 0; c < cl; ++c) {
        const v8f_t v = __builtin_convertvector(ch[c], v8f_t);
        // aligned rows (the usual case) bypass the caches: the output is written once, not read
        if (NT && (reinterpret_cast<uintptr_t>(out[c] + k) & 15) == 0) {
          __m128 h[2];
          std::memcpy(h, &v, sizeof(v));
          _mm_stream_ps(out[c] + k, h[0]);
          _mm_stream_ps(out[c] + k + 4, h[1]);
        } else
          *reinterpret_cast<v8fu*>(out[c] + k) = v;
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
// right derivative, except the left one at x == n (zero, normalize, wrap) and, under reflect, at
// the integers of the mirrored half periods. Branch-free; the reflect test (a division) is only
// compiled into the reflect instance.
template <bool Reflect>
TS_INLINE int32_t deriv_cell(double xg, int32_t a, double nd, bool left_at_n) {
  bool left = left_at_n && xg == nd;
  if constexpr (Reflect) {
    const bool integral = xg == std::floor(xg);
    const double r = xg - 2.0 * nd * std::floor(xg / (2.0 * nd));
    left = left || (integral && r >= nd);
  }
  return left ? a - 1 : a;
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
    const double rx = b.rx[k], dx = rx > 0.0 ? rx : 0.5;
    gb.ix[k] = rx > 0.0 ? b.inv[k] : 0.0;
    const double x0 = b.cx[k] - dx, x1 = b.cx[k] + dx;
    const double e1 = (!norm || (x1 >= 0.0 && x1 <= Wd)) ? 1.0 : 0.0;
    const double e0 = (!norm || (x0 >= 0.0 && x0 <= Wd)) ? 1.0 : 0.0;
    gb.kx[k] = gb.ix[k] * b.inv[k] * (b.Ly[k] * (e1 + e0));
    at_n |= x1 == Wd ? 1 : 0;
  }
  for (int k = 0; k < cnt; ++k) {
    const double ry = b.ry[k], dy = ry > 0.0 ? ry : 0.5;
    gb.iy[k] = ry > 0.0 ? b.inv[k] : 0.0;
    const double y0 = cy - dy, y1 = cy + dy;
    const double e1 = (!norm || (y1 >= 0.0 && y1 <= Hd)) ? 1.0 : 0.0;
    const double e0 = (!norm || (y0 >= 0.0 && y0 <= Hd)) ? 1.0 : 0.0;
    gb.ky[k] = gb.iy[k] * b.inv[k] * (b.Lx[k] * (e1 + e0));
    at_n |= y1 == Hd ? 1 : 0;
  }
  return f.border == Border::Replicate || at_n == 0;
}

// The derivative cells of a block. Returns true when every pixel's are the cells its value reads.
template <bool Reflect>
TS_INLINE bool grad_cells(const LocalFilter& f, const Frame& fr, int64_t i, int cnt, const Block& b,
                          GradBlock& gb) {
  const bool left_at_n = !Reflect && f.border != Border::Replicate;
  const double oxd = static_cast<double>(fr.ox), oyd = static_cast<double>(fr.oy);
  const double Wd = static_cast<double>(f.W), Hd = static_cast<double>(f.H);
  const int32_t mask = static_cast<int32_t>(fr.mask), ld = static_cast<int32_t>(fr.ld), CL = fr.CL;
  const int32_t last = static_cast<int32_t>(fr.npx) - 1;
  const double cy = static_cast<double>(i) + 0.5;
  for (int k = 0; k < cnt; ++k) {
    const double dx = b.rx[k] > 0.0 ? b.rx[k] : 0.5;
    const double x0 = b.cx[k] - dx, x1 = b.cx[k] + dx;
    const int32_t a1 = static_cast<int32_t>(std::floor(x1 - oxd)), a0 = static_cast<int32_t>(std::floor(x0 - oxd));
    // kept inside the table row (only the r = 0 limit, whose gradient is 0, reaches its end)
    const int32_t d1 = deriv_cell<Reflect>(x1, a1, Wd, left_at_n), d0 = deriv_cell<Reflect>(x0, a0, Wd, left_at_n);
    gb.dx1[k] = std::min(std::max(d1, 0), last) * CL;
    gb.dx0[k] = std::min(std::max(d0, 0), last) * CL;
  }
  for (int k = 0; k < cnt; ++k) {
    const double dy = b.ry[k] > 0.0 ? b.ry[k] : 0.5;
    const double y0 = cy - dy, y1 = cy + dy;
    const int32_t a1 = static_cast<int32_t>(std::floor(y1 - oyd)), a0 = static_cast<int32_t>(std::floor(y0 - oyd));
    const int32_t r1 = deriv_cell<Reflect>(y1, a1, Hd, left_at_n), r0 = deriv_cell<Reflect>(y0, a0, Hd, left_at_n);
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
TS_INLINE bool grad_geometry(const LocalFilter& f, const Frame& fr, int64_t i, int cnt, const Block& b,
                             GradBlock& gb) {
  const bool plain = grad_terms(f, i, cnt, b, gb);
  if (f.border == Border::Reflect) return grad_cells<true>(f, fr, i, cnt, b, gb);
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
                            double* V, double* vy, double* vx) {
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
  if (usual) {
    for (int k = k0; k < k1; ++k) {
      vec_t<CL> B, px, py;
      box_derivs<CL, true>(ring, b, gb, k, B, px, py);
      finish(k, B, px, py);
    }
    return;
  }
  for (int k = k0; k < k1; ++k) {
    vec_t<CL> B, px, py;
    box_derivs<CL, false>(ring, b, gb, k, B, px, py);
    finish(k, B, px, py);
  }
}

// One forward task: channels c0 .. c0 + cl - 1 of item n, columns [j0, j1), rows [i0, i1); with
// DER also dV/dry and dV/drx into vy and vx (shaped like out; with vx null, dV/dry + dV/drx into
// vy, the derivative for one radius on both axes). Returns false when the task's table
// total is not finite.
template <int CL, typename T, bool DER>
TS_INLINE bool forward_task(const LocalFilter& f, const Plan& pl, const T* x, T* out, T* vy, T* vx, int64_t n,
                            int64_t c0, int cl, int64_t j0, int64_t j1, int64_t i0, int64_t i1, Scratch& s) {
  const int64_t H = f.H, W = f.W, C = f.C;
  Frame fr;
  fr.ox = j0 - pl.Rx;
  fr.oy = i0 - pl.Ry;
  fr.npx = (j1 - j0) + 2 * pl.Rx;
  fr.mask = pl.M - 1;
  fr.ld = ring_ld(fr.npx, CL);
  fr.CL = CL;
  double* ring = s.ring.resize(static_cast<size_t>(pl.M * fr.ld));
  s.ext.assign(static_cast<size_t>(fr.npx * CL), 0.0);
  s.vals.resize(static_cast<size_t>(kBlk * CL));
  s.cols.resize(static_cast<size_t>(fr.npx));
  for (int64_t u = 0; u < fr.npx; ++u) s.cols[u] = border_index(fr.ox + u, W, f.border);
  Planes<T> src;
  src.cl = cl;
  for (int c = 0; c < cl; ++c) src.p[c] = x + (n * C + c0 + c) * H * W;
  std::fill(ring, ring + fr.ld, 0.0);  // table row oy: the origin
  int64_t built = fr.oy;
  auto build_to = [&](int64_t t) TS_INLINE_LAMBDA {
    for (; built < t; ++built)
      build_row<CL, T>(fr, src, H, W, f.border, s.cols.data(), s.ext.data(), ring, built + 1, 1);
  };
  Block& b = s.blk;
  double* vals = s.vals.data();
  GradBlock gb;
  double dvals[DER ? 2 * kBlk * CL : 1];
  if (f.per_plane && !DER) {
    // Radii constant over the planes: one set of x-cells and weights for the strip (column jj
    // reads the cells of column j0 shifted by jj), one set of y-cells and weights per row. Each
    // row first combines its four table rows, R = sum_q wy_q T_q, then every pixel reads four
    // cells of R: contiguous vector loops over (cell, lane).
    const double rx = f.rx(n, c0, 0, 0), ry = f.ry(n, c0, 0, 0);
    const double dx = rx > 0.0 ? rx : 0.5, dy = ry > 0.0 ? ry : 0.5;
    const bool norm = f.border == Border::Normalize;
    const double x0 = static_cast<double>(j0 - fr.ox) + 0.5 - dx, x1 = static_cast<double>(j0 - fr.ox) + 0.5 + dx;
    int32_t a0, a1;
    double wx[4];
    axis_cell_weights(x0, x1, static_cast<int32_t>(fr.npx), a0, a1, wx[0], wx[1], wx[2], wx[3]);
    const int64_t S = j1 - j0, A0 = a0 * CL, A1 = a1 * CL;
    s.inv_x.resize(static_cast<size_t>(S * CL));
    s.row.resize(static_cast<size_t>(fr.ld));
    double* il = s.inv_x.data();  // 1 / Lx per (column, lane)
    double* R = s.row.data();
    for (int64_t jj = 0; jj < S; ++jj) {
      const double lx = norm ? std::min(x1 + static_cast<double>(jj), static_cast<double>(W - fr.ox)) -
                                   std::max(x0 + static_cast<double>(jj), static_cast<double>(-fr.ox))
                             : x1 - x0;
      for (int c = 0; c < CL; ++c) il[jj * CL + c] = 1.0 / lx;
    }
    for (int64_t i = i0; i < i1; ++i) {
      build_to(i + pl.Ry + 1);
      const double y0 = static_cast<double>(i - fr.oy) + 0.5 - dy, y1 = static_cast<double>(i - fr.oy) + 0.5 + dy;
      const double ly = norm ? std::min(y1, static_cast<double>(H - fr.oy)) - std::max(y0, static_cast<double>(-fr.oy))
                             : y1 - y0;
      int32_t b0, b1;
      double wy[4];
      axis_cell_weights(y0, y1, int32_t(1 << 30), b0, b1, wy[0], wy[1], wy[2], wy[3]);
      const double* T0 = ring + (b1 & fr.mask) * fr.ld;
      const double* T1 = ring + ((b1 + 1) & fr.mask) * fr.ld;
      const double* T2 = ring + (b0 & fr.mask) * fr.ld;
      const double* T3 = ring + ((b0 + 1) & fr.mask) * fr.ld;
      const double iy = 1.0 / ly;
      // boxes with integer edges (r = k + 1/2) give weights 1, 0, -1, 0: two rows, two cells
      if (wy[1] == 0.0 && wy[3] == 0.0)
        for (int64_t q = 0; q < fr.ld; ++q) R[q] = (wy[0] * T0[q] + wy[2] * T2[q]) * iy;
      else
        for (int64_t q = 0; q < fr.ld; ++q)
          R[q] = ((wy[0] * T0[q] + wy[1] * T1[q]) + (wy[2] * T2[q] + wy[3] * T3[q])) * iy;
      for (int64_t jb = 0; jb < S; jb += kBlk) {
        const int cnt = static_cast<int>(std::min<int64_t>(kBlk, S - jb));
        const double* Ra = R + jb * CL;
        const double* ib = il + jb * CL;
        if (wx[1] == 0.0 && wx[3] == 0.0)
          for (int64_t q = 0; q < cnt * CL; ++q) vals[q] = (wx[0] * Ra[A1 + q] + wx[2] * Ra[A0 + q]) * ib[q];
        else
          for (int64_t q = 0; q < cnt * CL; ++q)
            vals[q] = ((wx[0] * Ra[A1 + q] + wx[1] * Ra[A1 + CL + q]) + (wx[2] * Ra[A0 + q] + wx[3] * Ra[A0 + CL + q])) *
                      ib[q];
        T* o[4];
        for (int c = 0; c < cl; ++c) o[c] = out + ((n * C + c0 + c) * H + i) * W + j0 + jb;
        store_lanes<CL, T, true>(vals, cnt, cl, o);
      }
    }
    i0 = i1;  // done: skip the per-pixel loop below
  }
  for (int64_t i = i0; i < i1; ++i) {
    build_to(i + pl.Ry + 1);  // the rows boxes of row i read: i - Ry .. i + Ry + 1
    if (i + kAhead < H) prefetch_radii(f, n, c0, i + kAhead, j0, j1);
    for (int64_t jb = j0; jb < j1; jb += kBlk) {
      const int cnt = static_cast<int>(std::min<int64_t>(kBlk, j1 - jb));
      block_geometry(f, fr, n, c0, i, jb, cnt, b);
      T* o[4];
      if constexpr (DER) {
        const bool usual = grad_geometry(f, fr, i, cnt, b, gb);
        double* dyv = dvals;
        double* dxv = dvals + kBlk * CL;
        block_derivs<CL>(ring, b, gb, usual, 0, cnt, vals, dyv, vx ? dxv : nullptr);
        for (int c = 0; c < cl; ++c) o[c] = vy + ((n * C + c0 + c) * H + i) * W + jb;
        store_lanes<CL, T, true>(dyv, cnt, cl, o);
        if (vx) {
          for (int c = 0; c < cl; ++c) o[c] = vx + ((n * C + c0 + c) * H + i) * W + jb;
          store_lanes<CL, T, true>(dxv, cnt, cl, o);
        }
      } else {
        for (int k = 0; k < cnt; ++k) vstore<CL>(vals + k * CL, box_read<CL>(ring, b, k) * b.inv[k]);
      }
      for (int c = 0; c < cl; ++c) o[c] = out + ((n * C + c0 + c) * H + i) * W + jb;
      store_lanes<CL, T, true>(vals, cnt, cl, o);
    }
  }
  _mm_sfence();  // the streaming stores are visible before the task ends
  return total_finite(fr, ring, built, cl);
}

#define TORCHSAT_FORWARD_TASK(NAME, ATTR)                                                                      \
  template <int CL, typename T, bool DER>                                                                      \
  ATTR bool NAME(const LocalFilter& f, const Plan& pl, const T* x, T* out, T* vy, T* vx, int64_t n, int64_t c0, \
                 int cl, int64_t j0, int64_t j1, int64_t i0, int64_t i1, Scratch& s) {                        \
    return forward_task<CL, T, DER>(f, pl, x, out, vy, vx, n, c0, cl, j0, j1, i0, i1, s);                     \
  }
TORCHSAT_FORWARD_TASK(forward_task_avx512, TS_AVX512)
TORCHSAT_FORWARD_TASK(forward_task_avx2, TS_AVX2)
TORCHSAT_FORWARD_TASK(forward_task_base, )
#undef TORCHSAT_FORWARD_TASK

template <int CL, typename T, bool DER>
bool run_forward_task(Simd level, const LocalFilter& f, const Plan& pl, const T* x, T* out, T* vy, T* vx, int64_t n,
                      int64_t c0, int cl, int64_t j0, int64_t j1, int64_t i0, int64_t i1, Scratch& s) {
  if (level == Simd::Avx512)
    return forward_task_avx512<CL, T, DER>(f, pl, x, out, vy, vx, n, c0, cl, j0, j1, i0, i1, s);
  if (level == Simd::Avx2) return forward_task_avx2<CL, T, DER>(f, pl, x, out, vy, vx, n, c0, cl, j0, j1, i0, i1, s);
  return forward_task_base<CL, T, DER>(f, pl, x, out, vy, vx, n, c0, cl, j0, j1, i0, i1, s);
}

// ---------------------------------------------------------------------------------------------
// Backward.
//
// A task owns the strip's virtual columns [j0, j1) (the first and last strips also the virtual
// columns beyond the image) and processes every output pixel whose box can reach them, so that
// the image gradient of its columns is complete when the task ends. Rows go from the bottom up:
// after output row i, no box reaches table-gradient row i + Ry + 1 any more, so it joins the
// column sums (the reverse SAT along y), and their suffix sums along x are the gradient of
// virtual row i + Ry. Virtual rows and columns outside the image fold back onto the image under
// replicate/reflect/wrap: rows inside the task (the frame rows, accumulated in task order),
// columns across tasks through a buffer with one slot per virtual frame column, summed in slot
// order afterwards. The result is independent of the thread count.

// Rows (or columns) within reach of the virtual ones outside the image: [0, lo) and [hi, n).
struct Edge {
  bool on = false;
  int64_t n = 0, R = 0, lo = 0, hi = 0;
  Edge(int64_t n_, int64_t R_, Border b) : n(n_), R(R_) {
    on = b != Border::Zero && b != Border::Normalize;
    lo = std::min(n, R + 1);
    hi = std::max(lo, n - R - 1);
  }
  bool real(int64_t p) const { return on && (p < lo || p >= hi); }
  // position of edge row/column p among the edge ones
  int64_t index(int64_t p) const { return p < lo ? p : lo + (p - hi); }
  int64_t count() const { return on ? lo + (n - hi) : 0; }
  // slots of the virtual columns m in [-R, lo) and [hi, n + R)
  bool virt(int64_t m) const { return on && (m < lo || m >= hi); }
  int64_t slot(int64_t m) const { return m < lo ? m + R : (lo + R) + (m - hi); }
  int64_t slots() const { return on ? (lo + R) + (n + R - hi) : 0; }
};

struct BwdOut {
  void* gin = nullptr;                // T (N, C, H, W) or null
  void* gry = nullptr;                // RG (N, C, H, W) or null
  void* grx = nullptr;                // RG (N, C, H, W) or null
  double* frame = nullptr;            // (N * C, H, slots) for the edge columns
  bool rsum = false;                  // gry, grx are (N, 1, H, W): summed over the lanes
};

// The adjoint of box_read: add s * d(box integral)/d(table) to the table-gradient ring.
template <int CL>
TS_INLINE void box_scatter(double* G, const Block& b, int k, vec_t<CL> s) {
  // the geometry in locals first: the stores below may alias the block's arrays for the compiler,
  // which would otherwise reload every weight after every store
  const int32_t a1 = b.ox1[k], a0 = b.ox0[k];
  const double w0 = b.wx[0][k], w1 = b.wx[1][k], w2 = b.wx[2][k], w3 = b.wx[3][k];
  double* rows[4];
  vec_t<CL> sq[4];
  for (int q = 0; q < 4; ++q) {
    rows[q] = G + b.oy[q][k];
    sq[q] = s * b.wy[q][k];
  }
  for (int q = 0; q < 4; ++q) {
    double* row = rows[q];
    vstore<CL>(row + a1, vload<CL>(row + a1) + sq[q] * w0);
    vstore<CL>(row + a1 + CL, vload<CL>(row + a1 + CL) + sq[q] * w1);
    vstore<CL>(row + a0, vload<CL>(row + a0) + sq[q] * w2);
    vstore<CL>(row + a0 + CL, vload<CL>(row + a0 + CL) + sq[q] * w3);
  }
}

struct BwdScratch {
  LineBuf grad;
  std::vector<double> colsum, suffix, rows;
};

// Returns false when the task's table total is not finite (radius gradients only).
template <int CL, typename T, typename RG>
TS_INLINE bool backward_task(const LocalFilter& f, const Plan& pl, const T* x, const T* g, const BwdOut& o,
                             int64_t n, int64_t c0, int cl, int64_t j0, int64_t j1, Scratch& s, BwdScratch& bs) {
  const int64_t H = f.H, W = f.W, C = f.C, Rx = pl.Rx, Ry = pl.Ry;
  const bool want_gin = o.gin != nullptr, want_r = o.gry != nullptr || o.grx != nullptr;
  const int64_t qa = std::max<int64_t>(0, j0 - Rx - 1), qb = std::min<int64_t>(W, j1 + Rx + 1);
  Frame fr;
  fr.ox = qa - Rx;
  fr.oy = -Ry - 1;
  fr.npx = (qb - qa) + 2 * Rx;
  fr.mask = pl.M - 1;
  fr.ld = ring_ld(fr.npx, CL);
  fr.CL = CL;
  const int64_t ring_size = pl.M * fr.ld;
  s.cols.resize(static_cast<size_t>(fr.npx));
  for (int64_t u = 0; u < fr.npx; ++u) s.cols[u] = border_index(fr.ox + u, W, f.border);
  s.vals.resize(static_cast<size_t>(kBlk * CL));
  Planes<T> src;
  src.cl = cl;
  for (int c = 0; c < cl; ++c) src.p[c] = x ? x + (n * C + c0 + c) * H * W : nullptr;
  const T* gp[4];
  for (int c = 0; c < cl; ++c) gp[c] = g + (n * C + c0 + c) * H * W;
  double* ring = nullptr;
  int64_t built = H + Ry;  // table row H + Ry: the origin of a table summed from the bottom
  if (want_r) {
    ring = s.ring.resize(static_cast<size_t>(ring_size));
    s.ext.assign(static_cast<size_t>(fr.npx * CL), 0.0);
    double* origin = ring + ((built - fr.oy) & fr.mask) * fr.ld;
    std::fill(origin, origin + fr.ld, 0.0);
  }
  const Edge er(H, Ry, f.border), ec(W, Rx, f.border);
  double* G = nullptr;
  if (want_gin) {
    G = bs.grad.assign(static_cast<size_t>(ring_size), 0.0);
    bs.colsum.assign(static_cast<size_t>(fr.ld), 0.0);
    bs.suffix.resize(static_cast<size_t>(fr.ld));
    bs.rows.assign(static_cast<size_t>(er.count() * fr.npx * CL), 0.0);
  }
  // owned virtual columns: [ma, mb) (in local cells: ma - ox ...)
  const int64_t ma = j0 == 0 ? fr.ox : j0, mb = j1 == W ? fr.ox + fr.npx : j1;
  // core columns that no virtual column folds onto: written straight from the lanes
  const int64_t da = ec.on ? std::max(j0, std::min(ec.lo, j1)) : j0;
  const int64_t db = ec.on ? std::max(da, std::min(j1, ec.hi)) : j1;
  auto emit = [&](int64_t py, const double* vals) TS_INLINE_LAMBDA {
    T* gin = static_cast<T*>(o.gin);
    T* orow[4];
    for (int c = 0; c < cl; ++c) orow[c] = gin + ((n * C + c0 + c) * H + py) * W + da;
    store_lanes<CL, T, true>(vals + (da - fr.ox) * CL, static_cast<int>(db - da), cl, orow);
    // the other owned columns, one at a time: [ma, da) and [db, mb)
    for (const auto& [lo, hi] : {std::pair<int64_t, int64_t>{ma, da}, std::pair<int64_t, int64_t>{db, mb}}) {
      for (int64_t m = lo; m < hi; ++m) {
        const int64_t u = m - fr.ox, px = s.cols[u];
        if (px < 0) continue;
        const double* v = vals + u * CL;
        if (ec.virt(m)) {
          for (int c = 0; c < cl; ++c) o.frame[((n * C + c0 + c) * H + py) * ec.slots() + ec.slot(m)] = v[c];
        } else {
          for (int c = 0; c < cl; ++c) gin[((n * C + c0 + c) * H + py) * W + px] = static_cast<T>(v[c]);
        }
      }
    }
  };
  auto finalize = [&](int64_t t) TS_INLINE_LAMBDA {
    double* Gt = G + ((t - fr.oy) & fr.mask) * fr.ld;
    double* cs = bs.colsum.data();
    for (int64_t k = 0; k < fr.ld; ++k) {
      cs[k] += Gt[k];
      Gt[k] = 0.0;
    }
    // gradient of virtual pixel (t - 1, ox + u): the sum of cs over cells > u
    double* suf = bs.suffix.data();
    vec_t<CL> acc = {};
    for (int64_t u = fr.npx; u >= 1; --u) {
      acc += vload<CL>(cs + u * CL);
      vstore<CL>(suf + (u - 1) * CL, acc);
    }
    const int64_t py = border_index(t - 1, H, f.border);
    if (py < 0) return;
    if (er.real(py)) {
      double* acc_row = bs.rows.data() + er.index(py) * fr.npx * CL;
      for (int64_t k = 0; k < fr.npx * CL; ++k) acc_row[k] += suf[k];
    } else {
      emit(py, suf);
    }
  };
  Block& b = s.blk;
  GradBlock gb;
  double gbuf[kBlk * 4] = {}, dxbuf[kBlk * 4];
  RG* gyo = static_cast<RG*>(o.gry);
  RG* gxo = static_cast<RG*>(o.grx);
  for (int64_t i = H - 1; i >= 0; --i) {
    if (want_r)
      for (; built > i - Ry; --built)
        build_row<CL, T>(fr, src, H, W, f.border, s.cols.data(), s.ext.data(), ring, built - 1, -1);
    const int64_t pa = want_gin ? qa : j0, pb = want_gin ? qb : j1;
    if (i >= kAhead) prefetch_radii(f, n, c0, i - kAhead, want_gin ? qa : j0, want_gin ? qb : j1);
    if (i >= kAhead)
      for (int c = 0; c < cl; ++c)
        for (int64_t m = pa; m < pb; m += 64 / static_cast<int64_t>(sizeof(T)))
          __builtin_prefetch(gp[c] + (i - kAhead) * W + m);
    for (int64_t jb = pa; jb < pb; jb += kBlk) {
      const int cnt = static_cast<int>(std::min<int64_t>(kBlk, pb - jb));
      block_geometry(f, fr, n, c0, i, jb, cnt, b);
      const T* grows[4];
      for (int c = 0; c < cl; ++c) grows[c] = gp[c] + i * W + jb;
      load_lanes<CL, T>(grows, cl, 0, cnt, gbuf);
      if (want_gin)
        for (int k = 0; k < cnt; ++k) box_scatter<CL>(G, b, k, vload<CL>(gbuf + k * CL) * b.inv[k]);
      if (!want_r) continue;
      const int k0 = static_cast<int>(std::max<int64_t>(j0 - jb, 0)), k1 = static_cast<int>(std::min<int64_t>(j1 - jb, cnt));
      if (k1 <= k0) continue;
      const bool usual = grad_geometry(f, fr, i, cnt, b, gb);
      // the radius gradients g dV/dr (gbuf: g, then the x gradients)
      double* gyv = s.vals.data();
      block_derivs<CL>(ring, b, gb, usual, k0, k1, nullptr, gyv, dxbuf);
      for (int q = k0 * CL; q < k1 * CL; ++q) {
        gyv[q] *= gbuf[q];
        gbuf[q] *= dxbuf[q];
      }
      if (o.rsum) {
        // one plane per item: the sum of the lanes (the unused lanes are 0)
        const int64_t off = (n * H + i) * W + jb + k0;
        if (gyo) store_lane_sums<CL, RG>(gyv + k0 * CL, k1 - k0, gyo + off);
        if (gxo) store_lane_sums<CL, RG>(gbuf + k0 * CL, k1 - k0, gxo + off);
        continue;
      }
      RG *oy[4], *ox[4];
      for (int c = 0; c < cl; ++c) {
        const int64_t off = ((n * C + c0 + c) * H + i) * W + jb + k0;
        oy[c] = gyo ? gyo + off : nullptr;
        ox[c] = gxo ? gxo + off : nullptr;
      }
      if (gyo) store_lanes<CL, RG>(gyv + k0 * CL, k1 - k0, cl, oy);
      if (gxo) store_lanes<CL, RG>(gbuf + k0 * CL, k1 - k0, cl, ox);
    }
    if (want_gin) finalize(i + Ry + 1);
  }
  if (want_gin) {
    for (int64_t t = Ry; t > -Ry; --t) finalize(t);
    for (int64_t e = 0; e < er.count(); ++e) {
      const int64_t py = e < er.lo ? e : er.hi + (e - er.lo);
      emit(py, bs.rows.data() + e * fr.npx * CL);
    }
  }
  _mm_sfence();  // the streaming stores are visible before the task ends
  return !want_r || total_finite(fr, ring, built, cl);  // the top row, built last
}

#define TORCHSAT_BACKWARD_TASK(NAME, ATTR)                                                                     \
  template <int CL, typename T, typename RG>                                                                   \
  ATTR bool NAME(const LocalFilter& f, const Plan& pl, const T* x, const T* g, const BwdOut& o, int64_t n,     \
                 int64_t c0, int cl, int64_t j0, int64_t j1, Scratch& s, BwdScratch& bs) {                    \
    return backward_task<CL, T, RG>(f, pl, x, g, o, n, c0, cl, j0, j1, s, bs);                                \
  }
TORCHSAT_BACKWARD_TASK(backward_task_avx512, TS_AVX512)
TORCHSAT_BACKWARD_TASK(backward_task_avx2, TS_AVX2)
TORCHSAT_BACKWARD_TASK(backward_task_base, )
#undef TORCHSAT_BACKWARD_TASK

template <int CL, typename T, typename RG>
bool run_backward_task(Simd level, const LocalFilter& f, const Plan& pl, const T* x, const T* g, const BwdOut& o,
                       int64_t n, int64_t c0, int cl, int64_t j0, int64_t j1, Scratch& s, BwdScratch& bs) {
  if (level == Simd::Avx512) return backward_task_avx512<CL, T, RG>(f, pl, x, g, o, n, c0, cl, j0, j1, s, bs);
  if (level == Simd::Avx2) return backward_task_avx2<CL, T, RG>(f, pl, x, g, o, n, c0, cl, j0, j1, s, bs);
  return backward_task_base<CL, T, RG>(f, pl, x, g, o, n, c0, cl, j0, j1, s, bs);
}

// Channel groups: radii shared by the channels give chunks of up to four channels per task.
struct Groups {
  int64_t count = 0, per_item = 0;
  bool shared = false;
  Groups(const LocalFilter& f) {
    shared = f.ry.s1 == 0 && f.rx.s1 == 0;
    per_item = shared ? (f.C + 3) / 4 : f.C;
    count = f.N * per_item;
  }
  // item n, first channel c0 and channel count cl of group g
  void get(const LocalFilter& f, int64_t g, int64_t& n, int64_t& c0, int& cl) const {
    n = g / per_item;
    const int64_t k = g % per_item;
    c0 = shared ? 4 * k : k;
    cl = shared ? static_cast<int>(std::min<int64_t>(4, f.C - c0)) : 1;
  }
};

}  // namespace

namespace {
std::atomic<bool> g_local_tables{true};
}  // namespace

bool local_channel_sum(const LocalFilter& f) {
  const Groups g(f);
  return g.shared && g.per_item == 1 && f.C > 1;
}

bool set_local_tables(bool enabled) { return g_local_tables.exchange(enabled); }

bool local_filter_applies(const LocalFilter& f) {
  return g_local_tables.load() && f.rx.max <= kMaxLocalRadius && f.ry.max <= kMaxLocalRadius && f.H > 0 && f.W > 0;
}

bool local_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out, at::Tensor* vy, at::Tensor* vx) {
  const Plan pl(f);
  const Groups gr(f);
  const int64_t strips = (f.W + pl.S - 1) / pl.S, bands = (f.H + pl.B - 1) / pl.B;
  const int64_t tasks = gr.count * strips * bands;
  const Simd level = clone_level();
  std::atomic<bool> finite{true};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "box_filter_local", [&] {
    const scalar_t* xp = x.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    constexpr bool der_ok = std::is_same_v<scalar_t, float> || std::is_same_v<scalar_t, double>;
    TORCH_INTERNAL_ASSERT(!vy || der_ok, "box_filter_local: derivatives need float32 or float64 input");
    scalar_t* dyp = vy ? vy->mutable_data_ptr<scalar_t>() : nullptr;
    scalar_t* dxp = vx ? vx->mutable_data_ptr<scalar_t>() : nullptr;
    auto task = [&](auto cl_tag, int64_t n, int64_t c0, int cl, int64_t j0, int64_t j1, int64_t i0, int64_t i1,
                    Scratch& s) {
      constexpr int CL = decltype(cl_tag)::value;
      if constexpr (der_ok)
        if (dyp)
          return run_forward_task<CL, scalar_t, true>(level, f, pl, xp, op, dyp, dxp, n, c0, cl, j0, j1, i0, i1, s);
      return run_forward_task<CL, scalar_t, false>(level, f, pl, xp, op, nullptr, nullptr, n, c0, cl, j0, j1, i0, i1,
                                                   s);
    };
    at::parallel_for(0, tasks, 1, [&](int64_t t0, int64_t t1) {
      Scratch s;
      for (int64_t t = t0; t < t1 && finite; ++t) {
        const int64_t g = t / (strips * bands), st = (t / bands) % strips, bd = t % bands;
        int64_t n, c0;
        int cl;
        gr.get(f, g, n, c0, cl);
        const int64_t j0 = st * pl.S, j1 = std::min(f.W, j0 + pl.S);
        const int64_t i0 = bd * pl.B, i1 = std::min(f.H, i0 + pl.B);
        bool ok;
        if (cl == 1)
          ok = task(std::integral_constant<int, 1>{}, n, c0, cl, j0, j1, i0, i1, s);
        else if (cl == 2)
          ok = task(std::integral_constant<int, 2>{}, n, c0, cl, j0, j1, i0, i1, s);
        else
          ok = task(std::integral_constant<int, 4>{}, n, c0, cl, j0, j1, i0, i1, s);
        if (!ok) finite = false;
      }
    });
  });
  return finite;
}

bool local_filter_backward(const LocalFilter& f, const at::Tensor& x, const at::Tensor& g, at::Tensor* gin,
                           at::Tensor* gry, at::Tensor* grx, bool rsum) {
  const Plan pl(f);
  const Groups gr(f);
  const int64_t strips = (f.W + pl.S - 1) / pl.S, tasks = gr.count * strips;
  const Simd level = clone_level();
  const Edge ec(f.W, pl.Rx, f.border);
  at::Tensor frame;
  if (gin && ec.on) frame = at::zeros({f.N * f.C, f.H, ec.slots()}, g.options().dtype(at::kDouble));
  const bool want_r = gry || grx;
  // the table totals reveal non-finite inputs (the caller then takes the path that handles them)
  std::atomic<bool> finite{true};
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "box_filter_local_backward", [&] {
    using T = scalar_t;
    auto run = [&](auto rg_tag) {
      using RG = decltype(rg_tag);
      BwdOut o;
      o.gin = gin ? gin->mutable_data_ptr<T>() : nullptr;
      o.gry = gry ? gry->mutable_data_ptr<RG>() : nullptr;
      o.grx = grx ? grx->mutable_data_ptr<RG>() : nullptr;
      o.frame = frame.defined() ? frame.mutable_data_ptr<double>() : nullptr;
      o.rsum = rsum;
      const T* xp = want_r ? x.const_data_ptr<T>() : nullptr;
      const T* gp = g.const_data_ptr<T>();
      at::parallel_for(0, tasks, 1, [&](int64_t t0, int64_t t1) {
        Scratch s;
        BwdScratch bs;
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t gi = t / strips, st = t % strips;
          int64_t n, c0;
          int cl;
          gr.get(f, gi, n, c0, cl);
          const int64_t j0 = st * pl.S, j1 = std::min(f.W, j0 + pl.S);
          bool ok;
          if (cl == 1)
            ok = run_backward_task<1, T, RG>(level, f, pl, xp, gp, o, n, c0, cl, j0, j1, s, bs);
          else if (cl == 2)
            ok = run_backward_task<2, T, RG>(level, f, pl, xp, gp, o, n, c0, cl, j0, j1, s, bs);
          else
            ok = run_backward_task<4, T, RG>(level, f, pl, xp, gp, o, n, c0, cl, j0, j1, s, bs);
          if (!ok) finite = false;
        }
      });
    };
    if (!gry && !grx)
      run(double{});
    else if ((gry ? gry->scalar_type() : grx->scalar_type()) == at::kFloat)
      run(float{});
    else
      run(double{});
    if (!frame.defined()) return;
    // the edge columns: the sum of their virtual columns' slots, in slot order
    std::vector<std::vector<int64_t>> from(static_cast<size_t>(f.W));
    for (int64_t m = -pl.Rx; m < f.W + pl.Rx; ++m)
      if (ec.virt(m)) from[border_index(m, f.W, f.border)].push_back(ec.slot(m));
    const double* fp = frame.const_data_ptr<double>();
    T* gi = gin->mutable_data_ptr<T>();
    const int64_t slots = ec.slots();
    at::parallel_for(0, f.N * f.C * f.H, 64, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const double* row = fp + r * slots;
        for (int64_t px = 0; px < f.W; ++px) {
          if (!ec.real(px)) continue;
          double v = 0.0;
          for (const int64_t sl : from[px]) v += row[sl];
          gi[r * f.W + px] = static_cast<T>(v);
        }
      }
    });
  });
  return finite;
}

}  // namespace cpu
}  // namespace torchsat
