// CPU kernels of torchsat::box_sample and torchsat::_box_sample_backward.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <limits>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/cpu/box_common.h"

namespace torchsat {
namespace cpu {

namespace {

struct SampleArgs {
  at::Tensor table, grid, half;  // table contiguous, grid/half (N, Ho, Wo, 2) double
  int64_t N, C, H, W, Ho, Wo;
};

SampleArgs check_sample_args(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
                             const char* fn) {
  check_sample_shapes(table, grid, half_size, fn);
  const std::vector<int64_t> full{grid.size(0), grid.size(1), grid.size(2), 2};
  SampleArgs a;
  a.N = table.size(0);
  a.C = table.size(1);
  a.H = table.size(2) - 1;
  a.W = table.size(3) - 1;
  a.Ho = grid.size(1);
  a.Wo = grid.size(2);
  a.half = checked_nonnegative(half_size, fn, "half_size").expand(full).contiguous();
  a.table = table.contiguous();
  a.grid = grid.to(at::kDouble).contiguous();
  return a;
}

// Pixel-space axes of output pixel q (flat index into (N, Ho, Wo)).
inline bool interior_of(const SampleArgs& a, const double* grid, const double* half, int64_t q, InteriorBox& ib) {
  const double W = static_cast<double>(a.W), H = static_cast<double>(a.H);
  return ib.init(a.W, a.H, (grid[2 * q] + 1.0) * 0.5 * W, half[2 * q] * 0.5 * W, (grid[2 * q + 1] + 1.0) * 0.5 * H,
                 half[2 * q + 1] * 0.5 * H);
}

inline bool make_axes(const SampleArgs& a, const double* grid, const double* half, int64_t q, Border border,
                      bool grads, Axis& ax, Axis& ay) {
  const double gx = grid[2 * q], gy = grid[2 * q + 1];
  const double hx = half[2 * q], hy = half[2 * q + 1];
  const double W = static_cast<double>(a.W), H = static_cast<double>(a.H);
  const bool okx = make_axis(ax, (gx + 1.0) * 0.5 * W, hx * 0.5 * W, a.W, border, grads);
  const bool oky = make_axis(ay, (gy + 1.0) * 0.5 * H, hy * 0.5 * H, a.H, border, grads);
  return okx && oky;
}

at::Tensor box_sample_cpu(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
                          c10::string_view border_name) {
  const Border border = parse_border(border_name, "box_sample");
  SampleArgs a = check_sample_args(table, grid, half_size, "box_sample");
  at::Tensor out = at::empty({a.N, a.C, a.Ho, a.Wo}, table.options());
  if (out.numel() == 0) return out;
  const double* gp = a.grid.const_data_ptr<double>();
  const double* hp = a.half.const_data_ptr<double>();
  const int64_t ld = a.W + 1, plane = (a.H + 1) * ld, HWo = a.Ho * a.Wo;
  AT_DISPATCH_FLOATING_TYPES(a.table.scalar_type(), "box_sample_cpu", [&] {
    const scalar_t* tp = a.table.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, a.N * HWo, 256, [&](int64_t q0, int64_t q1) {
      Axis ax, ay;
      InteriorBox ib;
      for (int64_t q = q0; q < q1; ++q) {
        const int64_t n = q / HWo, s = q % HWo;
        if (interior_of(a, gp, hp, q, ib)) {
          for (int64_t c = 0; c < a.C; ++c)
            op[(n * a.C + c) * HWo + s] = static_cast<scalar_t>(ib.mean(tp + (n * a.C + c) * plane, ld));
          continue;
        }
        const bool ok = make_axes(a, gp, hp, q, border, false, ax, ay);
        const double A = ax.L * ay.L;
        for (int64_t c = 0; c < a.C; ++c) {
          double v;
          if (!ok) {
            v = std::numeric_limits<double>::quiet_NaN();
          } else {
            v = A > 0.0 ? contract(tp + (n * a.C + c) * plane, ld, ay.D, ax.D) / A : 0.0;
          }
          op[(n * a.C + c) * HWo + s] = static_cast<scalar_t>(v);
        }
      }
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_sample_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
    c10::string_view border_name, std::array<bool, 3> mask) {
  const Border border = parse_border(border_name, "_box_sample_backward");
  SampleArgs a = check_sample_args(table, grid, half_size, "_box_sample_backward");
  check_sample_grad(grad_in, table, grid);
  const at::Tensor grad = grad_in.to(table.scalar_type()).contiguous();
  at::Tensor g_table = mask[0] ? at::zeros(table.sizes(), table.options()) : at::empty({0}, table.options());
  at::Tensor g_grid = mask[1] ? at::zeros({a.N, a.Ho, a.Wo, 2}, grid.options()) : at::empty({0}, grid.options());
  at::Tensor g_half = mask[2] ? at::zeros({a.N, a.Ho, a.Wo, 2}, grid.options()) : at::empty({0}, grid.options());
  if (a.N * a.C * a.Ho * a.Wo == 0) return {g_table, g_grid, g_half};
  const double* gp = a.grid.const_data_ptr<double>();
  const double* hp = a.half.const_data_ptr<double>();
  const int64_t ld = a.W + 1, plane = (a.H + 1) * ld, HWo = a.Ho * a.Wo;
  AT_DISPATCH_FLOATING_TYPES(a.table.scalar_type(), "box_sample_backward_cpu", [&] {
    using table_t = scalar_t;
    const table_t* tp = a.table.const_data_ptr<table_t>();
    const table_t* dp = grad.const_data_ptr<table_t>();
    if (mask[0]) {
      // Each (n, c) plane of the table gradient is owned by one task: no races, fixed order.
      table_t* gt = g_table.mutable_data_ptr<table_t>();
      at::parallel_for(0, a.N * a.C, 1, [&](int64_t p0, int64_t p1) {
        Axis ax, ay;
        InteriorBox ib;
        for (int64_t p = p0; p < p1; ++p) {
          const int64_t n = p / a.C;
          for (int64_t s = 0; s < HWo; ++s) {
            const double g = static_cast<double>(dp[p * HWo + s]);
            if (g == 0.0) continue;
            if (interior_of(a, gp, hp, n * HWo + s, ib)) {
              ib.scatter(gt + p * plane, ld, g / (ib.Lx * ib.Ly));
              continue;
            }
            if (!make_axes(a, gp, hp, n * HWo + s, border, false, ax, ay)) continue;
            const double A = ax.L * ay.L;
            if (A > 0.0) scatter(gt + p * plane, ld, ay.D, ax.D, g / A);
          }
        }
      });
    }
    if (mask[1] || mask[2]) {
      AT_DISPATCH_FLOATING_TYPES(grid.scalar_type(), "box_sample_backward_grid", [&] {
        using grid_t = scalar_t;
        grid_t* ggp = mask[1] ? g_grid.mutable_data_ptr<grid_t>() : nullptr;
        grid_t* ghp = mask[2] ? g_half.mutable_data_ptr<grid_t>() : nullptr;
        const double sx = 0.5 * static_cast<double>(a.W), sy = 0.5 * static_cast<double>(a.H);
        at::parallel_for(0, a.N * HWo, 64, [&](int64_t q0, int64_t q1) {
          Axis ax, ay;
          InteriorBox ib;
          for (int64_t q = q0; q < q1; ++q) {
            const int64_t n = q / HWo, s = q % HWo;
            const bool interior = interior_of(a, gp, hp, q, ib);
            if (!interior && !make_axes(a, gp, hp, q, border, true, ax, ay)) continue;
            const double A = interior ? ib.Lx * ib.Ly : ax.L * ay.L;
            if (!(A > 0.0)) continue;
            double gcx = 0, gcy = 0, grx = 0, gry = 0;
            for (int64_t c = 0; c < a.C; ++c) {
              const double g = static_cast<double>(dp[(n * a.C + c) * HWo + s]);
              if (g == 0.0) continue;
              const table_t* t = tp + (n * a.C + c) * plane;
              BoxGrad bg;
              if (interior) {
                bg = ib.grad(t, ld);
              } else {
                const double V = contract(t, ld, ay.D, ax.D) / A;
                bg = box_grad(t, ld, ax, ay, V * A, V);
              }
              gcx += g * bg.dc_x;
              gcy += g * bg.dc_y;
              grx += g * bg.dr_x;
              gry += g * bg.dr_y;
            }
            if (ggp) {
              ggp[2 * q] = static_cast<grid_t>(gcx * sx);
              ggp[2 * q + 1] = static_cast<grid_t>(gcy * sy);
            }
            if (ghp) {
              ghp[2 * q] = static_cast<grid_t>(grx * sx);
              ghp[2 * q + 1] = static_cast<grid_t>(gry * sy);
            }
          }
        });
      });
    }
  });
  return {g_table, g_grid, g_half};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchsat, CPU, m) {
  m.impl("box_sample", &box_sample_cpu);
  m.impl("_box_sample_backward", &box_sample_backward_cpu);
}

}  // namespace cpu
}  // namespace torchsat
