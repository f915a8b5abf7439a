// Schemas of the fused spatially varying box filter.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // input (..., H, W) floating; radius_y / radius_x in pixels, broadcastable to input's shape.
  // table_dtype: the internal table dtype (default float64); offset: a constant subtracted before
  // summing and added back after (broadcastable to input.shape[:-2] + (1, 1)).
  m.def(
      "box_filter(Tensor input, Tensor radius_y, Tensor radius_x, str border='normalize', "
      "ScalarType? table_dtype=None, Tensor? offset=None) -> Tensor");
  // box_filter with the default float64 table, and the derivatives d(output)/d(radius_y) and
  // d(output)/d(radius_x) per element (input's shape; float64 for float64 input, else float32):
  // what the radius gradients of a training step need, computed from the same table reads. With
  // radius_x None, radius_y is the radius of both axes and the second output is the derivative
  // with respect to it (the sum of the two), the third an empty tensor.
  m.def(
      "_box_filter_with_derivs(Tensor input, Tensor radius_y, Tensor? radius_x, str border='normalize') -> "
      "(Tensor, Tensor, Tensor)");
  // Returns (grad_input, grad_radius_y, grad_radius_x); radius gradients have the shapes of
  // radius_y and radius_x (summed over the dimensions they are broadcast along) and need `input`,
  // or the derivatives of _box_filter_with_derivs (deriv_y, and deriv_x for grad_radius_x: then
  // grad * deriv, summed).
  // Outputs not asked for by output_mask are empty tensors.
  m.def(
      "_box_filter_backward(Tensor grad, Tensor? input, Tensor radius_y, Tensor radius_x, str border, "
      "bool[3] output_mask, Tensor? deriv_y=None, Tensor? deriv_x=None) -> (Tensor, Tensor, Tensor)");
}
