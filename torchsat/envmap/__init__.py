r"""Glossy environmental reflections from dual-paraboloid maps and summed-area tables.

This module implements the application of Hensley, Scheuermann, Singh and Lastra, "Interactive
Summed-Area Table Generation for Glossy Environmental Reflections" (SIGGRAPH 2005 sketch): an
environment stored as the two faces of a dual-paraboloid map (Heidrich & Seidel 1998), a
summed-area table (SAT) built for each face at every call, and glossy reflections read from it
with one box per lookup whose size comes from the glossiness. Everything is differentiable with
respect to the environment, the glossiness and the directions (hence the normals).

Conventions (used by every function here):

* **World axes.** Right-handed, ``+y`` up. A camera with the default orientation looks along
  ``-z`` with ``+x`` to its right (the OpenGL convention used by :mod:`examples`).
* **Equirectangular (latitude-longitude) maps** are ``(N, C, H, 2H)``. Texel ``(i, j)`` has
  polar angle ``theta = pi (i + 0.5) / H`` measured from ``+y`` (row 0 is the zenith) and azimuth
  ``phi = 2 pi (j + 0.5) / W - pi``; its direction is
  ``(sin(theta) sin(phi), cos(theta), -sin(theta) cos(phi))``. So the image centre looks along
  ``-z`` (in front of the default camera), the right quarter along ``+x`` and the left/right edges
  (the longitude seam, which the warps wrap around) along ``+z``.
* **Dual-paraboloid faces** are ``(N, 2, C, S, S)``. Face 0 ("front") holds the hemisphere
  ``z >= 0``, face 1 ("back") ``z < 0``, with the same orientation,
  ``(s, t) = (x, y) / (1 + |z|)``, so that rim points (``z = 0``) have the same ``(s, t)`` on both
  faces. The inverse is ``d = (2s, 2t, ±(1 - r²)) / (1 + r²)``, ``r² = s² + t²`` and the solid
  angle ``dω = 4 / (1 + r²)² ds dt``. The map is the stereographic projection from the opposite
  pole: it is conformal and maps circles on the sphere to circles.
* **Margin and seam.** A face covers the square ``[-m, m]²`` with ``m = 1 + margin`` (default
  ``margin = DEFAULT_MARGIN``), i.e. it also stores a band of the other hemisphere beyond its unit
  disc. Lookups within ``|z| < seam_band(margin)`` of the seam are done in both faces and blended
  smoothly (:func:`seam_band`), so glossy lookups are continuous across the seam. Column ``j``
  of a face is ``s = m (2 (j + 0.5) / S - 1)`` (left to right) and row ``i`` is
  ``t = m (1 - 2 (i + 0.5) / S)`` (row 0 at the top, ``+y`` up). The same ``margin`` must be
  passed to every function that reads a given set of faces.

Glossy lookups (:func:`glossy_lookup`). A Phong lobe ``max(0, ω·R)^n`` around a reflection
direction ``R`` is replaced by a square box. Its angular half-width is the equal-variance rule
``a(n) = sqrt(3 / (n + 2))`` radians: a uniform box of half-width ``a`` has the per-axis variance
``a² / 3``, and the normalised lobe has the per-axis variance ``1 / (n + 2)`` (from ``E[cos θ] =
(n + 1) / (n + 2)`` and ``1 - cos θ ≈ θ² / 2``; for large ``n`` this is the familiar ``sqrt(3 /
n)``). It is clamped to ``MAX_HALF_ANGLE`` (exponents below ``3 / MAX_HALF_ANGLE² - 2`` give the
widest box). The cone of
half-angle ``a`` around ``R`` maps, in closed form, to the disc of centre ``(x, y) / (|z| + cos
a)`` and radius ``sin a / (|z| + cos a)`` on the face of ``R``; the box is that disc's bounding
square (for small ``a`` its half-width is ``a (1 + r²) / 2``, the conformal factor), narrowed to
``sqrt(h² - τ² / 4)`` for texels of width ``τ`` (box plus texel keep the lobe's variance), never
narrower than ``MIN_BOX_TEXELS`` texels (so mirror-like lobes read the area-weighted mean of the
texels under a half-texel box, and the SAT differences of tiny boxes do not cancel), clipped to
the face. The lookup returns the solid-angle-weighted mean over the box::

    box(SAT(L · dω)) / box(SAT(dω)),

so a constant environment gives that constant to rounding. The tables are float64 whatever the
dtype of the faces (HDR maps reach 3.6e4, and a table sums up to ``S²`` such values).

By default (``kernel="tent"``) the square box is replaced by fitted separable tents read from
second-order tables, centred like the box on the cone's image, for the Phong lobe and for the
GGX and Beckmann lobes of a roughness (``lobe=``, ``roughness=``); ``kernel="box"`` is the
paper's lookup (see :func:`glossy_lookup` and ``docs/design/glossy.md``).

:func:`mipmap_glossy_lookup` is the approach a user would otherwise take (prefiltered mip-maps,
as in nvdiffrec's split-sum): an average-pooling pyramid of each face sampled trilinearly at the
same box centre, at the level whose texel equals the box width. :func:`brute_force_glossy` is the
float64 reference: the sum over all equirectangular texels of ``L · max(0, ω·R)^n · dω`` divided by
the sum of the weights.
"""


from __future__ import annotations

from torchsat.envmap._common import (
    BOX_MIXTURES,
    DEFAULT_KERNEL,
    DEFAULT_MARGIN,
    KERNEL_FITS,
    KERNELS,
    LOBES,
    MAX_HALF_ANGLE,
    MIN_BOX_TEXELS,
)
from torchsat.envmap.baselines import (
    PREFILTER_EXPONENTS,
    PrefilteredGlossy,
    brute_force_glossy,
    mipmap_glossy_lookup,
    prefilter_glossy,
    prefiltered_glossy_lookup,
)
from torchsat.envmap.lookup import glossy_lookup, lobe_half_angle, seam_band
from torchsat.envmap.mapping import (
    direction_to_paraboloid,
    equirect_directions,
    equirect_solid_angle,
    equirect_to_paraboloid,
    face_texel_solid_angle,
    paraboloid_to_direction,
    paraboloid_to_equirect,
    sample_equirect,
)
from torchsat.envmap.modules import EquirectToParaboloid, GlossyRenderer
from torchsat.envmap.shading import reflect, render_glossy, roughness_to_exponent

__all__ = [
    "DEFAULT_MARGIN",
    "MAX_HALF_ANGLE",
    "MIN_BOX_TEXELS",
    "BOX_MIXTURES",
    "KERNELS",
    "LOBES",
    "DEFAULT_KERNEL",
    "KERNEL_FITS",
    "direction_to_paraboloid",
    "paraboloid_to_direction",
    "face_texel_solid_angle",
    "equirect_directions",
    "equirect_solid_angle",
    "sample_equirect",
    "equirect_to_paraboloid",
    "paraboloid_to_equirect",
    "lobe_half_angle",
    "seam_band",
    "glossy_lookup",
    "mipmap_glossy_lookup",
    "brute_force_glossy",
    "PREFILTER_EXPONENTS",
    "PrefilteredGlossy",
    "prefilter_glossy",
    "prefiltered_glossy_lookup",
    "roughness_to_exponent",
    "reflect",
    "render_glossy",
    "EquirectToParaboloid",
    "GlossyRenderer",
]
