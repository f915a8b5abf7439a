// box_filter with strip-local summed-area tables (the fast path of box_filter_kernel.cpp).
//
// A box of radius r <= R around pixel j reads table columns j - R .. j + R + 1 and rows likewise,
// and a box sum is a difference of table entries, so any origin will do: the table of a column
// strip [j0, j1) can start at column j0 - R, and only the 2R + 2 rows a row of boxes reads need to
// exist at a time. Each task (a strip, a band of rows, up to four channels that share their radii)
// keeps those rows in a ring, built one row ahead from the border-extended image (zero, replicate,
// reflect, wrap: the index maps of the extension, so boxes reaching outside the image need no
// border logic at all), with all channels of a cell in one vector. No image-sized table is ever
// written: the input is read once per strip (plus the strip's halo columns), the radii once, and
// the output written once.
//
// The backward pass does the same from the bottom up: the table rows for the radius gradients,
// and a ring of table-gradient rows that the boxes' adjoints scatter into and that a reverse SAT
// turns into image-gradient rows as soon as no box can reach them any more.
#pragma once

#include <ATen/core/Tensor.h>

#include <string>

#include "ops/common.h"
#include "ops/cpu/simd.h"

namespace torchsat {
namespace cpu {

// A strided (N, C, H, W) float64 or float32 radius map and its maximum.
struct RadiusMap {
  const void* p = nullptr;
  bool f32 = false;
  int64_t s0 = 0, s1 = 0, s2 = 0, s3 = 0;
  double max = 0.0;
  inline int64_t offset(int64_t n, int64_t c, int64_t i, int64_t j) const { return n * s0 + c * s1 + i * s2 + j * s3; }
  inline double operator()(int64_t n, int64_t c, int64_t i, int64_t j) const {
    const int64_t o = offset(n, c, i, j);
    return f32 ? static_cast<double>(static_cast<const float*>(p)[o]) : static_cast<const double*>(p)[o];
  }
};

struct LocalFilter {
  int64_t N = 0, C = 0, H = 0, W = 0;
  RadiusMap ry, rx;
  Border border = Border::Normalize;
  bool per_plane = false;  // radii constant over each plane (strides 0 along H and W)
  // The SIMD level of the call and the channels a task takes when the radii are shared by the
  // channels: 4, or 2 at the scalar level, whose 16-byte registers (x86-64 baseline, NEON) hold
  // no 4-lane float64 cell (GCC keeps such cells on the stack and builds every broadcast weight
  // there: store-forwarding stalls that made the scalar level's forward+backward 2x slower).
  Simd level = Simd::Scalar;
  int lanes() const { return level == Simd::Scalar ? 2 : 4; }
  // The strides of the image-shaped tensors (input, output, output gradient, image gradient,
  // derivatives): contiguous (C H W, H W, W, 1) or channels-last (H W C, 1, W C, C), set_layout.
  int64_t sn = 0, sc = 0, sh = 0, sw = 1;
  inline int64_t at(int64_t n, int64_t c, int64_t i, int64_t j) const { return n * sn + c * sc + i * sh + j * sw; }
  // The layout of `t` (N, C, H, W), contiguous or channels-last: every image-shaped tensor a
  // kernel reads or writes has it.
  void set_layout(const at::Tensor& t) {
    sn = t.stride(0);
    sc = t.stride(1);
    sh = t.stride(2);
    sw = t.stride(3);
  }
  bool channels_last() const { return sc == 1 && C > 1; }
  // Under zeros a per-plane box past both ends of an axis from every pixel sums the whole axis as
  // the half size n does (divided by its own length): the per-plane sums cap the half sizes' cells
  // at the axes' lengths (box_filter_plane.cpp), so that any size costs the same.
  double cap_x() const { return per_plane && border == Border::Zero ? static_cast<double>(W) : kNoCap; }
  double cap_y() const { return per_plane && border == Border::Zero ? static_cast<double>(H) : kNoCap; }
  static constexpr double kNoCap = 1e300;
};

// Whether box_filter may use the local tables (default true; false forces the image-sized table,
// for tests and benchmarks). Returns the previous setting.
bool set_local_tables(bool enabled);
bool local_tables_enabled();

// True when local tables are enabled and the radii suit them: up to kMaxLocalRadius always, larger
// ones while the rings of table rows (one a thread) take no more memory than the image-sized
// tables would; other boxes take the image-sized table. With `forward`, radii constant over each
// plane apply up to the image size as well (they take plane_filter_forward, whose cost per pixel
// does not grow with the box).
bool local_filter_applies(const LocalFilter& f, bool forward = false);

// Whether a per-pixel box_filter of an (N, C, H, W) image with radii up to (ry_max, rx_max),
// shared by the channels, takes the local tables at the current SIMD level and thread count
// (local_filter_applies, for the tests of the route).
bool local_tables_route(int64_t N, int64_t C, int64_t H, int64_t W, double ry_max, double rx_max);

// out = box_filter(x) for x (N, C, H, W) and out of its dtype and shape, both in f's layout; with vy and vx
// (float32 or float64 x only: tensors like out) also the derivatives dout/dry and dout/drx, the
// factors of the radius gradients (vy only: dout/dry + dout/drx, for one radius on both axes). Returns false when an input is not finite (or a float64 sum
// overflowed): the outputs are then incomplete and the caller takes the path that keeps non-finite
// values local.
bool local_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out, at::Tensor* vy = nullptr,
                          at::Tensor* vx = nullptr);

// out = box_filter(x) for radii constant over each plane (f.per_plane; x, out as above), by
// separable running sums (box_filter_plane.cpp). Returns false when an input is not finite (or a
// float64 sum overflowed): out is then incomplete, as above.
bool plane_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out);

