// CPU kernels of torchsat::sat and torchsat::_sat_backward.
//
// "auto": a work-efficient scan that reads the input once and writes the table once. Each row is
// scanned in registers (log-step doubling across SIMD lanes, scan.h) and added to a running
// column-sum row kept in cache. Large planes are split into fixed-size row blocks whose starting
// column sums come from a cheap column-sum pre-pass, so a single plane uses every thread. The
// blocking depends only on the shape, never on the thread count: results are bitwise identical
// for any number of threads.
//
// "doubling": the paper's formulation, log2(W) passes along rows then log2(H) along columns, each
// adding the value one doubling stride away (Hillis-Steele), ping-ponging between two buffers.
#include <ATen/Dispatch.h>
#include <ATen/MemoryOverlap.h>
#include <ATen/native/Resize.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "ops/box_checks.h"
#include "ops/cpu/sat_kernel.h"
#include "ops/cpu/scan.h"
#include "ops/cpu/vec.h"

namespace torchsat {
namespace cpu {

namespace {

constexpr int64_t kBlockRows = 256;
constexpr int64_t kBlockMinElems = int64_t(1) << 20;
constexpr double kStreamBytes = 16.0 * (1 << 20);

int64_t rows_per_block(int64_t H, int64_t W) {
  return (H * W >= kBlockMinElems && H > 2 * kBlockRows) ? kBlockRows : std::max<int64_t>(H, 1);
}

// Drives a blocked scan over P planes of H rows of W values, in "processed row" order k = 0..H-1.
// colsum(p, k0, k1, dst) adds rows [k0, k1) of plane p into dst[0..W); rows(p, k0, k1, acc) scans
// rows [k0, k1) given acc = the column sums of rows [0, k0).
template <typename acc_t, typename Colsum, typename Rows>
void scan_planes(int64_t P, int64_t H, int64_t W, const Colsum& colsum, const Rows& rows) {
  if (P == 0 || H == 0 || W == 0) return;
  const int64_t B = rows_per_block(H, W);
  const int64_t nb = (H + B - 1) / B;
  std::vector<acc_t> carry;
  if (nb > 1) {
    carry.assign(static_cast<size_t>(P * nb * W), acc_t(0));
    at::parallel_for(0, P * (nb - 1), 1, [&](int64_t t0, int64_t t1) {
      for (int64_t t = t0; t < t1; ++t) {
        const int64_t p = t / (nb - 1), b = t % (nb - 1);
        colsum(p, b * B, std::min(H, (b + 1) * B), carry.data() + (p * nb + b + 1) * W);
      }
    });
    // Column sums of all rows above each block, then their prefix along the row: the table row
    // at the block boundary.
    for (int64_t p = 0; p < P; ++p) {
      for (int64_t b = 2; b < nb; ++b) {
        acc_t* cur = carry.data() + (p * nb + b) * W;
        const acc_t* prev = cur - W;
        for (int64_t j = 0; j < W; ++j) cur[j] = wrap_add(cur[j], prev[j]);
      }
    }
    for (int64_t r = 0; r < P * nb; ++r) {
      if (r % nb == 0) continue;
      acc_t* cur = carry.data() + r * W;
      for (int64_t j = 1; j < W; ++j) cur[j] = wrap_add(cur[j], cur[j - 1]);
    }
  }
  at::parallel_for(0, P * nb, 1, [&](int64_t t0, int64_t t1) {
    std::vector<acc_t> acc(static_cast<size_t>(W));
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t p = t / nb, b = t % nb;
      if (b == 0) {
        std::fill(acc.begin(), acc.end(), acc_t(0));
      } else {
        std::copy_n(carry.data() + (p * nb + b) * W, W, acc.data());
      }
      rows(p, b * B, std::min(H, (b + 1) * B), acc.data());
    }
  });
}

// float32 tables are accumulated in float64 and rounded once per entry, so every entry is within
// half a float32 step of the exact sum (a float32 running sum drifts by many steps on large images).
template <typename out_t>
using acc_type = std::conditional_t<std::is_same_v<out_t, float>, double, out_t>;

template <typename in_t, typename out_t>
void sat_auto(const in_t* x, int64_t sP, int64_t sH, out_t* out, int64_t P, int64_t H, int64_t W) {
  using acc_t = acc_type<out_t>;
  const int64_t Wo = W + 1, plane = (H + 1) * Wo;
  auto colsum = [&](int64_t p, int64_t k0, int64_t k1, acc_t* dst) {
    for (int64_t k = k0; k < k1; ++k) {
      const in_t* row = x + p * sP + k * sH;
      constexpr bool kVec =
          (std::is_same_v<acc_t, double> && (std::is_same_v<in_t, float> || std::is_same_v<in_t, double>)) ||
          (std::is_same_v<acc_t, int64_t> && std::is_same_v<in_t, uint8_t>);
      if constexpr (kVec) {
        accumulate(dst, row, W);
      } else {
        for (int64_t j = 0; j < W; ++j) dst[j] = wrap_add(dst[j], static_cast<acc_t>(row[j]));
      }
    }
  };
  // Tables larger than the caches are written with non-temporal stores: they are not read back.
  const bool stream = static_cast<double>(P) * plane * sizeof(out_t) > kStreamBytes;
  auto rows = [&](int64_t p, int64_t k0, int64_t k1, acc_t* acc) {
    out_t* o = out + p * plane;
    if (k0 == 0) std::fill_n(o, Wo, out_t(0));
    for (int64_t k = k0; k < k1; ++k) {
      out_t* orow = o + (k + 1) * Wo;
      orow[0] = out_t(0);
      scan_row<in_t, acc_t, out_t>(x + p * sP + k * sH, acc, orow + 1, W, stream);
    }
    if (stream) stream_fence();
  };
  scan_planes<acc_t>(P, H, W, colsum, rows);
}

// One table row of V lanes [c0, c0 + V) of channels-last cells (C lanes a cell): for each cell j,
// run += x[j]; acc[j] += run; out[j] = acc[j], lane by lane, the V running sums in registers.
template <int V, typename in_t, typename acc_t, typename out_t>
TS_INLINE void scan_lanes(const in_t* x, acc_t* acc, out_t* out, int64_t W, int64_t C, int64_t c0) {
  acc_t run[V];
  for (int c = 0; c < V; ++c) run[c] = acc_t(0);
  for (int64_t j = 0; j < W; ++j)
    for (int c = 0; c < V; ++c) {
      const int64_t q = j * C + c0 + c;
      run[c] = wrap_add(run[c], static_cast<acc_t>(x[q]));
      acc[q] = wrap_add(acc[q], run[c]);
      out[q] = static_cast<out_t>(acc[q]);
    }
}

// The same row for C = 2, 3 or 4 lanes a cell, float64 sums of float32 or float64 values, N cells
// at a time (C vectors of N = 4 or 8 lanes, the lanes as they lie in memory): the running sums
// along the row are the paper's doubling across lanes, lane shifts by C, 2C, 4C (a shift across
// two vectors is one shuffle, lanes_window); the group's totals, the last C lanes, are carried
// into the next group with one permute a vector. The cells past the last whole group run lane by
// lane from the carried sums.
template <int C, typename in_t, typename out_t>
struct ScanCells {
  template <Simd L>
  TS_INLINE static void run(const in_t* x, double* acc, out_t* out, int64_t W) {
    constexpr int N = lanes8<L>() ? 8 : 4;
    static_assert(C >= 2 && C <= 4 && C <= N);
    typedef vec<double, N> vd;
    const vd zero = {};
    vd cr[C];
    for (int m = 0; m < C; ++m) cr[m] = zero;
    int64_t j = 0;
    for (; j + N <= W; j += N) {
      const int64_t q0 = j * C;
      vd v[C];
      for (int m = 0; m < C; ++m) v[m] = loadu_f64<N>(x + q0 + m * N);
      // lane g += lane g - s, for s = C, 2C, 4C, ... < C N, vector m from the last one down (it
      // reads vectors m - 1 and m, not yet updated)
      static_for<3>([&](auto k) TS_INLINE_LAMBDA {
        constexpr int s = C << decltype(k)::value;
        if constexpr (s < C * N) {
          static_for<C>([&](auto mm) TS_INLINE_LAMBDA {
            constexpr int m = C - 1 - decltype(mm)::value;
            constexpr int lo = m * N - s;  // first source lane of vector m's window
            if constexpr (lo + N > 0) {
              constexpr int q = lo >= 0 ? lo / N : -((-lo + N - 1) / N);
              constexpr int o = lo - q * N;
              // vectors q and q + 1 of the group, zero before its start
              auto at = [&](auto qq) TS_INLINE_LAMBDA -> vd {
                if constexpr (decltype(qq)::value >= 0) return v[decltype(qq)::value];
                else return zero;
              };
              v[m] += lanes_window<o>(at(std::integral_constant<int, q>{}), at(std::integral_constant<int, q + 1>{}));
            }
          });
        }
      });
      const vd last = v[C - 1];
      static_for<C>([&](auto mm) TS_INLINE_LAMBDA {
        constexpr int m = decltype(mm)::value;
        // lane l of vector m is channel (m N + l) % C, whose group total is lane N - C + that
        constexpr auto mask = lane_mask<double, N>([=](int l) { return N - C + (m * N + l) % C; });
        v[m] += cr[m];
        cr[m] += __builtin_shuffle(last, mask);
      });
      for (int m = 0; m < C; ++m) {
        const vd a = loadu<N>(acc + q0 + m * N) + v[m];
        storeu<N>(acc + q0 + m * N, a);
        if constexpr (std::is_same_v<out_t, float>)
          storeu<N>(out + q0 + m * N, __builtin_convertvector(a, vec<float, N>));
        else
          storeu<N>(out + q0 + m * N, a);
      }
    }
    double run[C];
    for (int c = 0; c < C; ++c) run[c] = cr[0][c];  // lane c of vector 0 is channel c
    for (; j < W; ++j)
      for (int c = 0; c < C; ++c) {
        const int64_t q = j * C + c;
        run[c] += static_cast<double>(x[q]);
        acc[q] += run[c];
        out[q] = static_cast<out_t>(acc[q]);
      }
  }
};

// sat of channels-last planes, read and written as they are: item n's rows are runs of W cells
// of C channels (x + n sN + k sH), its table (H + 1) x (W + 1) cells of C channels. The column
// sums of a row of cells are one vector loop over W C values (as sat_auto's, blocked the same
// way); the scan along the row runs lane by lane, up to four lanes at a time.
template <typename in_t, typename out_t>
void sat_auto_cl(const in_t* x, int64_t sN, int64_t sH, out_t* out, int64_t N, int64_t H, int64_t W, int64_t C) {
  using acc_t = acc_type<out_t>;
  const int64_t WC = W * C, row_out = (W + 1) * C, plane = (H + 1) * row_out;
  auto colsum = [&](int64_t n, int64_t k0, int64_t k1, acc_t* dst) {
    for (int64_t k = k0; k < k1; ++k) {
      const in_t* row = x + n * sN + k * sH;
      constexpr bool kVec =
          (std::is_same_v<acc_t, double> && (std::is_same_v<in_t, float> || std::is_same_v<in_t, double>)) ||
          (std::is_same_v<acc_t, int64_t> && std::is_same_v<in_t, uint8_t>);
      if constexpr (kVec) {
        accumulate(dst, row, WC);
      } else {
        for (int64_t q = 0; q < WC; ++q) dst[q] = wrap_add(dst[q], static_cast<acc_t>(row[q]));
      }
    }
  };
  const Simd level = kernel_level();
  auto rows = [&](int64_t n, int64_t k0, int64_t k1, acc_t* acc) {
    out_t* o = out + n * plane;
    if (k0 == 0) std::fill_n(o, row_out, out_t(0));
    for (int64_t k = k0; k < k1; ++k) {
      out_t* orow = o + (k + 1) * row_out;
      std::fill_n(orow, C, out_t(0));
      const in_t* xr = x + n * sN + k * sH;
      constexpr bool kCells = std::is_same_v<acc_t, double> && (std::is_same_v<in_t, float> || std::is_same_v<in_t, double>);
      if constexpr (kCells) {
        if (C >= 2 && C <= 4 && level != Simd::Scalar) {
          if (C == 2) dispatch<ScanCells<2, in_t, out_t>>(level, xr, acc, orow + C, W);
          if (C == 3) dispatch<ScanCells<3, in_t, out_t>>(level, xr, acc, orow + C, W);
          if (C == 4) dispatch<ScanCells<4, in_t, out_t>>(level, xr, acc, orow + C, W);
          continue;
        }
      }
      for (int64_t c0 = 0; c0 < C; c0 += 4) {
        switch (std::min<int64_t>(4, C - c0)) {
          case 1: scan_lanes<1>(xr, acc, orow + C, W, C, c0); break;
          case 2: scan_lanes<2>(xr, acc, orow + C, W, C, c0); break;
          case 3: scan_lanes<3>(xr, acc, orow + C, W, C, c0); break;
          default: scan_lanes<4>(xr, acc, orow + C, W, C, c0); break;
        }
      }
    }
  };
  scan_planes<acc_t>(N, H, WC, colsum, rows);
}

template <typename in_t, typename acc_t>
void sat_doubling(const in_t* x, int64_t sP, int64_t sH, acc_t* out, int64_t P, int64_t H, int64_t W) {
  const int64_t Wo = W + 1, Ho = H + 1, plane = Ho * Wo, nrows = P * Ho;
  std::vector<acc_t> tmp(static_cast<size_t>(P * plane));
  acc_t* A = out;
  acc_t* Bf = tmp.data();
  // Load the image into the padded layout (row 0 and column 0 are zero).
  at::parallel_for(0, nrows, 16, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t p = r / Ho, i = r % Ho;
      acc_t* a = A + r * Wo;
      a[0] = acc_t(0);
      if (i == 0) {
        std::fill_n(a, Wo, acc_t(0));
        continue;
      }
      const in_t* src = x + p * sP + (i - 1) * sH;
      for (int64_t j = 0; j < W; ++j) a[j + 1] = static_cast<acc_t>(src[j]);
    }
  });
  // Passes along rows: B[i][j] = A[i][j] + A[i][j - s]  (column 0 is zero, so j - s < 1 adds 0).
  for (int64_t s = 1; s < W; s <<= 1) {
    at::parallel_for(0, nrows, 16, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const acc_t* a = A + r * Wo;
        acc_t* b = Bf + r * Wo;
        const int64_t lim = std::min(Wo, s + 1);
        for (int64_t j = 0; j < lim; ++j) b[j] = a[j];
        for (int64_t j = lim; j < Wo; ++j) b[j] = wrap_add(a[j], a[j - s]);
      }
    });
    std::swap(A, Bf);
  }
  // Passes along columns: B[i][j] = A[i][j] + A[i - s][j].
  for (int64_t s = 1; s < H; s <<= 1) {
    at::parallel_for(0, nrows, 16, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const int64_t i = r % Ho;
        const acc_t* a = A + r * Wo;
        acc_t* b = Bf + r * Wo;
        if (i <= s) {
          std::copy_n(a, Wo, b);
        } else {
          const acc_t* up = a - s * Wo;
          for (int64_t j = 0; j < Wo; ++j) b[j] = wrap_add(a[j], up[j]);
        }
      }
    });
    std::swap(A, Bf);
  }
  if (A != out) std::copy_n(A, P * plane, out);
}

