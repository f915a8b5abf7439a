// box_filter's strip-local tables, forward pass (with or without the radius derivatives):
// see box_filter_local.h.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>

#include <atomic>

#include "ops/cpu/box_filter_local_parts.h"

namespace torchsat {
namespace cpu {

namespace {

using namespace local;

// One forward task: channels c0 .. c0 + cl - 1 of item n, columns [j0, j1), rows [i0, i1); with
// DER also dV/dry and dV/drx into vy and vx (shaped like out; with vx null, dV/dry + dV/drx into
// vy, the derivative for one radius on both axes). Returns false when the task's table
// total is not finite.
template <Simd L, int CL, typename T, bool DER>
TS_INLINE bool forward_task(const LocalFilter& f, const Plan& pl, const T* x, T* out, T* vy, T* vx, int64_t n,
                            int64_t c0, int cl, int64_t j0, int64_t j1, int64_t i0, int64_t i1, Scratch& s) {
  const int64_t H = f.H, W = f.W;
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
  src.sy = f.sh;
  src.sx = f.sw;
  for (int c = 0; c < cl; ++c) src.p[c] = x + f.at(n, c0 + c, 0, 0);
  std::fill(ring, ring + fr.ld, 0.0);  // table row oy: the origin
  int64_t built = fr.oy;
  auto build_to = [&](int64_t t) TS_INLINE_LAMBDA {
    for (; built < t; ++built)
      build_row<L, CL, T>(fr, src, H, W, f.border, s.cols.data(), s.ext.data(), ring, built + 1, 1);
  };
  Block& b = s.blk;
  double* vals = s.vals.data();
  GradBlock gb;
  double dvals[DER ? 2 * kBlk * CL : 1];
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
        for (int c = 0; c < cl; ++c) o[c] = vy + f.at(n, c0 + c, i, jb);
        store_lanes<L, CL, T, true>(dyv, cnt, cl, o, f.sw);
        if (vx) {
          for (int c = 0; c < cl; ++c) o[c] = vx + f.at(n, c0 + c, i, jb);
          store_lanes<L, CL, T, true>(dxv, cnt, cl, o, f.sw);
        }
      } else {
        for (int k = 0; k < cnt; ++k) box_mean<L, CL>(ring, b, k, vals + k * CL);
      }
      for (int c = 0; c < cl; ++c) o[c] = out + f.at(n, c0 + c, i, jb);
      store_lanes<L, CL, T, true>(vals, cnt, cl, o, f.sw);
    }
  }
  stream_fence();  // the streaming stores are visible before the task ends
  return total_finite(fr, ring, built, cl);
}

template <int CL, typename T, bool DER>
struct ForwardTask {
  template <Simd L, typename... A>
  TS_INLINE static bool run(A&&... a) {
    if constexpr (compiled_lanes<L, CL>()) return forward_task<L, CL, T, DER>(std::forward<A>(a)...);
    TORCH_INTERNAL_ASSERT(false, "box_filter_local: 4-lane task at the scalar level");
    return false;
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

bool local_tables_enabled() { return g_local_tables.load(); }

namespace {

// The rings of the strip-local tables at once: one a thread, M rows of the strip's cells (the
// lanes of a task: the channels that share their radii, three taking four).
double local_ring_bytes(const LocalFilter& f) {
  const Plan pl(f);
  const Groups gr(f);
  const int lanes = gr.shared ? static_cast<int>(std::min<int64_t>(f.lanes(), f.C == 3 ? 4 : f.C)) : 1;
  const double threads = static_cast<double>(std::max(1, at::get_num_threads()));
  const int64_t npx = std::min(pl.S, f.W) + 2 * pl.Rx;
  return threads * static_cast<double>(pl.M) * static_cast<double>(ring_ld(npx, lanes)) * sizeof(double);
}

}  // namespace

bool local_filter_applies(const LocalFilter& f, bool forward) {
  if (!g_local_tables.load() || f.H == 0 || f.W == 0) return false;
  // per-plane radii up to the image size too (wider boxes take the exact periodic sums of the
  // image-sized table rather than summing the extended image row by row; under zeros the
  // per-plane sums cap them at the image's size, LocalFilter::cap_x)
  const bool plane = forward && f.per_plane;
  const double lim_x = plane ? std::max<double>(kMaxLocalRadius, f.W) : kMaxLocalRadius;
  const double lim_y = plane ? std::max<double>(kMaxLocalRadius, f.H) : kMaxLocalRadius;
  const double rx = plane ? std::min(f.rx.max, f.cap_x()) : f.rx.max;
  const double ry = plane ? std::min(f.ry.max, f.cap_y()) : f.ry.max;
  if (rx <= lim_x && ry <= lim_y) return true;
  // Larger boxes too while the rings (one a thread) take no more memory than the image-sized
  // tables (a float64 table a plane): measured, the local tables are the faster route at every
  // radius (docs/design/box_filter.md, "Where the cost still depends on the box"); what grows
  // with the box is their memory, 2 R + 2 rows (rounded up to a power of two) of S + 2 R cells.
  const double tables = static_cast<double>(f.N * f.C) * static_cast<double>(f.H + 1) *
                        static_cast<double>(f.W + 1) * sizeof(double);
  return local_ring_bytes(f) <= tables;
}

bool local_tables_route(int64_t N, int64_t C, int64_t H, int64_t W, double ry_max, double rx_max) {
  LocalFilter f;
  f.N = N;
  f.C = C;
  f.H = H;
  f.W = W;
  f.ry.max = ry_max;
  f.rx.max = rx_max;
  f.level = kernel_level();
  return local_filter_applies(f);
}

bool local_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out, at::Tensor* vy, at::Tensor* vx) {
  if (f.per_plane && !vy) return plane_filter_forward(f, x, out);
  const Plan pl(f);
  const Groups gr(f);
  const int64_t strips = (f.W + pl.S - 1) / pl.S, bands = (f.H + pl.B - 1) / pl.B;
  const int64_t tasks = gr.count * strips * bands;
  const Simd level = f.level;
  std::atomic<bool> finite{true};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "box_filter_local", [&] {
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
          return dispatch<ForwardTask<CL, scalar_t, true>>(level, f, pl, xp, op, dyp, dxp, n, c0, cl, j0, j1, i0, i1,
                                                           s);
      scalar_t* none = nullptr;
      return dispatch<ForwardTask<CL, scalar_t, false>>(level, f, pl, xp, op, none, none, n, c0, cl, j0, j1, i0, i1,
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


}  // namespace cpu
}  // namespace torchsat
