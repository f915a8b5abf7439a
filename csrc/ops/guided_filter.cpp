// Schemas of the fused guided filter (torchsat.guided_filter's CPU fast path).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // He et al.'s guided filter of input (N, C, H, W) steered by guide (N, Cg, H, W), Cg 1 or 3: every
  // window of (2 radius + 1) pixels (box_filter radius radius + 0.5), eps (N,) per sample. One pass
  // over the image per task: no statistic or coefficient plane is written to memory.
  m.def("_guided_filter(Tensor guide, Tensor input, float radius, Tensor eps, str border='reflect') -> Tensor");
  // The gradients of _guided_filter for guide, input and eps (the outputs output_mask leaves out
  // are empty tensors).
  m.def(
      "_guided_filter_backward(Tensor grad, Tensor guide, Tensor input, float radius, Tensor eps, str border, "
      "bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
}