template <typename in_t, typename out_t>
void sat_backward(const in_t* g, out_t* out, int64_t P, int64_t H, int64_t W) {
  using acc_t = acc_type<out_t>;
  // Processed row k is table row a = H - k; columns are scanned right to left by scanning a
  // reversed copy, so that the vectorised forward scan serves the reverse scan too.
  const int64_t Wi = W + 1, plane_in = (H + 1) * Wi, plane_out = H * W;
  auto colsum = [&](int64_t p, int64_t k0, int64_t k1, acc_t* dst) {
    for (int64_t k = k0; k < k1; ++k) {
      const in_t* row = g + p * plane_in + (H - k) * Wi;
      for (int64_t j = 0; j < W; ++j) dst[j] += static_cast<acc_t>(row[W - j]);
    }
  };
  auto rows = [&](int64_t p, int64_t k0, int64_t k1, acc_t* acc) {
    std::vector<acc_t> rin(static_cast<size_t>(W)), rout(static_cast<size_t>(W));
    for (int64_t k = k0; k < k1; ++k) {
      const int64_t a = H - k;
      const in_t* row = g + p * plane_in + a * Wi;
      for (int64_t j = 0; j < W; ++j) rin[j] = static_cast<acc_t>(row[W - j]);
      scan_row<acc_t, acc_t, acc_t>(rin.data(), acc, rout.data(), W);
      out_t* orow = out + p * plane_out + (a - 1) * W;
      for (int64_t j = 0; j < W; ++j) orow[W - 1 - j] = static_cast<out_t>(rout[j]);
    }
  };
  scan_planes<acc_t>(P, H, W, colsum, rows);
}

}  // namespace

