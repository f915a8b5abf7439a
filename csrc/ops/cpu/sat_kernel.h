// CPU summed-area-table building blocks shared by the sat and box-filter kernels.
#pragma once

#include <ATen/core/Tensor.h>

#include "ops/common.h"

namespace torchsat {
namespace cpu {

// x: (P, H, W) with any strides; returns the contiguous padded table (P, H+1, W+1) of `out_dtype`.
at::Tensor sat_planes(const at::Tensor& x, at::ScalarType out_dtype, SatAlgorithm algorithm);

// The same into out, a contiguous (P, H+1, W+1) tensor of the table's dtype.
void sat_planes_into(const at::Tensor& x, at::Tensor& out, SatAlgorithm algorithm);

// g: (P, H+1, W+1) float32/float64; returns the contiguous reverse (suffix-sum) table (P, H, W):
// out[p, i, j] = sum_{a > i, b > j} g[p, a, b], the adjoint of sat_planes.
at::Tensor sat_backward_planes(const at::Tensor& g);

// Ask for transparent huge pages on a large, not yet touched buffer (Linux; a no-op elsewhere).
void advise_huge_pages(const at::Tensor& t);

}  // namespace cpu
}  // namespace torchsat
