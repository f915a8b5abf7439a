// Device-generic SAT built from ATen ops. It serves torchsat::sat and torchsat::_sat_backward on
// devices without a native kernel (CUDA, MPS, XPU), and is exposed as torchsat::_sat_generic /
// torchsat::_sat_backward_generic (CompositeImplicitAutograd) so that it can be tested on the CPU.
#include <ATen/ATen.h>
#include <ATen/native/Resize.h>
#include <torch/library.h>

#include "ops/box_checks.h"
#include "ops/common.h"

namespace torchsat {
namespace generic {

namespace {

// One doubling pass along `dim`: y[k] = x[k] + x[k - s] (0 where k - s < 0).
at::Tensor doubling_pass(const at::Tensor& x, int64_t dim, int64_t s) {
  const int64_t n = x.size(dim);
  at::Tensor shifted = at::zeros_like(x);
  shifted.narrow(dim, s, n - s).copy_(x.narrow(dim, 0, n - s));
  return x + shifted;
}

}  // namespace

at::Tensor sat_generic(const at::Tensor& input, c10::optional<at::ScalarType> dtype,
                       c10::string_view algorithm) {
  check_sat_input(input);
  const at::ScalarType out_dtype = sat_result_dtype(input.scalar_type(), dtype);
  const SatAlgorithm algo = parse_algorithm(algorithm);
  at::Tensor x = input.to(out_dtype);
  if (algo == SatAlgorithm::Doubling) {
    for (int64_t s = 1; s < x.size(-1); s <<= 1) x = doubling_pass(x, -1, s);
    for (int64_t s = 1; s < x.size(-2); s <<= 1) x = doubling_pass(x, -2, s);
  } else {
    x = x.cumsum(-1).cumsum(-2);
  }
  // a channels-last input gives a channels-last table, as on the CPU
  return at::constant_pad_nd(x, {1, 0, 1, 0}, 0).contiguous(result_format(input));
}

void sat_out_generic(const at::Tensor& input, c10::optional<at::ScalarType> dtype, c10::string_view algorithm,
                     at::Tensor& out) {
  check_sat_input(input);
  check_sat_out(input, out, sat_result_dtype(input.scalar_type(), dtype));
  const at::Tensor table = sat_generic(input, dtype, algorithm);
  at::native::resize_output(out, table.sizes());
  out.copy_(table);
}

at::Tensor sat_backward_generic(const at::Tensor& grad) {
  check_sat_grad(grad);
  const at::Tensor g = grad.narrow(-2, 1, grad.size(-2) - 1).narrow(-1, 1, grad.size(-1) - 1);
  return g.flip({-2, -1}).cumsum(-1).cumsum(-2).flip({-2, -1}).contiguous(result_format(grad));
}

TORCH_LIBRARY_IMPL(torchsat, CompositeImplicitAutograd, m) {
  m.impl("_sat_generic", &sat_generic);
  m.impl("_sat_backward_generic", &sat_backward_generic);
}

#define TORCHSAT_SAT_DEVICE(KEY)                    \
  TORCH_LIBRARY_IMPL(torchsat, KEY, m) {            \
    m.impl("sat", &sat_generic);                    \
    m.impl("sat.out", &sat_out_generic);            \
    m.impl("_sat_backward", &sat_backward_generic); \
  }
TORCHSAT_SAT_DEVICE(CUDA)
TORCHSAT_SAT_DEVICE(MPS)
TORCHSAT_SAT_DEVICE(XPU)

}  // namespace generic
}  // namespace torchsat
