// Schemas of the box-sampling operators (boxes at arbitrary centres, read from a padded SAT).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // table (N, C, H+1, W+1), grid (N, Ho, Wo, 2) centres (x, y) in grid_sample's normalised
  // coordinates (align_corners=False), half_size broadcastable to (N, Ho, Wo, 2) in the same units.
  m.def("box_sample(Tensor table, Tensor grid, Tensor half_size, str border='zeros') -> Tensor");
  // Returns (grad_table, grad_grid, grad_half_size); the half-size gradient has the full
  // (N, Ho, Wo, 2) shape. Outputs not asked for by output_mask are empty tensors.
  m.def(
      "_box_sample_backward(Tensor grad, Tensor table, Tensor grid, Tensor half_size, str border, "
      "bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
}
