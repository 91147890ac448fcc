"""``torch-ifd denoise`` under torchrun: rank 0 checks and plans, every rank denoises its share of
the images (balanced by pixels x colour planes), rank 0 reports (see :mod:`torch_ifd.distributed`).
"""
from __future__ import annotations

import time
from pathlib import Path

from ._common import EXIT_FAILED, EXIT_OK, CLIError
from .denoise import (check_save_noise, denoise_pairs, load_mask, load_noise_profile, plan_denoise, run_demo,
                      set_threads, summary_line)
from .files import header_cost

__all__ = ["run_denoise_ranks"]

def _rank_device(device, world):
    """``--device`` of one rank: ``cuda`` without an index is GPU ``LOCAL_RANK`` (modulo the GPUs there are).

    Ranks may share a GPU: the command exchanges only Python objects, over gloo.
    """
    import torch

    if device is None:
        return torch.device("cpu")
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", world.local_rank % max(1, torch.cuda.device_count()))
    return device


def run_denoise_ranks(args, world) -> int:
    """``denoise`` under torchrun: rank 0 checks and plans, every rank denoises its share, rank 0 reports.

    The shares are balanced by work, pixels x colour planes as the headers declare them
    (:func:`torch_ifd.distributed.split_by_cost`). Each rank writes its own outputs atomically, so a file that fails, or a rank
    that dies, loses nothing that others wrote. Rank 0 exits 1 when any file failed on any rank.
    """
    from .. import distributed

    if not args.inputs:
        if world.rank != 0:
            return EXIT_OK
        set_threads(args, world)
        if args.mask:
            raise CLIError("--mask needs INPUT images")
        load_noise_profile(args)
        check_save_noise(args, [(Path("<demo>"), Path(args.output or "torch_ifd_denoise_demo.png"))])
        return run_demo(args)  # one image: rank 0 alone
    set_threads(args, world)
    device = _rank_device(args.device, world)
    with distributed.process_group(world, device):
        plan = (None, None, None, None, 0)
        mask = None
        if world.rank == 0:  # one rank checks the file system, so ranks do not race each other's outputs
            try:
                load_noise_profile(args)
                pairs, folder_mode, unreadable = plan_denoise(args)
                check_save_noise(args, pairs)
                mask = load_mask(args.mask, args, device) if args.mask else None
                plan = (pairs, folder_mode, [header_cost(src) for src, _ in pairs], None, unreadable)
            except CLIError as e:
                plan = (None, None, None, (str(e), e.code), 0)
            except (ValueError, OSError) as e:  # as main() reports them, but the other ranks must hear of it
                plan = (None, None, None, (str(e), EXIT_FAILED), 0)
        pairs, folder_mode, costs, error, unreadable = distributed.broadcast_object(plan)
        if error is not None:  # rank 0 alone carries the status (see below), so it is never cut short
            if world.rank == 0:
                raise CLIError(*error)
            return EXIT_OK
        if world.rank != 0:
            load_noise_profile(args)  # rank 0 checked the options
            if args.mask:
                mask = load_mask(args.mask, args, device)
        t0 = time.perf_counter()
        mine = [pairs[i] for i in distributed.split_by_cost(costs, world.size)[world.rank]]
        failed = denoise_pairs(mine, args, mask, device, who=f"rank {world.rank}")
        report = (len(mine), len(failed), time.perf_counter() - t0)
        reports = distributed.gather_objects(report)
        seconds = time.perf_counter() - t0
    if world.rank != 0:
        # rank 0 alone carries the status: a rank exiting non-zero first would make torchrun stop
        # the others (SIGTERM), rank 0 perhaps before its summary is out
        return EXIT_OK
    n_failed = sum(r[1] for r in reports)
    if not args.quiet:
        line = summary_line(len(pairs), n_failed, seconds, pairs[0][1].parent if folder_mode else pairs[0][1],
                             unreadable)
        shares = " + ".join(str(r[0]) for r in reports)
        busy = " + ".join(f"{r[2]:.2f}" for r in reports)
        print(f"{line} ({world.size} processes: {shares} images, busy {busy} s)")
    return EXIT_FAILED if n_failed or unreadable else EXIT_OK
