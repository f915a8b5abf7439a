// Schemas of the fused box convolution (torchsat.nn.box_conv2d's CPU fast path).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // Box convolution (Burkov and Lempitsky 2018) of input (N, C, H, W) with params (C, F, 4) =
  // (x_min, x_max, y_min, y_max) per channel and filter: output channel c F + f sums the
  // zero-extended channel c over rows [i + x_min, i + x_max + 1] and columns
  // [j + y_min, j + y_max + 1] (divided by the box area when normalized; a box of size 0 then
  // gives its limit, the pixel under it).
  m.def("_box_conv2d(Tensor input, Tensor params, bool normalized) -> Tensor");
  // The gradients of _box_conv2d for input and params (an output output_mask leaves out is an
  // empty tensor).
  m.def(
      "_box_conv2d_backward(Tensor grad, Tensor input, Tensor params, bool normalized, bool[2] output_mask) -> "
      "(Tensor, Tensor)");
  // The tangent of _box_conv2d for a tangent t_params of params (the forward-mode derivative with
  // respect to the box edges; the one of the input is _box_conv2d of its tangent).
  m.def("_box_conv2d_jvp(Tensor input, Tensor params, Tensor t_params, bool normalized) -> Tensor");
}
