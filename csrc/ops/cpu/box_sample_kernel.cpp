// CPU kernels of torchsat::box_sample and torchsat::_box_sample_backward.
//
// Two grid forms (box_checks.h): one grid (N, Ho, Wo, 2) for all channels, whose boxes are set up
// once per position and read from every channel; and per-channel grids (N, K, Ho, Wo, 2), K = C F,
// whose output channel k reads table channel k / F with its own box. A grid of batch size 1 is
// shared by the batch; half sizes broadcast. Neither the grid, the half sizes nor the incoming
// gradient is expanded or copied to the output's size: they are read through their strides.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <limits>
#include <vector>

#include "ops/box_checks.h"
#include "ops/common.h"
#include "ops/sample_checks.h"
#include "ops/cpu/box_common.h"

namespace torchsat {
namespace cpu {

namespace {

struct SampleArgs {
  SampleShape s;
  at::Tensor table;  // contiguous
  at::Tensor grid;   // (Ng, Kg, Ho * Wo, 2) contiguous, in its dtype
  at::Tensor half;   // float64 (N, Kg, Ho, Wo, 2) view of the checked half sizes (strides may be 0)
  int64_t g_n = 0;   // grid batch stride in elements (0: shared by the batch)
  int64_t h_n = 0, h_k = 0, h_s = 0, h_c = 0;  // half strides: batch, grid channel, position, component
  double W = 0, H = 0;
};

SampleArgs check_sample_args(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
                             const char* fn) {
  SampleArgs a;
  a.s = check_sample_shapes(table, grid, half_size, fn);
  const SampleShape& s = a.s;
  a.W = static_cast<double>(s.W);
  a.H = static_cast<double>(s.H);
  a.table = table.contiguous();
  a.grid = grid.contiguous().view({s.Ng, s.Kg, s.Ho * s.Wo, 2});
  a.g_n = s.Ng == 1 ? 0 : s.Kg * s.Ho * s.Wo * 2;
  at::Tensor h = checked_nonnegative(half_size, fn, "half_size").expand(s.full());
  if (!s.per_channel) h = h.unsqueeze(1);  // (N, 1, Ho, Wo, 2)
  // the two spatial dims as one position index (a copy only when their strides do not allow it)
  if (s.Ho > 1 && s.Wo > 1 && h.stride(2) != s.Wo * h.stride(3)) h = h.contiguous();
  a.half = h;
  a.h_n = h.stride(0);
  a.h_k = h.stride(1);
  a.h_s = s.Wo == 1 ? h.stride(2) : h.stride(3);
  a.h_c = h.stride(4);
  return a;
}

// The box of lookup (n, kg, position p): centre and half size in pixels.
struct PixelBox {
  double cx, rx, cy, ry;
};

template <typename grid_t>
inline PixelBox pixel_box(const SampleArgs& a, const grid_t* gp, const double* hp, int64_t n, int64_t kg,
                          int64_t p, int64_t HWo) {
  const grid_t* g = gp + n * a.g_n + (kg * HWo + p) * 2;
  const double* h = hp + n * a.h_n + kg * a.h_k + p * a.h_s;
  const double gx = static_cast<double>(g[0]), gy = static_cast<double>(g[1]);
  return {(gx + 1.0) * 0.5 * a.W, h[0] * 0.5 * a.W, (gy + 1.0) * 0.5 * a.H, h[a.h_c] * 0.5 * a.H};
}

inline bool interior_of(const SampleArgs& a, const PixelBox& b, InteriorBox& ib) {
  return ib.init(a.s.W, a.s.H, b.cx, b.rx, b.cy, b.ry);
}

inline bool make_axes(const SampleArgs& a, const PixelBox& b, Border border, bool grads, Axis& ax, Axis& ay) {
  const bool okx = make_axis(ax, b.cx, b.rx, a.s.W, border, grads);
  const bool oky = make_axis(ay, b.cy, b.ry, a.s.H, border, grads);
  return okx && oky;
}

// The box mean of one plane (the general path; the interior one is ib.mean).
template <typename T>
inline double general_mean(const T* plane, int64_t ld, bool ok, const Axis& ax, const Axis& ay) {
  if (!ok) return std::numeric_limits<double>::quiet_NaN();
  const double A = ax.L * ay.L;
  return A > 0.0 ? contract(plane, ld, ay.D, ax.D) / A : 0.0;
}

at::Tensor box_sample_cpu(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
                          c10::string_view border_name) {
  const Border border = parse_border(border_name, "box_sample");
  const SampleArgs a = check_sample_args(table, grid, half_size, "box_sample");
  const SampleShape& sh = a.s;
  at::Tensor out = at::empty({sh.N, sh.K, sh.Ho, sh.Wo}, table.options());
  if (out.numel() == 0) return out;
  const double* hp = a.half.const_data_ptr<double>();
  const int64_t ld = sh.W + 1, plane = (sh.H + 1) * ld, HWo = sh.Ho * sh.Wo;
  AT_DISPATCH_FLOATING_TYPES(a.table.scalar_type(), "box_sample_cpu", [&] {
    using table_t = scalar_t;
    const table_t* tp = a.table.const_data_ptr<table_t>();
    table_t* op = out.mutable_data_ptr<table_t>();
    AT_DISPATCH_FLOATING_TYPES(a.grid.scalar_type(), "box_sample_cpu_grid", [&] {
      const scalar_t* gp = a.grid.const_data_ptr<scalar_t>();
      if (sh.per_channel) {
        // one box per output element: (n, k, p), table plane (n, k / F)
        at::parallel_for(0, sh.N * sh.K * HWo, 256, [&](int64_t q0, int64_t q1) {
          Axis ax, ay;
          InteriorBox ib;
          int64_t p = q0 % HWo, nk = q0 / HWo, n = nk / sh.K, k = nk % sh.K;
          const table_t* t = tp + (n * sh.C + k / sh.F) * plane;
          for (int64_t q = q0; q < q1; ++q) {
            if (p == HWo) {  // the next output plane
              p = 0;
              ++nk;
              n = nk / sh.K;
              k = nk % sh.K;
              t = tp + (n * sh.C + k / sh.F) * plane;
            }
            const PixelBox b = pixel_box(a, gp, hp, n, k, p, HWo);
            double v;
            if (interior_of(a, b, ib)) {
              v = ib.mean(t, ld);
            } else {
              const bool ok = make_axes(a, b, border, false, ax, ay);
              v = general_mean(t, ld, ok, ax, ay);
            }
            op[q] = static_cast<table_t>(v);
            ++p;
          }
        });
        return;
      }
      // one box per position, read from every channel
      at::parallel_for(0, sh.N * HWo, 256, [&](int64_t q0, int64_t q1) {
        Axis ax, ay;
        InteriorBox ib;
        for (int64_t q = q0; q < q1; ++q) {
          const int64_t n = q / HWo, p = q % HWo;
          const PixelBox b = pixel_box(a, gp, hp, n, 0, p, HWo);
          if (interior_of(a, b, ib)) {
            for (int64_t c = 0; c < sh.C; ++c)
              op[(n * sh.C + c) * HWo + p] = static_cast<table_t>(ib.mean(tp + (n * sh.C + c) * plane, ld));
            continue;
          }
          const bool ok = make_axes(a, b, border, false, ax, ay);
          for (int64_t c = 0; c < sh.C; ++c)
            op[(n * sh.C + c) * HWo + p] =
                static_cast<table_t>(general_mean(tp + (n * sh.C + c) * plane, ld, ok, ax, ay));
        }
      });
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> box_sample_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
    c10::string_view border_name, std::array<bool, 3> mask) {
  const Border border = parse_border(border_name, "_box_sample_backward");
  const SampleArgs a = check_sample_args(table, grid, half_size, "_box_sample_backward");
  const SampleShape& sh = a.s;
  check_sample_grad(grad_in, sh);
  const int64_t ld = sh.W + 1, plane = (sh.H + 1) * ld, HWo = sh.Ho * sh.Wo;
  // the incoming gradient through its strides (the gradient of a sum is one expanded value)
  at::Tensor grad = grad_in.to(table.scalar_type());
  if (sh.Ho > 1 && sh.Wo > 1 && grad.stride(2) != sh.Wo * grad.stride(3)) grad = grad.contiguous();
  const int64_t d_n = grad.stride(0), d_k = grad.stride(1), d_s = sh.Wo == 1 ? grad.stride(2) : grad.stride(3);
  const bool half_shared = half_shared_by_batch(half_size, sh);
  at::Tensor g_table = mask[0] ? at::zeros(table.sizes(), table.options()) : at::empty({0}, table.options());
  at::Tensor g_grid = mask[1] ? at::zeros(grid.sizes(), grid.options()) : at::empty({0}, grid.options());
  at::Tensor g_half = mask[2] ? at::zeros(half_grad_shape(half_size, sh), grid.options()) : at::empty({0}, grid.options());
  if (sh.N * sh.K * HWo == 0) return {g_table, g_grid, g_half};
  const double* hp = a.half.const_data_ptr<double>();
  AT_DISPATCH_FLOATING_TYPES(a.table.scalar_type(), "box_sample_backward_cpu", [&] {
    using table_t = scalar_t;
    const table_t* tp = a.table.const_data_ptr<table_t>();
    const table_t* dp = grad.const_data_ptr<table_t>();
    auto dval = [&](int64_t n, int64_t k, int64_t p) { return static_cast<double>(dp[n * d_n + k * d_k + p * d_s]); };
    AT_DISPATCH_FLOATING_TYPES(a.grid.scalar_type(), "box_sample_backward_grid", [&] {
      using grid_t = scalar_t;
      const grid_t* gp = a.grid.const_data_ptr<grid_t>();
      if (mask[0]) {
        // Each (n, c) plane of the table gradient is owned by one task: no races, fixed order.
        table_t* gt = g_table.mutable_data_ptr<table_t>();
        at::parallel_for(0, sh.N * sh.C, 1, [&](int64_t p0, int64_t p1) {
          Axis ax, ay;
          InteriorBox ib;
          for (int64_t pl = p0; pl < p1; ++pl) {
            const int64_t n = pl / sh.C, c = pl % sh.C;
            // the output channels read from this plane and their grid channels
            const int64_t k0 = sh.per_channel ? c * sh.F : c, k1 = sh.per_channel ? k0 + sh.F : c + 1;
            for (int64_t k = k0; k < k1; ++k) {
              const int64_t kg = sh.per_channel ? k : 0;
              for (int64_t p = 0; p < HWo; ++p) {
                const double g = dval(n, k, p);
                if (g == 0.0) continue;
                const PixelBox b = pixel_box(a, gp, hp, n, kg, p, HWo);
                if (interior_of(a, b, ib)) {
                  ib.scatter(gt + pl * plane, ld, g / (ib.Lx * ib.Ly));
                  continue;
                }
                if (!make_axes(a, b, border, false, ax, ay)) continue;
                const double A = ax.L * ay.L;
                if (A > 0.0) scatter(gt + pl * plane, ld, ay.D, ax.D, g / A);
              }
            }
          }
        });
      }
      if (!(mask[1] || mask[2])) return;
      // Tasks own grid positions (kg, p) and loop over the batch, so that gradients of a grid or
      // half size shared by the batch are summed in a fixed order, without races.
      grid_t* ggp = mask[1] ? g_grid.mutable_data_ptr<grid_t>() : nullptr;
      grid_t* ghp = mask[2] ? g_half.mutable_data_ptr<grid_t>() : nullptr;
      const double sx = 0.5 * a.W, sy = 0.5 * a.H;
      const int64_t gg_n = sh.Ng == 1 ? 0 : sh.Kg * HWo * 2, gh_n = half_shared ? 0 : sh.Kg * HWo * 2;
      at::parallel_for(0, sh.Kg * HWo, 64, [&](int64_t q0, int64_t q1) {
        Axis ax, ay;
        InteriorBox ib;
        const int64_t m = q1 - q0;
        // Outputs shared by the batch accumulate the batch sum in acc; per-sample ones are
        // written after each sample from one (acc itself when nothing is summed).
        const bool grid_sum = gg_n == 0, half_sum = gh_n == 0;
        const bool sum_any = (mask[1] && grid_sum) || (mask[2] && half_sum);
        const bool per_any = (mask[1] && !grid_sum) || (mask[2] && !half_sum);
        std::vector<double> acc(sum_any ? 4 * m : 0, 0.0), one(per_any ? 4 * m : 0, 0.0);
        auto flush = [&](const std::vector<double>& v, int64_t n, bool sums) {
          for (int64_t i = 0; i < m; ++i) {
            const double* x = &v[4 * i];
            const int64_t o = (q0 + i) * 2;
            if (ggp && grid_sum == sums) {
              ggp[n * gg_n + o] = static_cast<grid_t>(x[0] * sx);
              ggp[n * gg_n + o + 1] = static_cast<grid_t>(x[1] * sy);
            }
            if (ghp && half_sum == sums) {
              ghp[n * gh_n + o] = static_cast<grid_t>(x[2] * sx);
              ghp[n * gh_n + o + 1] = static_cast<grid_t>(x[3] * sy);
            }
          }
        };
        for (int64_t n = 0; n < sh.N; ++n) {
          double* cur = per_any ? one.data() : acc.data();
          for (int64_t i = 0; i < m; ++i) {
            const int64_t q = q0 + i, kg = q / HWo, p = q % HWo;
            const PixelBox b = pixel_box(a, gp, hp, n, kg, p, HWo);
            const bool interior = interior_of(a, b, ib);
            if (!interior && !make_axes(a, b, border, true, ax, ay)) continue;
            const double A = interior ? ib.Lx * ib.Ly : ax.L * ay.L;
            if (!(A > 0.0)) continue;
            double gcx = 0, gcy = 0, grx = 0, gry = 0;
            // the output channels of this grid channel: k = kg (per-channel), or all C
            const int64_t k0 = sh.per_channel ? kg : 0, k1 = sh.per_channel ? kg + 1 : sh.C;
            for (int64_t k = k0; k < k1; ++k) {
              const double g = dval(n, k, p);
              if (g == 0.0) continue;
              const table_t* t = tp + (n * sh.C + k / sh.F) * plane;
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
            double* v = &cur[4 * i];
            v[0] += gcx;
            v[1] += gcy;
            v[2] += grx;
            v[3] += gry;
          }
          if (per_any) {
            flush(one, n, false);
            if (sum_any)
              for (int64_t i = 0; i < 4 * m; ++i) acc[i] += one[i];
            std::fill(one.begin(), one.end(), 0.0);
          }
        }
        if (sum_any) flush(acc, 0, true);
      });
    });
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
