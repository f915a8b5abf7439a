// The torchsat::_C Python module (version and build configuration) and the operator library.
// Each csrc/ops/*.cpp adds its schemas with TORCH_LIBRARY_FRAGMENT.
// pybind11 as torch ships it, not <torch/extension.h>: that header pulls in the whole C++
// frontend (torch/all.h) and tripled this file's compile time for a dict and three functions.
#include <pybind11/pybind11.h>
#include <torch/headeronly/version.h>
#include <torch/library.h>

#include <string>

#include "ops/cpu/box_filter_local.h"
#include "ops/cpu/scan.h"

TORCH_LIBRARY(torchsat, m) {}

namespace {

pybind11::dict build_config() {
  pybind11::dict d;
  d["version"] = TORCHSAT_VERSION;
  d["torch_version"] = TORCH_VERSION;
  d["openmp"] = static_cast<bool>(TORCHSAT_OPENMP);
  d["sanitize"] = static_cast<bool>(TORCHSAT_SANITIZE);
  d["simd"] = torchsat::cpu::simd_name(torchsat::cpu::simd_level());
  d["simd_supported"] = torchsat::cpu::simd_name(torchsat::cpu::simd_supported());
  d["simd_cpu"] = torchsat::cpu::simd_name(torchsat::cpu::simd_cpu());
  d["simd_compiled"] = torchsat::cpu::simd_name(torchsat::cpu::simd_compiled());
  d["compiler"] = __VERSION__;
  return d;
}

std::string set_simd(const std::string& name) {
  using torchsat::cpu::Simd;
  Simd level;
  if (name == "scalar") level = Simd::Scalar;
  else if (name == "avx2") level = Simd::Avx2;
  else if (name == "avx512f") level = Simd::Avx512;
  else throw pybind11::value_error("set_simd(): name must be 'scalar', 'avx2' or 'avx512f', but got '" + name + "'");
  return torchsat::cpu::simd_name(torchsat::cpu::set_simd(level));
}

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "torchsat compiled core: operators are registered as torch.ops.torchsat.*";
  m.attr("__version__") = TORCHSAT_VERSION;
  m.def("build_config", &build_config, "Version, torch version, OpenMP, SIMD path chosen at run time.");
  m.def("set_simd", &set_simd, pybind11::arg("name"),
        "Force the SIMD path ('scalar', 'avx2', 'avx512f'); returns the previous one.");
  m.def("set_local_tables", &torchsat::cpu::set_local_tables, pybind11::arg("enabled"),
        "Let box_filter use strip-local tables where it can (the default) or always the image-sized "
        "table (for tests and benchmarks); returns the previous setting.");
  m.def("local_tables_route", &torchsat::cpu::local_tables_route, pybind11::arg("n"), pybind11::arg("c"),
        pybind11::arg("h"), pybind11::arg("w"), pybind11::arg("ry_max"), pybind11::arg("rx_max"),
        "Whether box_filter with per-pixel radii up to (ry_max, rx_max), shared by the c channels of an "
        "(n, c, h, w) image, takes the strip-local tables at this SIMD level and thread count (for tests).");
  auto route = [](bool backward) {
    return [backward](int64_t n, int64_t c, int64_t h, int64_t w, double ry_max, double rx_max,
                      const std::string& border) {
      return torchsat::cpu::route_name(n, c, h, w, ry_max, rx_max, border, backward);
    };
  };
  m.def("forward_route", route(false), pybind11::arg("n"), pybind11::arg("c"), pybind11::arg("h"),
        pybind11::arg("w"), pybind11::arg("ry_max"), pybind11::arg("rx_max"), pybind11::arg("border") = "normalize",
        "The route of box_filter's forward pass with per-pixel radii up to (ry_max, rx_max), shared by the c "
        "channels of an (n, c, h, w) image: 'local' (strip-local tables), 'cell table' (one image-sized "
        "table of channel cells) or 'tables' (image-sized float64 tables a plane), at this SIMD level and "
        "thread count (for tests).");
  m.def("backward_route", route(true), pybind11::arg("n"), pybind11::arg("c"), pybind11::arg("h"),
        pybind11::arg("w"), pybind11::arg("ry_max"), pybind11::arg("rx_max"), pybind11::arg("border") = "normalize",
        "The route of box_filter's image gradient, as forward_route: 'local', 'cell table' (one image-sized "
        "table gradient of channel cells) or 'tables' (for tests).");
}
