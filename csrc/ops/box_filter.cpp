// Schemas of the fused spatially varying box filter.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // input (..., H, W) floating; radius_y / radius_x in pixels, broadcastable to input's shape.
  // table_dtype: the internal table dtype (default float64); offset: a constant subtracted before
  // summing and added back after (broadcastable to input.shape[:-2] + (1, 1)).
  m.def(
      "box_filter(Tensor input, Tensor radius_y, Tensor radius_x, str border='normalize', "
      "ScalarType? table_dtype=None, Tensor? offset=None) -> Tensor");
  // Returns (grad_input, grad_radius_y, grad_radius_x); radius gradients have the shapes of
  // radius_y and radius_x (summed over the dimensions they are broadcast along) and need `input`.
  // Outputs not asked for by output_mask are empty tensors.
  m.def(
      "_box_filter_backward(Tensor grad, Tensor? input, Tensor radius_y, Tensor radius_x, str border, "
      "bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
}
