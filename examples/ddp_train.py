"""Train a torchsat denoiser with DistributedDataParallel (gloo, CPU processes).

The model is a learnable box filter with one radius per channel (:class:`torchsat.nn.BoxFilter2d`,
softplus-parametrised radius) followed by a 1x1 convolution that mixes the noisy image with its
blurred version. The data is synthetic and made in the script: smooth random images (bilinear
upsampling of coarse noise) plus Gaussian noise; each rank draws its own batches. Gradients are
averaged across ranks by DDP, so every rank must end with bitwise the same parameters: the script
checks that with ``all_gather`` and prints them.

Run it on its own (spawns ``--world-size`` processes that meet at a store on 127.0.0.1 only)::

    python examples/ddp_train.py --steps 20 --world-size 2

or under torchrun, which sets RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT::

    torchrun --nproc-per-node 2 --master-addr 127.0.0.1 examples/ddp_train.py --steps 20
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel

from torchsat.nn import BoxFilter2d


class Denoiser(nn.Module):
    """Learnable per-channel box blur, then a 1x1 convolution over ``[noisy, blurred]``.

    Args:
        channels: number of image channels.
        radius: initial box radius in pixels (one per channel, learnable).
    """

    def __init__(self, channels: int = 3, radius: float = 1.0) -> None:
        super().__init__()
        self.blur = BoxFilter2d(radius, learnable=True, per_channel=channels, border="reflect")
        self.mix = nn.Conv2d(2 * channels, channels, kernel_size=1)

    def forward(self, noisy: Tensor) -> Tensor:
        """Return the denoised batch, same shape as ``noisy`` ``(N, C, H, W)``."""
        return self.mix(torch.cat([noisy, self.blur(noisy)], dim=1))


def make_batch(generator: torch.Generator, args: argparse.Namespace) -> tuple[Tensor, Tensor]:
    """Return ``(noisy, clean)`` batches of smooth random images, ``(N, 3, size, size)``."""
    coarse = torch.rand(args.batch_size, 3, args.size // 8, args.size // 8, generator=generator)
    clean = F.interpolate(coarse, size=(args.size, args.size), mode="bilinear", align_corners=False)
    noisy = clean + args.noise * torch.randn(clean.shape, generator=generator)
    return noisy, clean


def loopback_store(port: int | None) -> dist.TCPStore:
    """Start the rendezvous key-value store in this process, listening on 127.0.0.1 only.

    The socket is bound here and handed to the store (``master_listen_fd``): with ``port=None`` the
    kernel picks a free port, with no window for another program to take it, and the store does
    not listen on other interfaces (a store given only a port binds the wildcard address).
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.bind(("127.0.0.1", port or 0))
    except OSError as exc:
        sock.close()
        raise SystemExit(f"--port: cannot listen on 127.0.0.1:{port}: {exc}") from exc
    sock.listen()
    bound = sock.getsockname()[1]
    store = dist.TCPStore("127.0.0.1", bound, is_master=True, master_listen_fd=sock.fileno(), wait_for_workers=False)
    sock.detach()  # the store owns the descriptor now and closes it
    return store


