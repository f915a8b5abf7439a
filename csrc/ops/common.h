// Shared argument checks and dtype rules for torchsat's operators.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Optional.h>

#include <string>

namespace torchsat {

// "torch.float32" etc., so that C++ and the Python fake kernels word their errors alike.
inline std::string dtype_name(at::ScalarType t) {
  return "torch." + std::string(c10::getDtypeNames(t).first);
}

// Output dtype of sat(input, dtype=...): float32/float64 keep their dtype, float16/bfloat16
// accumulate and return float32, integers and bool return exact int64. `requested` may only
// widen that default (float32 -> float64; integers -> float64).
inline at::ScalarType sat_result_dtype(at::ScalarType in, c10::optional<at::ScalarType> requested) {
  TORCH_CHECK(!at::isComplexType(in),
              "sat(): expected input to be a real floating, integer or bool tensor, but got ", dtype_name(in));
  at::ScalarType def;
  if (in == at::kFloat || in == at::kHalf || in == at::kBFloat16) {
    def = at::kFloat;
  } else if (in == at::kDouble) {
    def = at::kDouble;
  } else if (in == at::kByte || in == at::kChar || in == at::kShort || in == at::kInt ||
             in == at::kLong || in == at::kBool) {
    def = at::kLong;
  } else {
    TORCH_CHECK(false, "sat(): expected input dtype float16, bfloat16, float32, float64, uint8, int8, "
                "int16, int32, int64 or bool, but got ", dtype_name(in));
  }
  if (!requested.has_value() || *requested == def) {
    return def;
  }
  const at::ScalarType r = *requested;
  const bool ok = (def == at::kFloat && r == at::kDouble) || (def == at::kLong && r == at::kDouble);
  TORCH_CHECK(ok, "sat(): dtype must be None, ", dtype_name(def),
              def == at::kDouble ? "" : " or torch.float64", " for input dtype ", dtype_name(in),
              ", but got ", dtype_name(r));
  return r;
}

inline void check_sat_input(const at::Tensor& input) {
  TORCH_CHECK(input.dim() >= 2, "sat(): expected input with at least 2 dimensions (..., H, W), but got ",
              input.dim(), " dimension(s) with shape ", input.sizes());
}

// sat(input, out=out): out must be a tensor of the table's dtype on input's device (it is resized
// to the table's shape).
inline void check_sat_out(const at::Tensor& input, const at::Tensor& out, at::ScalarType table_dtype) {
  TORCH_CHECK(out.scalar_type() == table_dtype, "sat(): expected out of dtype ", dtype_name(table_dtype),
              " (the table's dtype for input dtype ", dtype_name(input.scalar_type()), "), but got ",
              dtype_name(out.scalar_type()));
  TORCH_CHECK(out.device() == input.device(), "sat(): expected out on the device of input (", input.device(),
              "), but got ", out.device());
}

inline void check_sat_grad(const at::Tensor& grad) {
  TORCH_CHECK(grad.dim() >= 2 && grad.size(-1) >= 1 && grad.size(-2) >= 1,
              "_sat_backward(): expected grad with at least 2 dimensions (..., H+1, W+1) and H+1, W+1 >= 1, "
              "but got shape ", grad.sizes());
  TORCH_CHECK(grad.scalar_type() == at::kFloat || grad.scalar_type() == at::kDouble,
              "_sat_backward(): expected grad of dtype float32 or float64, but got ", dtype_name(grad.scalar_type()));
}

enum class SatAlgorithm { Auto, Doubling };

inline SatAlgorithm parse_algorithm(c10::string_view algorithm) {
  if (algorithm == "auto") return SatAlgorithm::Auto;
  if (algorithm == "doubling") return SatAlgorithm::Doubling;
  TORCH_CHECK(false, "sat(): algorithm must be 'auto' or 'doubling', but got '",
              std::string(algorithm), "'");
}

// Border modes, named as PyTorch names them: Reflect mirrors without repeating the edge pixel
// (F.pad's "reflect", cv2's BORDER_REFLECT_101), Symmetric repeats it (numpy's "symmetric", scipy's
// "reflect"), Wrap is "circular". "zero" and "wrap" are accepted as aliases of "zeros" and
// "circular".
enum class Border { Zero, Normalize, Replicate, Reflect, Symmetric, Wrap };

inline Border parse_border(c10::string_view border, const char* fn) {
  if (border == "zeros" || border == "zero") return Border::Zero;
  if (border == "normalize") return Border::Normalize;
  if (border == "replicate") return Border::Replicate;
  if (border == "reflect") return Border::Reflect;
  if (border == "symmetric") return Border::Symmetric;
  if (border == "circular" || border == "wrap") return Border::Wrap;
  TORCH_CHECK(false, fn, "(): border must be one of 'zeros', 'normalize', 'replicate', 'reflect', "
              "'symmetric', 'circular' (or the aliases 'zero', 'wrap'), but got '", std::string(border), "'");
}

}  // namespace torchsat
