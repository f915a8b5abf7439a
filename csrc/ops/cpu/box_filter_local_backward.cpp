// box_filter's strip-local tables, backward pass: see box_filter_local.h.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>

#include <atomic>

#include "ops/cpu/box_filter_local_parts.h"

namespace torchsat {
namespace cpu {

namespace {

using namespace local;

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
  double* gry = nullptr;              // (N, C, H, W) or null
  double* grx = nullptr;              // (N, C, H, W) or null
  double* frame = nullptr;            // (N * C, H, slots) for the edge columns
  bool rsum = false;                  // gry, grx are (N, 1, H, W): summed over the lanes
};

struct BwdScratch {
  LineBuf grad;
  std::vector<double> colsum, suffix, rows;
};

// Returns false when the task's table total is not finite (radius gradients only).
template <Simd L, int CL, typename T>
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
  Planes<T> src, gsrc;
  src.cl = gsrc.cl = cl;
  src.sy = gsrc.sy = f.sh;
  src.sx = gsrc.sx = f.sw;
  for (int c = 0; c < cl; ++c) src.p[c] = x ? x + f.at(n, c0 + c, 0, 0) : nullptr;
  const T* const* gp = gsrc.p;
  for (int c = 0; c < cl; ++c) gsrc.p[c] = g + f.at(n, c0 + c, 0, 0);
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
    for (int c = 0; c < cl; ++c) orow[c] = gin + f.at(n, c0 + c, py, da);
    store_lanes<L, CL, T, true>(vals + (da - fr.ox) * CL, static_cast<int>(db - da), cl, orow, f.sw);
    // the other owned columns, one at a time: [ma, da) and [db, mb)
    for (const auto& [lo, hi] : {std::pair<int64_t, int64_t>{ma, da}, std::pair<int64_t, int64_t>{db, mb}}) {
      for (int64_t m = lo; m < hi; ++m) {
        const int64_t u = m - fr.ox, px = s.cols[u];
        if (px < 0) continue;
        const double* v = vals + u * CL;
        if (ec.virt(m)) {
          for (int c = 0; c < cl; ++c) o.frame[((n * C + c0 + c) * H + py) * ec.slots() + ec.slot(m)] = v[c];
        } else {
          for (int c = 0; c < cl; ++c) gin[f.at(n, c0 + c, py, px)] = static_cast<T>(v[c]);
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
  double* gyo = o.gry;
  double* gxo = o.grx;
  for (int64_t i = H - 1; i >= 0; --i) {
    if (want_r)
      for (; built > i - Ry; --built)
        build_row<L, CL, T>(fr, src, H, W, f.border, s.cols.data(), s.ext.data(), ring, built - 1, -1);
    const int64_t pa = want_gin ? qa : j0, pb = want_gin ? qb : j1;
    if (i >= kAhead) prefetch_radii(f, n, c0, i - kAhead, want_gin ? qa : j0, want_gin ? qb : j1);
    if (i >= kAhead) prefetch_row(gsrc, i - kAhead, pa, pb);
    for (int64_t jb = pa; jb < pb; jb += kBlk) {
      const int cnt = static_cast<int>(std::min<int64_t>(kBlk, pb - jb));
      block_geometry(f, fr, n, c0, i, jb, cnt, b);
      const T* grows[4];
      for (int c = 0; c < cl; ++c) grows[c] = gp[c] + i * f.sh + jb * f.sw;
      load_lanes<L, CL, T>(grows, cl, 0, cnt, gbuf, f.sw);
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
        if (gyo) store_lane_sums<L, CL, double>(gyv + k0 * CL, k1 - k0, gyo + off);
        if (gxo) store_lane_sums<L, CL, double>(gbuf + k0 * CL, k1 - k0, gxo + off);
        continue;
      }
      double *oy[4], *ox[4];
      for (int c = 0; c < cl; ++c) {
        const int64_t off = ((n * C + c0 + c) * H + i) * W + jb + k0;
        oy[c] = gyo ? gyo + off : nullptr;
        ox[c] = gxo ? gxo + off : nullptr;
      }
      if (gyo) store_lanes<L, CL, double>(gyv + k0 * CL, k1 - k0, cl, oy);
      if (gxo) store_lanes<L, CL, double>(gbuf + k0 * CL, k1 - k0, cl, ox);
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
  stream_fence();  // the streaming stores are visible before the task ends
  return !want_r || total_finite(fr, ring, built, cl);  // the top row, built last
}

template <int CL, typename T>
struct BackwardTask {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    if constexpr (compiled_lanes<L, CL>()) return backward_task<L, CL, T>(std::forward<A>(a)...);
    TORCH_INTERNAL_ASSERT(false, "box_filter_local_backward: 4-lane task at the scalar level");
    return false;
  }
};


}  // namespace

bool local_filter_backward(const LocalFilter& f, const at::Tensor& x, const at::Tensor& g, at::Tensor* gin,
                           at::Tensor* gry, at::Tensor* grx, bool rsum) {
  const Plan pl(f);
  const Groups gr(f);
  const int64_t strips = (f.W + pl.S - 1) / pl.S, tasks = gr.count * strips;
  const Simd level = f.level;
  const Edge ec(f.W, pl.Rx, f.border);
  at::Tensor frame;
  if (gin && ec.on) frame = at::zeros({f.N * f.C, f.H, ec.slots()}, g.options().dtype(at::kDouble));
  const bool want_r = gry || grx;
  // float32 radius gradients are computed in float64 buffers and copied (one rounding, as a
  // direct store would be): one kernel body per image dtype instead of two, for the compile time
  at::Tensor* const gry_out = gry;
  at::Tensor* const grx_out = grx;
  at::Tensor gry64, grx64;
  if (gry && gry->scalar_type() == at::kFloat) gry = &(gry64 = gry->to(at::kDouble));
  if (grx && grx->scalar_type() == at::kFloat) grx = &(grx64 = grx->to(at::kDouble));
  // the table totals reveal non-finite inputs (the caller then takes the path that handles them)
  std::atomic<bool> finite{true};
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "box_filter_local_backward", [&] {
    using T = scalar_t;
    {
      BwdOut o;
      o.gin = gin ? gin->mutable_data_ptr<T>() : nullptr;
      o.gry = gry ? gry->mutable_data_ptr<double>() : nullptr;
      o.grx = grx ? grx->mutable_data_ptr<double>() : nullptr;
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
            ok = dispatch<BackwardTask<1, T>>(level, f, pl, xp, gp, o, n, c0, cl, j0, j1, s, bs);
          else if (cl == 2)
            ok = dispatch<BackwardTask<2, T>>(level, f, pl, xp, gp, o, n, c0, cl, j0, j1, s, bs);
          else
            ok = dispatch<BackwardTask<4, T>>(level, f, pl, xp, gp, o, n, c0, cl, j0, j1, s, bs);
          if (!ok) finite = false;
        }
      });
    }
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
        const int64_t n = r / (f.C * f.H), c = (r / f.H) % f.C, i = r % f.H;
        for (int64_t px = 0; px < f.W; ++px) {
          if (!ec.real(px)) continue;
          double v = 0.0;
          for (const int64_t sl : from[px]) v += row[sl];
          gi[f.at(n, c, i, px)] = static_cast<T>(v);
        }
      }
    });
  });
  if (gry64.defined()) gry_out->copy_(gry64);
  if (grx64.defined()) grx_out->copy_(grx64);
  return finite;
}


}  // namespace cpu
}  // namespace torchsat
