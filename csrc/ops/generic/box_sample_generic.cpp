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
#include "ops/generic/box_terms.h"

namespace torchsat {
namespace generic {

namespace {

struct Sample {
  at::Tensor table, grid, half;  // table (N, C, L); grid, half (N, Q, 2) in the work dtype
  int64_t N, C, H, W, Ho, Wo, Q;
  at::ScalarType work;
  Known known;  // half sizes > 0 (centres may be NaN)
};

Sample prepare(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size, const char* fn) {
  check_sample_shapes(table, grid, half_size, fn);
  Sample s;
  s.known.positive = check_nonnegative(half_size, fn, "half_size");
  s.N = table.size(0);
  s.C = table.size(1);
  s.H = table.size(2) - 1;
  s.W = table.size(3) - 1;
  s.Ho = grid.size(1);
  s.Wo = grid.size(2);
  s.Q = s.Ho * s.Wo;
  s.work = work_dtype(table.device());
  s.table = table.reshape({s.N, s.C, -1});
  s.grid = grid.to(s.work).reshape({s.N, s.Q, 2});
  s.half = half_size.to(s.work).expand({s.N, s.Ho, s.Wo, 2}).reshape({s.N, s.Q, 2});
  return s;
}

// The pixel-space axes of lookups [q0, q0 + m): (N, 1, m) terms.
void axes(const Sample& s, int64_t q0, int64_t m, Border border, bool grads, Axis& ax, Axis& ay) {
  const at::Tensor g = s.grid.narrow(1, q0, m).unsqueeze(1), h = s.half.narrow(1, q0, m).unsqueeze(1);
  const double W = static_cast<double>(s.W), H = static_cast<double>(s.H);
  ax = make_axis((g.select(-1, 0) + 1.0) * (0.5 * W), h.select(-1, 0) * (0.5 * W), s.W, border, grads, s.known);
  ay = make_axis((g.select(-1, 1) + 1.0) * (0.5 * H), h.select(-1, 1) * (0.5 * H), s.H, border, grads, s.known);
}

at::Tensor box_sample_generic(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
                              c10::string_view border_name) {
  const Border border = parse_border(border_name, "box_sample");
  const Sample s = prepare(table, grid, half_size, "box_sample");
  at::Tensor out = at::empty({s.N, s.C, s.Q}, table.options());
  if (out.numel() == 0) return out.view({s.N, s.C, s.Ho, s.Wo});
  const int64_t ld = s.W + 1, step = std::max<int64_t>(1, kChunkBoxes / (s.N * s.C));
  const at::Tensor nan = at::full({}, std::numeric_limits<double>::quiet_NaN(), out.options().dtype(s.work));
  for (int64_t q0 = 0; q0 < s.Q; q0 += step) {
    const int64_t m = std::min(step, s.Q - q0);
    Axis ax, ay;
    axes(s, q0, m, border, false, ax, ay);
    const at::Tensor A = ax.L * ay.L;
    const at::Tensor B = contract(s.table, ld, ay.idx, ay.w, ax.idx, ax.w);
    at::Tensor v = at::where(A > 0.0, B / A, 0.0);
    v = at::where(ax.ok & ay.ok, v, nan);
    out.narrow(2, q0, m).copy_(v);
  }
  return out.view({s.N, s.C, s.Ho, s.Wo});
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_sample_backward_generic(
    const at::Tensor& grad_in, const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
    c10::string_view border_name, std::array<bool, 3> mask) {
  const char* fn = "_box_sample_backward";
  const Border border = parse_border(border_name, fn);
  const Sample s = prepare(table, grid, half_size, fn);
  check_sample_grad(grad_in, table, grid);
  const at::Tensor grad = grad_in.to(s.work).reshape({s.N, s.C, s.Q});
  at::Tensor g_table = mask[0] ? at::zeros({s.N, s.C, (s.H + 1) * (s.W + 1)}, table.options().dtype(s.work))
                               : at::empty({0}, table.options());
  at::Tensor g_grid = mask[1] ? at::zeros({s.N, s.Q, 2}, grid.options()) : at::empty({0}, grid.options());
  at::Tensor g_half = mask[2] ? at::zeros({s.N, s.Q, 2}, grid.options()) : at::empty({0}, grid.options());
  const int64_t ld = s.W + 1, step = std::max<int64_t>(1, kChunkBoxes / (s.N * s.C));
  const bool geo = mask[1] || mask[2];
  if (s.N * s.C * s.Q > 0 && (mask[0] || geo)) {
    for (int64_t q0 = 0; q0 < s.Q; q0 += step) {
      const int64_t m = std::min(step, s.Q - q0);
      Axis ax, ay;
      axes(s, q0, m, border, geo, ax, ay);
      const at::Tensor A = ax.L * ay.L;
      const at::Tensor live = (A > 0.0) & ax.ok & ay.ok;
      const at::Tensor inv = at::where(live, 1.0 / A, 0.0);
      const at::Tensor g = grad.narrow(2, q0, m);
      if (mask[0]) scatter(g_table, ld, ay.idx, ay.w, ax.idx, ax.w, g * inv);
      if (geo) {
        const at::Tensor V = contract(s.table, ld, ay.idx, ay.w, ax.idx, ax.w) * inv;
        const BoxGrads bg = box_grads(s.table, ld, ax, ay, V, inv);
        // a zero output gradient contributes nothing (not 0 * inf), as on the CPU
        const at::Tensor zero = at::zeros({}, g.options());
        auto sum_c = [&](const at::Tensor& d) {
          return at::where(live & (g != 0.0), g * d, zero).sum(1);
        };
        const double sx = 0.5 * static_cast<double>(s.W), sy = 0.5 * static_cast<double>(s.H);
        if (mask[1])
          g_grid.narrow(1, q0, m).copy_(at::stack({sum_c(bg.dc_x) * sx, sum_c(bg.dc_y) * sy}, -1));
        if (mask[2])
          g_half.narrow(1, q0, m).copy_(at::stack({sum_c(bg.dr_x) * sx, sum_c(bg.dr_y) * sy}, -1));
      }
    }
  }
  if (mask[0]) g_table = g_table.view(table.sizes()).to(table.scalar_type());
  if (mask[1]) g_grid = g_grid.view({s.N, s.Ho, s.Wo, 2});
  if (mask[2]) g_half = g_half.view({s.N, s.Ho, s.Wo, 2});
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
