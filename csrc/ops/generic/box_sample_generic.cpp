// Device-generic box_sample and _box_sample_backward built from ATen ops (box_terms.h): the
// kernels of torchsat::box_sample / _box_sample_backward on CUDA, MPS and XPU, and
// torchsat::_box_sample_generic / _box_sample_backward_generic on every device (the tests compare
// them with the CPU kernels). Lookups are processed in chunks of kChunkBoxes output positions.
#include <ATen/ATen.h>
#include <torch/library.h>

#include <limits>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/sample_checks.h"
#include "ops/generic/box_terms.h"

namespace torchsat {
namespace generic {

namespace {

struct Sample {
  SampleShape sh;
  at::Tensor table;  // (N, C, L)
  at::Tensor grid, half;  // (N, Kg, Q, 2) views in the work dtype (expanded where shared)
  int64_t Q;
  at::ScalarType work;
  Known known;  // half sizes > 0 (centres may be NaN)
};

Sample prepare(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size, const char* fn) {
  Sample s;
  s.sh = check_sample_shapes(table, grid, half_size, fn);
  const SampleShape& sh = s.sh;
  s.known.positive = check_nonnegative(half_size, fn, "half_size");
  s.Q = sh.Ho * sh.Wo;
  s.work = work_dtype(table.device());
  s.table = table.reshape({sh.N, sh.C, -1}).contiguous();  // contract reads the flat table
  s.grid = grid.to(s.work).reshape({sh.Ng, sh.Kg, s.Q, 2}).expand({sh.N, sh.Kg, s.Q, 2});
  at::Tensor h = half_size.to(s.work).expand(sh.full());
  if (!sh.per_channel) h = h.unsqueeze(1);
  s.half = h.reshape({sh.N, sh.Kg, s.Q, 2});
  return s;
}

// The lookups [q0, q0 + m) of every grid channel as (N, Kc, M) boxes: per-channel grids as
// (N, C, F m) (table channel c's F grids side by side), one grid for all channels as (N, 1, m).
at::Tensor chunk(const Sample& s, const at::Tensor& x, int64_t q0, int64_t m) {
  const at::Tensor c = x.narrow(2, q0, m);
  return s.sh.per_channel ? c.reshape({s.sh.N, s.sh.C, s.sh.F * m, -1}) : c;
}

// The pixel-space axes of lookups [q0, q0 + m): (N, Kc, M) terms.
void axes(const Sample& s, int64_t q0, int64_t m, Border border, bool grads, Axis& ax, Axis& ay) {
  const at::Tensor g = chunk(s, s.grid, q0, m), h = chunk(s, s.half, q0, m);
  const double W = static_cast<double>(s.sh.W), H = static_cast<double>(s.sh.H);
  ax = make_axis((g.select(-1, 0) + 1.0) * (0.5 * W), h.select(-1, 0) * (0.5 * W), s.sh.W, border, grads, s.known);
  ay = make_axis((g.select(-1, 1) + 1.0) * (0.5 * H), h.select(-1, 1) * (0.5 * H), s.sh.H, border, grads, s.known);
}

// Lookups processed per chunk: the per-box temporaries hold about kChunkBoxes values.
int64_t chunk_positions(const SampleShape& sh) {
  return std::max<int64_t>(1, kChunkBoxes / std::max<int64_t>(1, sh.N * sh.K));
}

at::Tensor box_sample_generic(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
                              c10::string_view border_name) {
  const Border border = parse_border(border_name, "box_sample");
  const Sample s = prepare(table, grid, half_size, "box_sample");
  const SampleShape& sh = s.sh;
  at::Tensor out = at::empty({sh.N, sh.K, s.Q}, table.options());
  if (out.numel() == 0) return out.view({sh.N, sh.K, sh.Ho, sh.Wo});
  const int64_t ld = sh.W + 1, step = chunk_positions(sh);
  const at::Tensor nan = at::full({}, std::numeric_limits<double>::quiet_NaN(), out.options().dtype(s.work));
  for_chunks(table.device(), (s.Q + step - 1) / step, [&](int64_t c0, int64_t c1) {
    for (int64_t k = c0; k < c1; ++k) {
      const int64_t q0 = k * step, m = std::min(step, s.Q - q0);
      Axis ax, ay;
      axes(s, q0, m, border, false, ax, ay);
      const at::Tensor A = ax.L * ay.L;
      const at::Tensor B = contract(s.table, ld, ay.idx, ay.w, ax.idx, ax.w);
      at::Tensor v = at::where(A > 0.0, B / A, 0.0);
      v = at::where(ax.ok & ay.ok, v, nan);
      out.narrow(2, q0, m).copy_(v.reshape({sh.N, sh.K, m}));
    }
  });
  return out.view({sh.N, sh.K, sh.Ho, sh.Wo});
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_sample_backward_generic(
    const at::Tensor& grad_in, const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
    c10::string_view border_name, std::array<bool, 3> mask) {
  const char* fn = "_box_sample_backward";
  const Border border = parse_border(border_name, fn);
  const Sample s = prepare(table, grid, half_size, fn);
  const SampleShape& sh = s.sh;
  check_sample_grad(grad_in, sh);
  const at::Tensor grad = grad_in.to(s.work).reshape({sh.N, sh.K, s.Q, 1});
  const bool half_shared = half_shared_by_batch(half_size, sh);
  const int64_t Nh = half_shared ? 1 : sh.N;
  at::Tensor g_table = mask[0] ? at::zeros({sh.N, sh.C, (sh.H + 1) * (sh.W + 1)}, table.options().dtype(s.work))
                               : at::empty({0}, table.options());
  at::Tensor g_grid = mask[1] ? at::zeros({sh.Ng, sh.Kg, s.Q, 2}, grid.options()) : at::empty({0}, grid.options());
  at::Tensor g_half = mask[2] ? at::zeros({Nh, sh.Kg, s.Q, 2}, grid.options()) : at::empty({0}, grid.options());
  const int64_t ld = sh.W + 1, step = chunk_positions(sh);
  const bool geo = mask[1] || mask[2];
  if (sh.N * sh.K * s.Q > 0 && (mask[0] || geo)) {
    for (int64_t q0 = 0; q0 < s.Q; q0 += step) {
      const int64_t m = std::min(step, s.Q - q0);
      Axis ax, ay;
      axes(s, q0, m, border, geo, ax, ay);
      const at::Tensor A = ax.L * ay.L;
      const at::Tensor live = (A > 0.0) & ax.ok & ay.ok;
      const at::Tensor inv = at::where(live, 1.0 / A, 0.0);
      const at::Tensor g = chunk(s, grad, q0, m).squeeze(-1);  // (N, C, M)
      if (mask[0]) scatter(g_table, ld, ay.idx, ay.w, ax.idx, ax.w, g * inv);
      if (geo) {
        const at::Tensor V = contract(s.table, ld, ay.idx, ay.w, ax.idx, ax.w) * inv;
        const BoxGrads bg = box_grads(s.table, ld, ax, ay, V, inv);
        // a zero output gradient contributes nothing (not 0 * inf), as on the CPU
        const at::Tensor zero = at::zeros({}, g.options());
        // (N, Kg, m): per lookup, or summed over the channels of one grid for all
        auto per_grid = [&](const at::Tensor& d) {
          const at::Tensor t = at::where(live & (g != 0.0), g * d, zero);
          return sh.per_channel ? t.reshape({sh.N, sh.K, m}) : t.sum(1, true);
        };
        const double sx = 0.5 * static_cast<double>(sh.W), sy = 0.5 * static_cast<double>(sh.H);
        auto put = [&](at::Tensor& dst, const at::Tensor& dx, const at::Tensor& dy, bool batch_sum) {
          at::Tensor v = at::stack({per_grid(dx) * sx, per_grid(dy) * sy}, -1);
          if (batch_sum) v = v.sum(0, true);
          dst.narrow(2, q0, m).copy_(v);
        };
        if (mask[1]) put(g_grid, bg.dc_x, bg.dc_y, sh.Ng == 1 && sh.N != 1);
        if (mask[2]) put(g_half, bg.dr_x, bg.dr_y, half_shared);
      }
    }
  }
  if (mask[0]) g_table = g_table.view(table.sizes()).to(table.scalar_type());
  if (mask[1]) g_grid = g_grid.view(grid.sizes());
  if (mask[2]) g_half = g_half.view(half_grad_shape(half_size, sh));
  return {g_table, g_grid, g_half};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  m.def("_box_sample_generic(Tensor table, Tensor grid, Tensor half_size, str border='zero') -> Tensor");
  m.def(
      "_box_sample_backward_generic(Tensor grad, Tensor table, Tensor grid, Tensor half_size, str border, "
      "bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
}

#define TORCHSAT_BOX_SAMPLE_GENERIC(KEY)                                  \
  TORCH_LIBRARY_IMPL(torchsat, KEY, m) {                                  \
    m.impl("_box_sample_generic", &box_sample_generic);                   \
    m.impl("_box_sample_backward_generic", &box_sample_backward_generic); \
  }
TORCHSAT_BOX_SAMPLE_GENERIC(CPU)
TORCHSAT_BOX_SAMPLE_GENERIC(CUDA)
TORCHSAT_BOX_SAMPLE_GENERIC(MPS)
TORCHSAT_BOX_SAMPLE_GENERIC(XPU)

#define TORCHSAT_BOX_SAMPLE_DEVICE(KEY)                           \
  TORCH_LIBRARY_IMPL(torchsat, KEY, m) {                          \
    m.impl("box_sample", &box_sample_generic);                    \
    m.impl("_box_sample_backward", &box_sample_backward_generic); \
  }
TORCHSAT_BOX_SAMPLE_DEVICE(CUDA)
TORCHSAT_BOX_SAMPLE_DEVICE(MPS)
TORCHSAT_BOX_SAMPLE_DEVICE(XPU)

}  // namespace generic
}  // namespace torchsat
