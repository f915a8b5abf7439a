// Schemas of the summed-area-table operators.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // S[..., i, j] = input[..., :i, :j].sum(); output (..., H+1, W+1) with a zero first row/column.
  m.def("sat(Tensor input, ScalarType? dtype=None, str algorithm='auto') -> Tensor");
  // The same into a caller's buffer (resized to the table's shape), for loops that reuse it. It
  // returns nothing, the form torch.compile functionalizes for custom ops.
  m.def("sat.out(Tensor input, ScalarType? dtype=None, str algorithm='auto', *, Tensor(a!) out) -> ()");
  // Adjoint of sat: grad_input[..., i, j] = grad[..., i+1:, j+1:].sum().
  m.def("_sat_backward(Tensor grad) -> Tensor");
  // The ATen-op implementation used on devices without a native kernel.
  m.def("_sat_generic(Tensor input, ScalarType? dtype=None, str algorithm='auto') -> Tensor");
  m.def("_sat_backward_generic(Tensor grad) -> Tensor");
}
