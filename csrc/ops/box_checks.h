// Argument checks of box_filter and the glossy lookup that do not read tensor values (box_sample's
// are in sample_checks.h):
// shared by the CPU kernels and the device-generic ones (csrc/ops/generic/), so that both raise
// the same error, word for word, for the same mistake.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ExpandUtils.h>

#include <array>
#include <cmath>
#include <vector>

#include "ops/common.h"

namespace torchsat {

// (N, C, H, W) views of (..., H, W) tensors.
inline at::Tensor to4d(const at::Tensor& t) {
  const int64_t d = t.dim();
  if (d == 2) return t.unsqueeze(0).unsqueeze(0);
  if (d == 3) return t.unsqueeze(0);
  if (d == 4) return t;
  int64_t lead = 1;
  for (int64_t k = 0; k < d - 3; ++k) lead *= t.size(k);
  return t.reshape({lead, t.size(-3), t.size(-2), t.size(-1)});
}

// Whether a tensor is 4-d, channels-last and not also contiguous (torchsat/_func.py's
// is_channels_last): box_filter then reads it as it is and gives channels-last results, as PyTorch
// ops keep the memory format.
inline bool is_channels_last(const at::Tensor& t) {
  return t.dim() == 4 && t.is_contiguous(at::MemoryFormat::ChannelsLast) && !t.is_contiguous();
}

// The memory format of the results of an op on `t`: channels-last for a channels-last `t`.
inline at::MemoryFormat result_format(const at::Tensor& t) {
  return is_channels_last(t) ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous;
}

// A radius or half size must be floating; finite and >= 0 is checked on its values
// (fail_nonnegative words the failure).
inline void check_floating_size(const at::Tensor& r, const char* fn, const char* name) {
  TORCH_CHECK(at::isFloatingType(r.scalar_type()), fn, "(): expected ", name, " to be a floating tensor, but got ",
              dtype_name(r.scalar_type()));
}

// The error for a radius or half size that is not finite (nonfinite) or negative (of this minimum).
[[noreturn]] inline void fail_nonnegative(const char* fn, const char* name, bool nonfinite, double minimum) {
  if (nonfinite) TORCH_CHECK(false, fn, "(): expected ", name, " to be finite and >= 0, but it contains NaN or Inf");
  TORCH_CHECK(false, fn, "(): expected ", name, " to be finite and >= 0, but got a minimum of ", minimum);
}

// input (..., H, W) floating; radius_y / radius_x floating, on input's device, broadcastable to it.
inline void check_filter_shapes(const at::Tensor& input, const at::Tensor& radius_y, const at::Tensor& radius_x,
                                const char* fn) {
  TORCH_CHECK(input.dim() >= 2, fn, "(): expected input with at least 2 dimensions (..., H, W), but got ",
              input.dim(), " dimension(s) with shape ", input.sizes());
  TORCH_CHECK(at::isFloatingType(input.scalar_type()), fn,
              "(): expected input of a floating dtype (float16, bfloat16, float32, float64), but got ",
              dtype_name(input.scalar_type()));
  for (const auto& [r, name] : {std::pair<const at::Tensor&, const char*>{radius_y, "radius_y"},
                                std::pair<const at::Tensor&, const char*>{radius_x, "radius_x"}}) {
    TORCH_CHECK(r.device() == input.device(), fn, "(): expected ", name, " on the device of input (",
                input.device(), "), but got ", r.device());
    TORCH_CHECK(at::is_expandable_to(r.sizes(), input.sizes()), fn, "(): expected ", name,
                " broadcastable to the input shape ", input.sizes(), ", but got shape ", r.sizes());
  }
}

// _box_filter_backward's optional arguments: the derivatives of _box_filter_with_derivs (deriv_y,
// and deriv_x for the radius_x gradient, of grad's shape), or else input for the radius gradients.
inline void check_filter_backward_args(const at::Tensor& grad, const c10::optional<at::Tensor>& input,
                                       const c10::optional<at::Tensor>& deriv_y,
                                       const c10::optional<at::Tensor>& deriv_x, std::array<bool, 3> mask,
                                       const char* fn) {
  if (deriv_y.has_value() || deriv_x.has_value()) {
    TORCH_CHECK(deriv_y.has_value(), fn, "(): expected deriv_y with deriv_x");
    TORCH_CHECK(!mask[2] || deriv_x.has_value(), fn, "(): expected deriv_x for the radius_x gradient");
    for (const auto& [d, name] : {std::pair<const c10::optional<at::Tensor>&, const char*>{deriv_y, "deriv_y"},
                                  std::pair<const c10::optional<at::Tensor>&, const char*>{deriv_x, "deriv_x"}}) {
      if (!d.has_value()) continue;
      TORCH_CHECK(d->sizes() == grad.sizes(), fn, "(): expected ", name, " of the grad shape ", grad.sizes(),
                  ", but got shape ", d->sizes());
      TORCH_CHECK(d->device() == grad.device() && at::isFloatingType(d->scalar_type()), fn, "(): expected ",
                  name, " to be a floating tensor on the device of grad");
    }
    return;
  }
  TORCH_CHECK(!(mask[1] || mask[2]) || input.has_value(), fn, "(): input is required for the radius gradients");
  if (input.has_value()) {
    TORCH_CHECK(input->sizes() == grad.sizes(), fn, "(): expected grad of the input shape ", input->sizes(),
                ", but got shape ", grad.sizes());
  }
}

// box_filter's table_dtype (None: float64) and offset (broadcastable to input.shape[:-2] + (1, 1));
// the offset's values are checked by the caller (check_offset_finite words the failure).
inline at::ScalarType check_table_dtype(c10::optional<at::ScalarType> table_dtype, at::ScalarType def) {
  const at::ScalarType tdt = table_dtype.value_or(def);
  TORCH_CHECK(tdt == at::kDouble || tdt == at::kFloat,
              "box_filter(): expected table_dtype None, torch.float32 or torch.float64, but got ", dtype_name(tdt));
  return tdt;
}

inline std::vector<int64_t> check_offset_shape(const at::Tensor& input, const at::Tensor& offset) {
  std::vector<int64_t> osz(input.sizes().begin(), input.sizes().end());
  osz[osz.size() - 1] = 1;
  osz[osz.size() - 2] = 1;
  TORCH_CHECK(offset.device() == input.device(), "box_filter(): expected offset on the device of input (",
              input.device(), "), but got ", offset.device());
  TORCH_CHECK(at::is_expandable_to(offset.sizes(), osz),
              "box_filter(): expected offset broadcastable to input.shape[:-2] + (1, 1) = ", at::IntArrayRef(osz),
              ", but got shape ", offset.sizes());
  TORCH_CHECK(offset.numel() == 0 || at::isfinite(offset).all().item<bool>(),
              "box_filter(): expected offset to be finite, but it contains NaN or Inf");
  return osz;
}

// The checks of _glossy_lookup / _glossy_lookup_backward (fn) on shapes, dtypes, devices and the
// scalar parameters.
inline void check_glossy_args(const at::Tensor& faces, const at::Tensor& solid_angle, const at::Tensor& directions,
                              const at::Tensor& exponent, double extent, double seam_band, double min_box_texels,
                              double max_half_angle, double min_den, at::ArrayRef<double> widths,
                              at::ArrayRef<double> weights, const c10::optional<at::Tensor>& view, const char* fn) {
  TORCH_CHECK(faces.dim() == 5 && faces.size(1) == 2 && faces.size(2) >= 1 && faces.size(3) >= 1 &&
                  faces.size(3) == faces.size(4),
              fn, "(): expected faces of shape (N, 2, C, S, S) with C >= 1 and S >= 1, but got shape ",
              faces.sizes());
  TORCH_CHECK(faces.scalar_type() == at::kFloat || faces.scalar_type() == at::kDouble, fn,
              "(): expected faces of dtype torch.float32 or torch.float64, but got ", dtype_name(faces.scalar_type()));
  const int64_t S = faces.size(3);
  TORCH_CHECK(solid_angle.dim() == 2 && solid_angle.size(0) == S && solid_angle.size(1) == S &&
                  solid_angle.scalar_type() == at::kDouble,
              fn, "(): expected solid_angle of shape (S, S) = (", S, ", ", S, ") and dtype torch.float64, but got ",
              solid_angle.sizes(), " ", dtype_name(solid_angle.scalar_type()));
  TORCH_CHECK(directions.dim() == 3 && directions.size(2) == 3 && directions.size(0) == faces.size(0), fn,
              "(): expected directions of shape (N, P, 3) with N = ", faces.size(0),
              " (the batch size of faces), but got shape ", directions.sizes());
  TORCH_CHECK(directions.scalar_type() == at::kFloat || directions.scalar_type() == at::kDouble, fn,
              "(): expected directions of dtype torch.float32 or torch.float64, but got ",
              dtype_name(directions.scalar_type()));
  TORCH_CHECK(exponent.scalar_type() == directions.scalar_type(), fn, "(): expected exponent of dtype ",
              dtype_name(directions.scalar_type()), " (the dtype of directions), but got ",
              dtype_name(exponent.scalar_type()));
  TORCH_CHECK(exponent.dim() == 2 && exponent.size(0) == directions.size(0) && exponent.size(1) == directions.size(1),
              fn, "(): expected exponent of shape (N, P) = (", directions.size(0), ", ", directions.size(1),
              "), but got shape ", exponent.sizes());
  TORCH_CHECK(faces.device() == directions.device() && directions.device() == exponent.device() &&
                  faces.device() == solid_angle.device(),
              fn, "(): expected faces, solid_angle, directions and exponent on the same device, but got ",
              faces.device(), ", ", solid_angle.device(), ", ", directions.device(), " and ", exponent.device());
  TORCH_CHECK(std::isfinite(extent) && extent > 0.0, fn, "(): expected extent > 0, but got ", extent);
  TORCH_CHECK(std::isfinite(seam_band) && seam_band >= 0.0 && seam_band < 1.0, fn,
              "(): expected seam_band in [0, 1), but got ", seam_band);
  TORCH_CHECK(std::isfinite(min_box_texels) && min_box_texels >= 0.0, fn,
              "(): expected min_box_texels >= 0, but got ", min_box_texels);
  TORCH_CHECK(max_half_angle > 0.0 && max_half_angle <= 1.5, fn, "(): expected max_half_angle in (0, 1.5], but got ",
              max_half_angle);
  TORCH_CHECK(min_den > 0.0, fn, "(): expected min_den > 0, but got ", min_den);
  TORCH_CHECK(widths.size() >= 1 && widths.size() <= 3 && weights.size() == widths.size(), fn,
              "(): expected 1 to 3 widths and as many weights, but got ", widths.size(), " widths and ",
              weights.size(), " weights");
  for (size_t k = 0; k < widths.size(); ++k)
    TORCH_CHECK(widths[k] > 0.0 && std::isfinite(weights[k]), fn, "(): expected widths > 0 and finite weights");
  if (view.has_value() && view->defined()) {
    const at::Tensor& v = *view;
    TORCH_CHECK(v.dim() == 3 && v.size(0) == directions.size(0) && v.size(2) == 3 &&
                    (v.size(1) == 1 || v.size(1) == directions.size(1)),
                fn, "(): expected view of shape (N, 1, 3) or (N, P, 3) = (", directions.size(0), ", ",
                directions.size(1), ", 3), but got shape ", v.sizes());
    TORCH_CHECK(v.scalar_type() == directions.scalar_type(), fn, "(): expected view of dtype ",
                dtype_name(directions.scalar_type()), " (the dtype of directions), but got ",
                dtype_name(v.scalar_type()));
    TORCH_CHECK(v.device() == directions.device(), fn, "(): expected view on the device of directions (",
                directions.device(), "), but got ", v.device());
  }
}

// The channels of the glossy table: C + 1 (dw, then L dw) padded to a multiple of the group width.
inline int64_t glossy_table_channels(int64_t C) {
  const int64_t group = C + 1 <= 4 ? 4 : 8;
  return (C + 1 + group - 1) / group * group;
}

// tent: the table of _glossy_tent_lookup (S + 2 nodes per axis instead of S + 1).
inline void check_glossy_backward(const at::Tensor& grad, const at::Tensor& table, int64_t N, int64_t C, int64_t P,
                                  int64_t S, bool tent = false) {
  const char* fn = tent ? "_glossy_tent_lookup_backward" : "_glossy_lookup_backward";
  TORCH_CHECK(grad.dim() == 3 && grad.size(0) == N && grad.size(1) == C && grad.size(2) == P, fn,
              "(): expected grad of shape (N, C, P) = (", N, ", ", C, ", ", P, "), but got shape ", grad.sizes());
  const int64_t M = tent ? S + 2 : S + 1;
  const std::vector<int64_t> tshape{N, 2, M, M, glossy_table_channels(C)};
  TORCH_CHECK(table.sizes() == at::IntArrayRef(tshape) && table.scalar_type() == at::kDouble, fn,
              "(): expected table of shape ", at::IntArrayRef(tshape), " and dtype torch.float64 (the second output of ",
              tent ? "_glossy_tent_lookup" : "_glossy_lookup", "), but got ", table.sizes(), " ",
              dtype_name(table.scalar_type()));
}

// _guided_filter and _guided_filter_backward: guide (N, Cg, H, W) with Cg 1 or 3, input (N, C, H, W),
// both float32 or both float64 on one device; radius He et al.'s r (finite, >= 0, r + 1 < H and W:
// the fused kernel's window never folds twice); eps (N,) floating, finite and > 0 (checked on its
// values by the kernel); border one the fused kernel has an adjoint of.
inline void check_guided_args(const at::Tensor& guide, const at::Tensor& input, double radius, const at::Tensor& eps,
                              Border border, const char* fn) {
  TORCH_CHECK(guide.dim() == 4 && input.dim() == 4, fn, "(): expected guide and input of 4 dimensions (N, C, H, W), "
              "but got shapes ", guide.sizes(), " and ", input.sizes());
  TORCH_CHECK(guide.size(1) == 1 || guide.size(1) == 3, fn, "(): expected guide with 1 or 3 channels, but got ",
              guide.size(1));
  TORCH_CHECK(guide.size(0) == input.size(0) && guide.size(2) == input.size(2) && guide.size(3) == input.size(3), fn,
              "(): expected guide and input with the same N, H and W, but got shapes ", guide.sizes(), " and ",
              input.sizes());
  TORCH_CHECK((guide.scalar_type() == at::kFloat || guide.scalar_type() == at::kDouble) &&
                  input.scalar_type() == guide.scalar_type(),
              fn, "(): expected guide and input both float32 or both float64, but got ",
              dtype_name(guide.scalar_type()), " and ", dtype_name(input.scalar_type()));
  TORCH_CHECK(input.device() == guide.device() && eps.device() == guide.device(), fn,
              "(): expected guide, input and eps on one device");
  TORCH_CHECK(std::isfinite(radius) && radius >= 0.0, fn, "(): expected radius to be finite and >= 0, but got ",
              radius);
  const double k1 = std::floor(radius) + 1.0;
  TORCH_CHECK(k1 < static_cast<double>(guide.size(2)) && k1 < static_cast<double>(guide.size(3)), fn,
              "(): expected floor(radius) + 1 < H and W, but got radius ", radius, " for H, W = ", guide.size(2), ", ",
              guide.size(3));
  TORCH_CHECK(eps.dim() == 1 && eps.size(0) == guide.size(0) && at::isFloatingType(eps.scalar_type()), fn,
              "(): expected eps to be a floating tensor of shape (N,) = (", guide.size(0), ",), but got ",
              dtype_name(eps.scalar_type()), " of shape ", eps.sizes());
  TORCH_CHECK(border == Border::Zero || border == Border::Normalize || border == Border::Reflect ||
                  border == Border::Symmetric,
              fn, "(): border must be one of 'zeros', 'normalize', 'reflect', 'symmetric'");
}

// _box_conv2d and _box_conv2d_backward: input (N, C, H, W) float32 or float64, params (C, F, 4)
// floating on input's device (finite, with x_max >= x_min - 1 and y_max >= y_min - 1: checked on
// its values by the kernel).
inline void check_box_conv_args(const at::Tensor& input, const at::Tensor& params, const char* fn) {
  TORCH_CHECK(input.dim() == 4, fn, "(): expected input of shape (N, C, H, W), but got ", input.sizes());
  TORCH_CHECK(input.scalar_type() == at::kFloat || input.scalar_type() == at::kDouble, fn,
              "(): expected input of dtype float32 or float64, but got ", dtype_name(input.scalar_type()));
  TORCH_CHECK(params.dim() == 3 && params.size(0) == input.size(1) && params.size(2) == 4, fn,
              "(): expected params of shape (C, F, 4) = (", input.size(1), ", F, 4), but got ", params.sizes());
  TORCH_CHECK(at::isFloatingType(params.scalar_type()) && params.device() == input.device(), fn,
              "(): expected params to be a floating tensor on the device of input");
}

}  // namespace torchsat
