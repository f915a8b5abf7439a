"""``python -m torchsat``: print the version and the build configuration."""

import torch

import torchsat


def main() -> None:
    """Print torchsat's version and build configuration."""
    cfg = torchsat.build_config()
    print(f"torchsat {cfg['version']}")
    print(f"  torch (built against): {cfg['torch_version']}   torch (running): {torch.__version__}")
    print(f"  OpenMP (at::parallel_for): {'on' if cfg['openmp'] else 'off'}   threads: {torch.get_num_threads()}")
    print(f"  SIMD path at run time: {cfg['simd']} (best supported: {cfg['simd_supported']}; "
          f"CPU: {cfg['simd_cpu']}, compiled up to: {cfg['simd_compiled']})")
    print(f"  sanitizers: {'on' if cfg['sanitize'] else 'off'}   compiler: {cfg['compiler']}")


if __name__ == "__main__":
    main()
