// Schemas of the fused glossy environment lookup (torchsat.envmap.glossy_lookup's CPU path).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(torchsat, m) {
  // faces (N, 2, C, S, S) float32/float64 (envmap conventions), solid_angle (S, S) float64 (the
  // texel solid angles dw), directions (N, P, 3) and exponent (N, P), both float32 or both float64.
  // Builds the float64 SATs of [dw, L dw] of both faces (the second output, (N, 2, S+1, S+1, CP),
  // kept for the backward), then per direction: its Phong exponent gives a box on its own face
  // (and, within the seam band |z| < seam_band, on the other face too, blended by a smoothstep);
  // widths/weights give the concentric-box mixture. With a view ((N, 1, 3) or (N, P, 3)), the
  // directions are surface normals and each lookup is along the reflection of the view direction
  // (envmap.reflect). Returns ((N, C, P) in the dtype of faces, table).
  m.def(
      "_glossy_lookup(Tensor faces, Tensor solid_angle, Tensor directions, Tensor exponent, float extent, "
      "float seam_band, float min_box_texels, float max_half_angle, float min_den, float[] widths, "
      "float[] weights, Tensor? view=None) -> (Tensor, Tensor)");
  // Returns (grad_faces, grad_directions, grad_exponent) (no gradient for the view); outputs not
  // asked for by output_mask are empty tensors. faces is read for its shape and dtype only.
  m.def(
      "_glossy_lookup_backward(Tensor grad, Tensor faces, Tensor table, Tensor solid_angle, Tensor directions, "
      "Tensor exponent, float extent, float seam_band, float min_box_texels, float max_half_angle, "
      "float min_den, float[] widths, float[] weights, Tensor? view, bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
  // The same lookups with separable tents instead of boxes (the widths scale the tents' cones;
  // cpu/glossy_tent.h): the table is the second-order one, (N, 2, S+2, S+2, CP). CPU only (the
  // other devices run envmap.lookup._glossy_lookup_composite, tensor ops).
  m.def(
      "_glossy_tent_lookup(Tensor faces, Tensor solid_angle, Tensor directions, Tensor exponent, float extent, "
      "float seam_band, float min_box_texels, float max_half_angle, float min_den, float[] widths, "
      "float[] weights, Tensor? view=None) -> (Tensor, Tensor)");
  m.def(
      "_glossy_tent_lookup_backward(Tensor grad, Tensor faces, Tensor table, Tensor solid_angle, Tensor directions, "
      "Tensor exponent, float extent, float seam_band, float min_box_texels, float max_half_angle, "
      "float min_den, float[] widths, float[] weights, Tensor? view, bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
}
