// Schemas of the summed-area-table operators.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // S[..., i, j] = input[..., :i, :j].sum(); output (..., H+1, W+1) with a zero first row/column.
  m.def("sat(Tensor input, ScalarType? dtype=None, str algorithm='auto') -> Tensor");
  // Adjoint of sat: grad_input[..., i, j] = grad[..., i+1:, j+1:].sum().
  m.def("_sat_backward(Tensor grad) -> Tensor");
  // The ATen-op implementation used on devices without a native kernel.
  m.def("_sat_generic(Tensor input, ScalarType? dtype=None, str algorithm='auto') -> Tensor");
  m.def("_sat_backward_generic(Tensor grad) -> Tensor");
}