void advise_huge_pages(const at::Tensor& t) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  // Fresh large outputs are first touched here; with transparent huge pages in "madvise" mode, 2 MiB
  // pages make those first-touch faults ~500x fewer (the largest single cost of writing a table).
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  const size_t bytes = t.nbytes();
  if (bytes < 4 * kHuge) return;
  const uintptr_t lo = (reinterpret_cast<uintptr_t>(t.data_ptr()) + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t hi = (reinterpret_cast<uintptr_t>(t.data_ptr()) + bytes) & ~(kHuge - 1);
  if (hi > lo) madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_HUGEPAGE);
#else
  (void)t;
#endif
}

namespace {

int64_t checked_numel(at::IntArrayRef sizes, const char* what) {
  int64_t n = 1;
  for (int64_t s : sizes) {
    TORCH_CHECK(!c10::mul_overflows(n, s, &n), what, ": the number of elements overflows int64 (sizes ",
                sizes, ")");
  }
  return n;
}

}  // namespace

at::Tensor sat_planes(const at::Tensor& x_in, at::ScalarType out_dtype, SatAlgorithm algorithm) {
  TORCH_INTERNAL_ASSERT(x_in.dim() == 3);
  const int64_t P = x_in.size(0), H = x_in.size(1), W = x_in.size(2);
  const int64_t out_numel = checked_numel({P, H + 1, W + 1}, "sat(): output table");
  TORCH_CHECK(out_numel <= std::numeric_limits<int64_t>::max() / 8,
              "sat(): the output table of shape (", P, ", ", H + 1, ", ", W + 1, ") would need more than 2^63 bytes");
  at::Tensor out = at::empty({P, H + 1, W + 1}, x_in.options().dtype(out_dtype));
  if (P > 0) advise_huge_pages(out);
  sat_planes_into(x_in, out, algorithm);
  return out;
}