// Whether table_filter_forward takes f: local tables enabled (set_local_tables), the zero
// extensions (zeros, normalize), and tables whose row offsets fit int32.
bool table_filter_applies(const LocalFilter& f);

// out = box_filter(x) (x, out, vy, vx as for local_filter_forward) from one image-sized table of
// channel cells a channel group, built once (box_filter_table.cpp): boxes of any size for the same
// reads, where the strip-local rings would outgrow the image-sized tables. Returns false when an
// input is not finite (or a float64 sum overflowed): the outputs are then not written.
bool table_filter_forward(const LocalFilter& f, const at::Tensor& x, at::Tensor& out, at::Tensor* vy = nullptr,
                          at::Tensor* vx = nullptr);

// gin = the image gradient of box_filter for the output gradient g (N, C, H, W) in f's layout,
// float32 or float64, gin of g's dtype and layout, from one image-sized table gradient of channel
// cells a channel group (box_filter_table.cpp): per-pixel boxes of any size under the zero
// extensions, the adjoint of table_filter_forward. Deterministic at any thread count.
void table_filter_backward(const LocalFilter& f, const at::Tensor& g, at::Tensor& gin);

// The route of a forward pass, as box_filter (or, with derivs, _box_filter_with_derivs) takes it:
// the strip-local rings or per-plane sums (local_filter_forward), the table of channel cells
// (table_filter_forward: per-pixel boxes above a radius measured per SIMD level, 126-224, or
// beyond the rings, under the zero
// extensions), or the image-sized float64 tables a plane.
enum class FilterRoute { Local, CellTable, Tables };
FilterRoute forward_route(const LocalFilter& f, bool derivs = false);

// The route of the image gradient of _box_filter_backward: the rings (local_filter_backward),
// the table of channel cells (table_filter_backward: per-pixel boxes above a radius measured per
// SIMD level, 126-160, or beyond the rings, under the zero extensions) or the image-sized float64
// tables a plane.
FilterRoute backward_route(const LocalFilter& f);

// forward_route (backward: backward_route) of a per-pixel box_filter of an (N, C, H, W) image with
// radii up to (ry_max, rx_max) shared by the channels, at the current SIMD level and thread
// count: "local", "cell table" or "tables" (for the tests of the route).
const char* route_name(int64_t N, int64_t C, int64_t H, int64_t W, double ry_max, double rx_max,
                       const std::string& border, bool backward);

// True when the radii are shared by all C (2..4) channels, one channel group per item: the
// backward can then sum the radius gradients over the channels itself (rsum below).
bool local_channel_sum(const LocalFilter& f);

// The gradients of box_filter for x and g (N, C, H, W) in f's layout, of one dtype, float32 or
// float64 (x is only read for the radius gradients): gin (g's dtype, f's layout) and gry, grx
// (float32 or float64), each (N, C, H, W) contiguous, or (N, 1, H, W) with rsum (the sums over the channels), or null
// when not wanted. Returns false when an input is not finite: the outputs are then incomplete.
bool local_filter_backward(const LocalFilter& f, const at::Tensor& x, const at::Tensor& g, at::Tensor* gin,
                           at::Tensor* gry, at::Tensor* grx, bool rsum = false);

}  // namespace cpu
}  // namespace torchsat