def train(rank: int, world_size: int, port: int | None, args: argparse.Namespace) -> None:
    """Body of one rank: join the group, train ``args.steps`` steps, compare parameters.

    ``port`` is the loopback store started by :func:`main`; ``None`` under torchrun (``env://``).
    """
    torch.set_num_threads(args.threads)
    if port is None:
        dist.init_process_group("gloo", init_method="env://", rank=rank, world_size=world_size)
    else:
        store = dist.TCPStore("127.0.0.1", port, is_master=False)
        dist.init_process_group("gloo", store=store, rank=rank, world_size=world_size)
    try:
        torch.manual_seed(args.seed)  # the same initial model everywhere (DDP also broadcasts it)
        model = DistributedDataParallel(Denoiser())
        opt = torch.optim.Adam(model.parameters(), lr=args.lr)
        generator = torch.Generator().manual_seed(args.seed * 1000 + rank + 1)  # per-rank data
        losses = []
        t_start = time.perf_counter()
        for step in range(1, args.steps + 1):
            t0 = time.perf_counter()
            noisy, clean = make_batch(generator, args)
            loss = F.mse_loss(model(noisy), clean)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            mean_loss = loss.detach().clone()
            dist.all_reduce(mean_loss)
            mean_loss /= world_size
            losses.append(mean_loss.item())
            if rank == 0:
                radius = model.module.blur.radius.detach().tolist()
                print(
                    f"step {step:4d}/{args.steps}  loss {losses[-1]:.6f}  "
                    f"radius [{', '.join(f'{r:.4f}' for r in radius)}]  "
                    f"{1e3 * (time.perf_counter() - t0):.1f} ms",
                    flush=True,
                )
        elapsed = time.perf_counter() - t_start

        # Every rank applied the same averaged gradients: the parameters must agree bitwise.
        flat = torch.cat([p.detach().reshape(-1) for p in model.module.parameters()])
        gathered = [torch.empty_like(flat) for _ in range(world_size)]
        dist.all_gather(gathered, flat)
        max_diff = max((g - gathered[0]).abs().max().item() for g in gathered)
        if rank == 0:
            params = {n: p.detach().reshape(-1).tolist() for n, p in model.module.named_parameters()}
            print(f"trained {args.steps} steps on {world_size} ranks in {elapsed:.2f} s")
            print(f"blur radius per channel: {model.module.blur.radius.detach().tolist()}")
            for name, values in params.items():
                shown = ", ".join(f"{v:+.6f}" for v in values[:8]) + (" ..." if len(values) > 8 else "")
                print(f"  {name} ({len(values)}): {shown}")
            verdict = "agree (bitwise)" if max_diff == 0 else "DISAGREE"
            print(f"parameters across {world_size} ranks {verdict}: max |difference| = {max_diff:.3g}")
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(
                        {
                            "world_size": world_size,
                            "steps": args.steps,
                            "losses": losses,
                            "max_param_difference": max_diff,
                            "radius": model.module.blur.radius.detach().tolist(),
                            "params": params,
                            "flat_params_per_rank": [g.tolist() for g in gathered],
                            "seconds": elapsed,
                        },
                        f,
                        indent=1,
                    )
        if max_diff != 0:
            raise RuntimeError(f"rank {rank}: parameters differ across ranks by up to {max_diff}")
    finally:
        dist.barrier()  # no rank tears the group down while another still talks to it
        dist.destroy_process_group()


def spawned_train(rank: int, world_size: int, port: int | None, args: argparse.Namespace) -> None:
    """:func:`train` in a process of ``mp.spawn``, which then exits at once.

    The work is done and the process group destroyed by then; what is left is the interpreter's
    own teardown, where gloo's threads can still abort the process ("terminate called without an
    active exception", SIGABRT: measured once in 16 runs on a loaded 2-core machine, always after
    both ranks had destroyed the group). Exiting without that teardown keeps the exit code honest.
    """
    train(rank, world_size, port, args)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20, help="optimiser steps (default: 20)")
    parser.add_argument("--world-size", type=int, default=2, help="processes to spawn (default: 2)")
    parser.add_argument("--port", type=int, default=None, help="rendezvous port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--batch-size", type=int, default=8, help="images per rank and step (default: 8)")
    parser.add_argument("--size", type=int, default=32, help="image height and width (default: 32)")
    parser.add_argument("--noise", type=float, default=0.2, help="noise standard deviation (default: 0.2)")
    parser.add_argument("--lr", type=float, default=0.02, help="Adam learning rate (default: 0.02)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process (default: 1)")
    parser.add_argument("--json", default=None, help="write losses and parameters here (rank 0)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.world_size < 1 or args.size < 8:
        parser.error(
            f"--steps and --world-size must be >= 1 and --size >= 8, got {args.steps}, {args.world_size}, {args.size}"
        )
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:  # launched by torchrun
        train(int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), None, args)
        return
    if sys.platform.startswith("linux"):
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")  # gloo's own connections: loopback only
    store = loopback_store(args.port)  # lives until every rank is done
    print(f"spawning {args.world_size} gloo processes, rendezvous at 127.0.0.1:{store.port}", flush=True)
    mp.spawn(spawned_train, args=(args.world_size, store.port, args), nprocs=args.world_size)


if __name__ == "__main__":
    main()