void sat_planes_into(const at::Tensor& x_in, at::Tensor& out, SatAlgorithm algorithm) {
  TORCH_INTERNAL_ASSERT(x_in.dim() == 3 && out.dim() == 3 && out.is_contiguous());
  const int64_t P = x_in.size(0), H = x_in.size(1), W = x_in.size(2);
  TORCH_INTERNAL_ASSERT(out.size(0) == P && out.size(1) == H + 1 && out.size(2) == W + 1);
  at::Tensor x = x_in;
  if (W > 1 && x.stride(2) != 1) {
    TORCH_CHECK(P * H <= std::numeric_limits<int64_t>::max() / (W * 8),
                "sat(): input of shape (", P, ", ", H, ", ", W, ") with a non-unit last stride would be copied to a ",
                "contiguous buffer of more than 2^63 bytes");
    x = x.contiguous();
  }
  if (P == 0) return;
  if (H == 0 || W == 0) {
    out.zero_();
    return;
  }
  const at::ScalarType out_dtype = out.scalar_type();
  const int64_t sP = x.stride(0), sH = x.stride(1);
  AT_DISPATCH_ALL_TYPES_AND3(at::kHalf, at::kBFloat16, at::kBool, x.scalar_type(), "sat_cpu", [&] {
    using in_t = scalar_t;
    const in_t* xp = x.const_data_ptr<in_t>();
    auto run = [&](auto* o) {
      using out_t = std::remove_pointer_t<decltype(o)>;
      if (algorithm == SatAlgorithm::Doubling) {
        sat_doubling<in_t, out_t>(xp, sP, sH, o, P, H, W);
      } else {
        sat_auto<in_t, out_t>(xp, sP, sH, o, P, H, W);
      }
    };
    switch (out_dtype) {
      case at::kFloat: run(out.mutable_data_ptr<float>()); break;
      case at::kDouble: run(out.mutable_data_ptr<double>()); break;
      case at::kLong: run(out.mutable_data_ptr<int64_t>()); break;
      default: TORCH_INTERNAL_ASSERT(false, "sat(): unexpected output dtype ", out_dtype);
    }
  });
}

