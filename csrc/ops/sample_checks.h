// Argument checks of box_sample and _box_sample_backward that do not read tensor values, shared by
// the CPU kernel and the device-generic one (csrc/ops/generic/), so that both raise the same
// error, word for word, for the same mistake; and the shapes of a call (the two grid forms).
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ExpandUtils.h>

#include <vector>

#include "ops/common.h"

namespace torchsat {

// The shapes of a box_sample call. grid (Ng, Ho, Wo, 2): one box per position for all C channels
// (K = C, Kg = 1); grid (Ng, K, Ho, Wo, 2): per-channel grids, K = C F boxes per position, output
// channel k read from table channel k / F (Kg = K). Ng is N, or 1 for a grid shared by the batch.
struct SampleShape {
  int64_t N, C, H, W, Ho, Wo;
  int64_t K;   // output channels
  int64_t Kg;  // grid channels (1: one grid for all channels)
  int64_t F;   // output channels per table channel (per-channel grids; 1 otherwise)
  int64_t Ng;  // grid batch size (N, or 1)
  bool per_channel;
  // the output's grid shape (N, [K,] Ho, Wo, 2), to which half_size broadcasts
  std::vector<int64_t> full() const {
    if (per_channel) return {N, K, Ho, Wo, 2};
    return {N, Ho, Wo, 2};
  }
};

// table (N, C, H+1, W+1); grid (N or 1, Ho, Wo, 2) or (N or 1, K, Ho, Wo, 2) with K a multiple of C;
// half_size broadcastable to (N, Ho, Wo, 2) or (N, K, Ho, Wo, 2).
inline SampleShape check_sample_shapes(const at::Tensor& table, const at::Tensor& grid, const at::Tensor& half_size,
                                       const char* fn) {
  TORCH_CHECK(table.dim() == 4, fn, "(): expected table of shape (N, C, H+1, W+1), but got shape ",
              table.sizes());
  TORCH_CHECK(table.scalar_type() == at::kFloat || table.scalar_type() == at::kDouble, fn,
              "(): expected table of dtype torch.float32 or torch.float64, but got ",
              dtype_name(table.scalar_type()), " (build it with torchsat.sat(x, dtype=torch.float64))");
  TORCH_CHECK((grid.dim() == 4 || grid.dim() == 5) && grid.size(-1) == 2, fn,
              "(): expected grid of shape (N, Ho, Wo, 2) or (N, K, Ho, Wo, 2), but got shape ", grid.sizes());
  TORCH_CHECK(grid.scalar_type() == at::kFloat || grid.scalar_type() == at::kDouble, fn,
              "(): expected grid of dtype torch.float32 or torch.float64, but got ", dtype_name(grid.scalar_type()));
  TORCH_CHECK(half_size.scalar_type() == grid.scalar_type(), fn, "(): expected half_size of dtype ",
              dtype_name(grid.scalar_type()), " (the dtype of grid), but got ", dtype_name(half_size.scalar_type()));
  TORCH_CHECK(grid.size(0) == table.size(0) || grid.size(0) == 1, fn, "(): expected grid batch size ",
              table.size(0), " (the batch size of table) or 1, but got ", grid.size(0));
  TORCH_CHECK(table.device() == grid.device() && grid.device() == half_size.device(), fn,
              "(): expected table, grid and half_size on the same device, but got ", table.device(), ", ",
              grid.device(), " and ", half_size.device());
  TORCH_CHECK(table.size(2) >= 1 && table.size(3) >= 1, fn,
              "(): expected table of shape (N, C, H+1, W+1) with H+1 >= 1 and W+1 >= 1, but got shape ",
              table.sizes());
  SampleShape s;
  s.N = table.size(0);
  s.C = table.size(1);
  s.H = table.size(2) - 1;
  s.W = table.size(3) - 1;
  s.Ng = grid.size(0);
  s.per_channel = grid.dim() == 5;
  s.Ho = grid.size(-3);
  s.Wo = grid.size(-2);
  if (s.per_channel) {
    s.K = grid.size(1);
    s.Kg = s.K;
    TORCH_CHECK(s.C == 0 ? s.K == 0 : s.K % s.C == 0, fn,
                "(): expected per-channel grid (N, K, Ho, Wo, 2) with K a multiple of the table's C = ", s.C,
                " (K / C boxes per channel), but got K = ", s.K);
    s.F = s.C == 0 ? 1 : s.K / s.C;
  } else {
    s.K = s.C;
    s.Kg = 1;
    s.F = 1;
  }
  const std::vector<int64_t> full = s.full();
  TORCH_CHECK(at::is_expandable_to(half_size.sizes(), full), fn, "(): expected half_size broadcastable to ",
              s.per_channel ? "(N, K, Ho, Wo, 2) = " : "(N, Ho, Wo, 2) = ", at::IntArrayRef(full),
              ", but got shape ", half_size.sizes());
  const bool has_output = s.N * s.K * s.Ho * s.Wo > 0;
  TORCH_CHECK(!has_output || (table.size(2) >= 2 && table.size(3) >= 2), fn,
              "(): expected table of an image with H >= 1 and W >= 1 (table shape (N, C, H+1, W+1) with "
              "H+1, W+1 >= 2), but got shape ", table.sizes());
  return s;
}

// Whether half_size (broadcastable to s.full()) is shared by the batch: its gradient then comes
// back with batch size 1.
inline bool half_shared_by_batch(const at::Tensor& half_size, const SampleShape& s) {
  const int64_t rank = static_cast<int64_t>(s.full().size());
  return s.N != 1 && (half_size.dim() < rank || half_size.size(0) == 1);
}

// The shape of _box_sample_backward's half-size gradient: the output's grid shape, with batch size
// 1 when half_size is shared by the batch (the Python side sums it to half_size's shape).
inline std::vector<int64_t> half_grad_shape(const at::Tensor& half_size, const SampleShape& s) {
  std::vector<int64_t> shape = s.full();
  if (half_shared_by_batch(half_size, s)) shape[0] = 1;
  return shape;
}

inline void check_sample_grad(const at::Tensor& grad, const SampleShape& s) {
  TORCH_CHECK(grad.dim() == 4 && grad.size(0) == s.N && grad.size(1) == s.K && grad.size(2) == s.Ho &&
                  grad.size(3) == s.Wo,
              "_box_sample_backward(): expected grad of shape (N, ", s.per_channel ? "K" : "C",
              ", Ho, Wo) = (", s.N, ", ", s.K, ", ", s.Ho, ", ", s.Wo, "), but got shape ", grad.sizes());
}

}  // namespace torchsat
