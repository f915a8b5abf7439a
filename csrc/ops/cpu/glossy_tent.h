// The second-order tables of the glossy lookup's tent kernel (cpu/glossy_kernel.cpp), their
// adjoint, and the taps of one tent along one axis.
//
// With x = (dw, L dw, ...) piecewise constant on the face's texels and F1 its (first-order)
// summed-area table, F1 is bilinear inside every texel, so the second-order table
//   F2(i, j) = integral over [0, i] x [0, j] of F1 = sum over cells u < i, v < j of the mean of the
//              four corners of F1 on cell (u, v)
// is exact at the nodes. A separable tent of half-width H centred on (X, Y) (texel units) is
//   sum over a, b in {-1, 0, 1} of c_a c_b F2(X + a H, Y + b H),  c = (1, -2, 1)   (times 1 / H^2),
// read here with F2 interpolated linearly between nodes (9 taps, 36 cells). The data are zero off
// the face, so F2 is 0 for a coordinate <= 0 (clamped there) and linear in a coordinate >= S: one
// extra node S + 1 (F1 of node S + 1 = F1 of node S) makes the linear extrapolation beyond S exact.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <type_traits>
#include <vector>

namespace torchsat {
namespace cpu {
namespace {

// tab (N, 2, S+2, S+2, cp): F2 of x = (dw, L_0 dw, ..., L_{C-1} dw, 0...) per face, nodes 0..S+1.
// CP: the lane count cp, as a std::integral_constant where it is 4 (C <= 3, the common case: the
// channel loops unrolled) or an int64_t.
template <typename F, typename CP>
void build_tent_tables_cp(int64_t N, int64_t C, int64_t S, CP cp_, const F* faces, const double* sa, double* tab) {
  const int64_t cp = cp_;
  const int64_t M = S + 2, ldc = M * cp, face_size = M * ldc;
  at::parallel_for(0, N * 2, 1, [&](int64_t f0, int64_t f1) {
    std::vector<double> prev(M * cp), cur(M * cp), run(cp), acc(cp);
    for (int64_t nf = f0; nf < f1; ++nf) {
      double* T = tab + nf * face_size;
      const F* src = faces + nf * C * S * S;
      std::fill(T, T + ldc, 0.0);
      std::fill(prev.begin(), prev.end(), 0.0);  // F1 row 0
      for (int64_t i = 0; i <= S; ++i) {
        if (i < S) {  // F1 row i + 1 (row S + 1 is row S)
          std::fill(run.begin(), run.end(), 0.0);
          std::fill(cur.begin(), cur.begin() + cp, 0.0);
          for (int64_t j = 0; j < S; ++j) {
            const double w = sa[i * S + j];
            run[0] += w;
            for (int64_t c = 0; c < C; ++c) run[1 + c] += static_cast<double>(src[(c * S + i) * S + j]) * w;
            for (int64_t c = 0; c < cp; ++c) cur[(j + 1) * cp + c] = prev[(j + 1) * cp + c] + run[c];
          }
          for (int64_t c = 0; c < cp; ++c) cur[(S + 1) * cp + c] = cur[S * cp + c];
        } else {
          cur = prev;
        }
        // F2 row i + 1 = F2 row i + running sums of the cell means of cell row i
        const double* up = T + i * ldc;
        double* out = T + (i + 1) * ldc;
        std::fill(acc.begin(), acc.end(), 0.0);
        std::fill(out, out + cp, 0.0);
        for (int64_t v = 0; v <= S; ++v) {
          for (int64_t c = 0; c < cp; ++c) {
            acc[c] += 0.25 * ((prev[v * cp + c] + prev[(v + 1) * cp + c]) + (cur[v * cp + c] + cur[(v + 1) * cp + c]));
            out[(v + 1) * cp + c] = up[(v + 1) * cp + c] + acc[c];
          }
        }
        std::swap(prev, cur);
      }
    }
  });
}

template <typename F>
void build_tent_tables(int64_t N, int64_t C, int64_t S, int64_t cp, const F* faces, const double* sa, double* tab) {
  if (cp == 4) return build_tent_tables_cp(N, C, S, std::integral_constant<int64_t, 4>{}, faces, sa, tab);
  build_tent_tables_cp(N, C, S, cp, faces, sa, tab);
}

// The adjoint of build_tent_tables: from G, the gradient with respect to the table (N, 2, S+2,
// S+2, cp), grad_faces[n, f, c, i, j] = dw[i, j] * dL/dx[n, f, i, j, 1 + c].
template <typename F, typename CP>
void reverse_tent_tables_cp(int64_t N, int64_t C, int64_t S, CP cp_, const double* G, const double* sa, F* gf) {
  const int64_t cp = cp_;
  const int64_t M = S + 2, ldc = M * cp, face_size = M * ldc;
  at::parallel_for(0, N * 2, 1, [&](int64_t f0, int64_t f1) {
    // B: 2-D suffix sums of G (B[r][s] = sum of G over r' >= r, s' >= s), with a zero border row
    // and column at M; then gm(u, v) = B[u + 1][v + 1] is dL/d(cell mean (u, v)), u, v in [0, S]
    std::vector<double> B((M + 1) * (M + 1) * cp, 0.0), H((S + 2) * (S + 2) * cp, 0.0), run(cp);
    auto b = [&](int64_t r, int64_t s) { return B.data() + (r * (M + 1) + s) * cp; };
    auto h = [&](int64_t r, int64_t s) { return H.data() + (r * (S + 2) + s) * cp; };
    for (int64_t nf = f0; nf < f1; ++nf) {
      const double* T = G + nf * face_size;
      F* dst = gf + nf * C * S * S;
      for (int64_t r = M - 1; r >= 0; --r) {
        std::fill(run.begin(), run.end(), 0.0);
        for (int64_t s = M - 1; s >= 0; --s) {
          const double* g = T + r * ldc + s * cp;
          double* o = b(r, s);
          const double* below = b(r + 1, s);
          for (int64_t c = 0; c < cp; ++c) {
            run[c] += g[c];
            o[c] = below[c] + run[c];
          }
        }
      }
      // gz(a, b): B[a][b] where a, b in [1, S + 1] (a cell mean exists), else 0
      auto gz = [&](int64_t r, int64_t s, int64_t c) {
        return (r >= 1 && r <= S + 1 && s >= 1 && s <= S + 1) ? b(r, s)[c] : 0.0;
      };
      // dL/dF1 at nodes r, s in [0, S]: the four cell means around the node (extended node S + 1
      // folded onto node S), in H; then dL/dx(u, v) = sum of H over r > u, s > v (suffix sums)
      std::fill(H.begin(), H.end(), 0.0);
      for (int64_t r = 0; r <= S + 1; ++r) {
        for (int64_t s = 0; s <= S + 1; ++s) {
          double* o = h(std::min(r, S), std::min(s, S));
          for (int64_t c = 0; c < cp; ++c)
            o[c] += 0.25 * ((gz(r, s, c) + gz(r, s + 1, c)) + (gz(r + 1, s, c) + gz(r + 1, s + 1, c)));
        }
      }
      // suffix sums in place over r, s in [0, S] (row and column S + 1 of H stay 0)
      for (int64_t r = S; r >= 0; --r) {
        std::fill(run.begin(), run.end(), 0.0);
        for (int64_t s = S; s >= 0; --s) {
          double* o = h(r, s);
          const double* below = h(r + 1, s);
          for (int64_t c = 0; c < cp; ++c) {
            run[c] += o[c];
            o[c] = below[c] + run[c];
          }
        }
      }
      for (int64_t u = 0; u < S; ++u)
        for (int64_t v = 0; v < S; ++v) {
          const double w = sa[u * S + v];
          const double* o = h(u + 1, v + 1);
          for (int64_t c = 0; c < C; ++c) dst[(c * S + u) * S + v] = static_cast<F>(w * o[1 + c]);
        }
    }
  });
}

template <typename F>
void reverse_tent_tables(int64_t N, int64_t C, int64_t S, int64_t cp, const double* G, const double* sa, F* gf) {
  if (cp == 4) return reverse_tent_tables_cp(N, C, S, std::integral_constant<int64_t, 4>{}, G, sa, gf);
  reverse_tent_tables_cp(N, C, S, cp, G, sa, gf);
}

// The 6 cells and weights of the tents of directions [0, cnt) along one axis, their three taps
// X - H, X, X + H (nodes 0..S+1): idx[e][i], w[e][i], and with Grads the derivatives of the
// weights with respect to X in dw[e][i] (with respect to H: (a - 1) dw for tap a): one loop a tap
// over the directions.
template <bool Grads, int B>
TS_INLINE void tent_axes(const double* __restrict X, const double* __restrict H, int cnt, int32_t S,
                         int32_t (*__restrict idx)[B], double (*__restrict w)[B], double (*__restrict dw)[B]) {
  const double coef[3] = {1.0, -2.0, 1.0};
  const double Sd = static_cast<double>(S);
  for (int a = 0; a < 3; ++a) {
    const double c = coef[a], t = static_cast<double>(a - 1);
    for (int i = 0; i < cnt; ++i) {
      const double p0 = X[i] + t * H[i];
      const bool live = p0 > 0.0;
      const double p = live ? p0 : 0.0;
      const double fl = p < Sd ? static_cast<double>(static_cast<int32_t>(p)) : Sd;
      const double f = p - fl;  // >= 1 beyond node S + 1: linear extrapolation
      idx[2 * a][i] = static_cast<int32_t>(fl);
      idx[2 * a + 1][i] = static_cast<int32_t>(fl) + 1;
      w[2 * a][i] = c * (1.0 - f);
      w[2 * a + 1][i] = c * f;
      if constexpr (Grads) {
        dw[2 * a][i] = live ? -c : 0.0;
        dw[2 * a + 1][i] = live ? c : 0.0;
      }
    }
  }
}

}  // namespace
}  // namespace cpu
}  // namespace torchsat