at::Tensor sat_backward_planes(const at::Tensor& g_in) {
  TORCH_INTERNAL_ASSERT(g_in.dim() == 3);
  const at::Tensor g = g_in.contiguous();
  const int64_t P = g.size(0), H = g.size(1) - 1, W = g.size(2) - 1;
  at::Tensor out = at::empty({P, H, W}, g.options());
  if (P == 0 || H == 0 || W == 0) return out;
  advise_huge_pages(out);
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "sat_backward_cpu", [&] {
    sat_backward<scalar_t, scalar_t>(g.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(), P, H,
                                     W);
  });
  return out;
}

namespace {

std::vector<int64_t> leading(const at::Tensor& t) {
  return std::vector<int64_t>(t.sizes().begin(), t.sizes().end() - 2);
}

// sat of a channels-last (N, C, H, W) input into a channels-last table (N, C, H + 1, W + 1).
at::Tensor sat_channels_last(const at::Tensor& x, at::ScalarType out_dtype, SatAlgorithm algo) {
  const int64_t N = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  checked_numel({N, C, H + 1, W + 1}, "sat(): output table");
  if (algo == SatAlgorithm::Doubling)  // the reference formulation: planes, then the layout
    return sat_planes(x.reshape({N * C, H, W}), out_dtype, algo)
        .view({N, C, H + 1, W + 1})
        .contiguous(at::MemoryFormat::ChannelsLast);
  at::Tensor out = at::empty({N, C, H + 1, W + 1}, x.options().dtype(out_dtype).memory_format(at::MemoryFormat::ChannelsLast));
  advise_huge_pages(out);
  if (out.numel() == 0) return out;
  if (H == 0 || W == 0) return out.zero_();
  AT_DISPATCH_ALL_TYPES_AND3(at::kHalf, at::kBFloat16, at::kBool, x.scalar_type(), "sat_cpu_channels_last", [&] {
    using in_t = scalar_t;
    const in_t* xp = x.const_data_ptr<in_t>();
    auto run = [&](auto* o) {
      using out_t = std::remove_pointer_t<decltype(o)>;
      sat_auto_cl<in_t, out_t>(xp, x.stride(0), x.stride(2), o, N, H, W, C);
    };
    switch (out_dtype) {
      case at::kFloat: run(out.mutable_data_ptr<float>()); break;
      case at::kDouble: run(out.mutable_data_ptr<double>()); break;
      case at::kLong: run(out.mutable_data_ptr<int64_t>()); break;
      default: TORCH_INTERNAL_ASSERT(false, "sat(): unexpected output dtype ", out_dtype);
    }
  });
  return out;
}

at::Tensor sat_cpu(const at::Tensor& input, c10::optional<at::ScalarType> dtype,
                   c10::string_view algorithm) {
  check_sat_input(input);
  const at::ScalarType out_dtype = sat_result_dtype(input.scalar_type(), dtype);
  const SatAlgorithm algo = parse_algorithm(algorithm);
  // PyTorch ops keep the memory format: a channels-last input gives a channels-last table
  if (is_channels_last(input)) return sat_channels_last(input, out_dtype, algo);
  const int64_t H = input.size(-2), W = input.size(-1);
  std::vector<int64_t> lead = leading(input);
  const int64_t P = checked_numel(lead, "sat(): input batch");
  at::Tensor table = sat_planes(input.reshape({P, H, W}), out_dtype, algo);
  lead.push_back(H + 1);
  lead.push_back(W + 1);
  return table.view(lead);
}

void sat_out_cpu(const at::Tensor& input, c10::optional<at::ScalarType> dtype, c10::string_view algorithm,
                 at::Tensor& out) {
  check_sat_input(input);
  const at::ScalarType out_dtype = sat_result_dtype(input.scalar_type(), dtype);
  const SatAlgorithm algo = parse_algorithm(algorithm);
  check_sat_out(input, out, out_dtype);
  const int64_t H = input.size(-2), W = input.size(-1);
  std::vector<int64_t> lead = leading(input);
  const int64_t P = checked_numel(lead, "sat(): input batch");
  std::vector<int64_t> shape = lead;
  shape.push_back(H + 1);
  shape.push_back(W + 1);
  at::native::resize_output(out, shape);
  if (!out.is_contiguous() || at::get_overlap_status(out, input) != at::MemOverlapStatus::No) {
    out.copy_(sat_planes(input.reshape({P, H, W}), out_dtype, algo).view(shape));
    return;
  }
  at::Tensor planes = out.view({P, H + 1, W + 1});
  sat_planes_into(input.reshape({P, H, W}), planes, algo);
}

at::Tensor sat_backward_cpu(const at::Tensor& grad) {
  check_sat_grad(grad);
  const int64_t H = grad.size(-2) - 1, W = grad.size(-1) - 1;
  std::vector<int64_t> lead = leading(grad);
  const int64_t P = checked_numel(lead, "_sat_backward(): grad batch");
  at::Tensor out = sat_backward_planes(grad.reshape({P, H + 1, W + 1}));
  lead.push_back(H);
  lead.push_back(W);
  // a channels-last grad gives a channels-last gradient (planes, then the layout)
  return out.view(lead).contiguous(result_format(grad));
}

}  // namespace

TORCH_LIBRARY_IMPL(torchsat, CPU, m) {
  m.impl("sat", &sat_cpu);
  m.impl("sat.out", &sat_out_cpu);
  m.impl("_sat_backward", &sat_backward_cpu);
}

}  // namespace cpu
}  // namespace torchsat
