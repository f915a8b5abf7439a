// Schemas of the box-sampling operators (boxes at arbitrary centres, read from a padded SAT).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // table (N, C, H+1, W+1), grid (N, Ho, Wo, 2) centres (x, y) in grid_sample's normalised
  // coordinates (align_corners=False), half_size broadcastable to (N, Ho, Wo, 2) in the same units.
  // Per-channel grids: grid (N, K, Ho, Wo, 2) with K = C F and half_size broadcastable to
  // (N, K, Ho, Wo, 2); output channel k reads table channel k / F. A grid of batch size 1 is shared
  // by the batch. Output (N, C, Ho, Wo), or (N, K, Ho, Wo) with per-channel grids.
  m.def("box_sample(Tensor table, Tensor grid, Tensor half_size, str border='zeros') -> Tensor");
  // Returns (grad_table, grad_grid, grad_half_size): the grid gradient has the grid's shape (summed
  // over the batch for a shared grid), the half-size gradient the output's grid shape
  // (N, [K,] Ho, Wo, 2), with batch size 1 when half_size is shared by the batch. Outputs not asked
  // for by output_mask are empty tensors.
  m.def(
      "_box_sample_backward(Tensor grad, Tensor table, Tensor grid, Tensor half_size, str border, "
      "bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
}
