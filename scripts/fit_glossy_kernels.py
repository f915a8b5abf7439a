"""Fit the concentric kernels of ``envmap.glossy_lookup`` (``KERNEL_FITS``) to the exact lobes.

For each lobe (Phong at exponents 10, 30, 100, 1000; GGX and Beckmann at roughnesses 0.05, 0.1,
0.2, 0.4) and lookup directions at ``z = 1`` and ``z = 0.5``, the exact lobe is evaluated on a
fine grid of the paraboloid face around its image (``cos^n`` of the angle to ``R`` or the
split-sum microfacet lobe, times the face's solid-angle density ``4 / (1 + s² + t²)²``) and
normalised. A kernel of K concentric tents or boxes, each centred on the image of the cone of
half-angle ``s_k a`` (``a = sqrt(3 / (n + 2))``) with the disc's radius as half-width and
normalised separately (as the lookup does), is fitted to it: the weights ``c_k`` (summing to 1,
so constants stay exact) by constrained linear least squares for given ``s_k``, the ``s_k`` by
Nelder-Mead, minimising the mean over the cases of the weighted L2 distance
``∫ (k - l)² / (l + 0.01 max l) dω / ∫ l² / (l + 0.01 max l) dω`` (the weight keeps the lobe's
tails in the fit). Prints one line per (lobe, kernel, K): the factors, the weights and the
relative distance per case. Takes minutes per lobe on 2 cores.

Example:
    python scripts/fit_glossy_kernels.py --lobes phong --kinds tent
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.optimize import minimize

EXTENT = 1.25  # the default face extent, 1 + margin
EPS = 0.01
CASES = {"phong": [10, 30, 100, 1000], "ggx": [0.05, 0.1, 0.2, 0.4], "beckmann": [0.05, 0.1, 0.2, 0.4]}


def base_half_angle(lobe: str, p: float) -> float:
    """The cone half-angle a of the lookup (exponent, or roughness through n = 1 / (2 α²) - 1 / 2)."""
    n = p if lobe == "phong" else max(0.5 / (p * p) - 0.5, 0.0)
    return float(np.sqrt(3 / (max(n, 3 / 1.44 - 2) + 2)))


def lobe_density(lobe: str, cos: np.ndarray, p: float) -> np.ndarray:
    """The lobe at ``cos = ω·R`` (up to a constant)."""
    if lobe == "phong":
        return np.where(cos > 0, np.maximum(cos, 1e-300) ** p, 0.0)
    ch2 = np.clip((1 + cos) / 2, 1e-12, 1)
    a2 = p * p
    d = a2 / (ch2 * (a2 - 1) + 1) ** 2 if lobe == "ggx" else np.exp((ch2 - 1) / (ch2 * a2)) / (a2 * ch2 * ch2)
    return d * np.maximum(cos, 0)


def grid(r: tuple, a0: float, size: int = 161, span: float = 2.6):
    """Face points around the lobe's image: (s, t, dω, cos of the angle to R)."""
    x, y, z = r
    wide = min(span * a0, 1.5)
    c = np.array([x, y]) / (z + np.cos(a0))
    h = np.sin(wide) / (z + np.cos(wide))
    lo, hi = np.maximum(c - h, -EXTENT), np.minimum(c + h, EXTENT)
    s, t = np.meshgrid(np.linspace(lo[0], hi[0], size), np.linspace(lo[1], hi[1], size), indexing="ij")
    q = 1 + s * s + t * t
    dw = 4 / q**2 * (s[1, 0] - s[0, 0]) * (t[0, 1] - t[0, 0])
    w = np.stack([2 * s / q, 2 * t / q, (1 - s * s - t * t) / q], -1)
    return s, t, dw, w @ np.array(r)


def kernel(r: tuple, a: float, s: np.ndarray, t: np.ndarray, kind: str) -> np.ndarray:
    """One tent or box of the lookup: centred on the image of the cone of half-angle a, its radius wide."""
    x, y, z = r
    a = min(a, 1.2)
    den = z + np.cos(a)
    cs, ct, h = x / den, y / den, np.sin(a) / den
    if kind == "tent":
        return np.maximum(0, 1 - np.abs(s - cs) / h) * np.maximum(0, 1 - np.abs(t - ct) / h)
    return ((np.abs(s - cs) <= h) & (np.abs(t - ct) <= h)).astype(float)


def make_cases(lobe: str) -> list:
    """The fitted cases of a lobe: (R, a, s, t, dω, normalised lobe density)."""
    out = []
    for p in CASES[lobe]:
        a0 = base_half_angle(lobe, p)
        for z in (1.0, 0.5):
            r = (float(np.sqrt(1 - z * z)), 0.0, z)
            s, t, dw, cos = grid(r, a0)
            dens = lobe_density(lobe, cos, p)
            out.append((r, a0, s, t, dw, dens / (dens * dw).sum()))
    return out


def solve(log_factors: np.ndarray, kind: str, cases: list, full: bool = False):
    """The weights for given factors (constrained least squares) and the mean distance (or per case)."""
    factors = np.exp(log_factors)
    k = len(factors)
    m_tot, b_tot, per = np.zeros((k, k)), np.zeros(k), []
    for r, a0, s, t, dw, dens in cases:
        phi = []
        for f in factors:
            kk = kernel(r, a0 * f, s, t, kind)
            phi.append((kk / max((kk * dw).sum(), 1e-300)).ravel())
        phi = np.stack(phi)
        d = dens.ravel()
        q = dw.ravel() / (d + EPS * d.max())
        norm = (d * d * q).sum()
        m, b = (phi * q) @ phi.T / norm, (phi * q) @ d / norm
        per.append((m, b))
        m_tot += m
        b_tot += b
    one = np.ones(k)
    mi = np.linalg.pinv(m_tot)
    c = mi @ b_tot
    c = c + mi @ one * (1 - one @ c) / (one @ mi @ one)
    errs = [c @ m @ c - 2 * c @ b + 1 for m, b in per]
    if full:
        return c, errs
    return float(np.mean(errs)) + (1e3 if np.any(c < 0) else 0.0)


def fit(k: int, kind: str, cases: list, starts: int = 3, seed: int = 0):
    """The best factors of ``starts`` Nelder-Mead runs, their weights and distances per case."""
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(starts):
        p0 = np.log(np.sort(rng.uniform(0.6, 2.2, k)))
        opts = {"maxiter": 1200, "xatol": 1e-4, "fatol": 1e-8}
        r = minimize(solve, p0, args=(kind, cases), method="Nelder-Mead", options=opts)
        if best is None or r.fun < best.fun:
            best = r
    c, errs = solve(best.x, kind, cases, full=True)
    return np.exp(best.x), c, errs


def main() -> None:
    """Fit and print."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--lobes", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--kinds", nargs="+", default=["tent", "box"], choices=["tent", "box"])
    p.add_argument("--terms", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--json", default=None, help="also write the fits here")
    args = p.parse_args()
    out = {}
    for lobe in args.lobes:
        cases = make_cases(lobe)
        for kind in args.kinds:
            for k in args.terms:
                factors, c, errs = fit(k, kind, cases)
                key = f"{lobe}/{kind}/{k}"
                out[key] = {
                    "factors": [round(float(v), 4) for v in factors],
                    "weights": [round(float(v), 4) for v in c],
                    "relative_distance": [round(float(np.sqrt(max(e, 0))), 4) for e in errs],
                }
                print(key, out[key], flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
