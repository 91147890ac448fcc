"""Tests for torch_ifd.distributed, ``torchrun ... -m torch_ifd denoise`` and the modules under DistributedDataParallel.

The multi-process tests start two real gloo processes: ``torchrun`` for the command line and
``torch.multiprocessing.spawn`` for DDP. Their oracles are one process doing the same work (the
command line in-process; full-batch training in the test process).
"""
import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP

import torch_ifd as ifd
from torch_ifd.cli import main
from torch_ifd.distributed import (World, backend_for, split_by_cost, threads_per_rank, torchrun_world)
from torch_ifd.io import read_image, write_image

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------
# helpers of torch_ifd.distributed
# ------------------------------------------------------------------------------------------------


def _brute_force_makespan(costs, parts):
    """The optimal largest part over every assignment of jobs to parts."""
    best = float("inf")
    for owner in itertools.product(range(parts), repeat=len(costs)):
        loads = [0.0] * parts
        for c, r in zip(costs, owner):
            loads[r] += c
        best = min(best, max(loads))
    return best


@pytest.mark.parametrize("seed", range(12))
def test_split_by_cost_is_a_partition_within_graham_bound_of_the_optimum(seed):
    g = torch.Generator().manual_seed(seed)
    n, parts = int(torch.randint(1, 8, (), generator=g)), int(torch.randint(1, 4, (), generator=g))
    costs = (torch.rand(n, generator=g) ** 3 * 1e6).round().tolist()  # skewed, like photo sizes
    split = split_by_cost(costs, parts)
    assert len(split) == parts
    assert sorted(i for part in split for i in part) == list(range(n))  # every job exactly once
    assert all(part == sorted(part) for part in split)  # original order kept within a part
    makespan = max(sum(costs[i] for i in part) for part in split)
    optimum = _brute_force_makespan(costs, parts)
    assert makespan <= (4 / 3 - 1 / (3 * parts)) * optimum + 1e-9  # Graham's bound for LPT
    assert split_by_cost(costs, parts) == split  # deterministic: every rank computes the same


def test_split_by_cost_balances_pixels_not_files():
    # one big image and many small ones: a file-count split would give one rank almost all the work
    costs = [4096 * 4096] + [512 * 512] * 8
    split = split_by_cost(costs, 2)
    assert split == [[0], list(range(1, 9))]
    assert split_by_cost([], 3) == [[], [], []]
    assert split_by_cost([5, 5], 4) == [[0], [1], [], []]


@pytest.mark.parametrize("costs, parts, needle", [
    ([1, 2], 0, "parts must be an integer >= 1"),
    ([1, 2], True, "parts must be an integer >= 1"),
    ([1, -2], 2, "costs must be finite and >= 0"),
    ([1, float("nan")], 2, "costs must be finite and >= 0"),
    ([float("inf")], 2, "costs must be finite and >= 0"),
])
def test_split_by_cost_rejects_bad_arguments(costs, parts, needle):
    with pytest.raises(ValueError, match=needle):
        split_by_cost(costs, parts)


def test_torchrun_world_reads_the_environment_and_only_under_torchrun():
    assert torchrun_world({}) is None
    assert torchrun_world({"RANK": "0"}) is None  # WORLD_SIZE missing: not torchrun
    env = {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"}
    assert torchrun_world(env) == World(rank=3, size=4, local_rank=1, local_size=2)
    assert torchrun_world({"RANK": "1", "WORLD_SIZE": "2"}) == World(1, 2, 1, 2)  # one machine
    with pytest.raises(ValueError, match="RANK must be an integer"):
        torchrun_world({"RANK": "x", "WORLD_SIZE": "2"})
    with pytest.raises(ValueError, match="inconsistent torchrun environment"):
        torchrun_world({"RANK": "2", "WORLD_SIZE": "2"})


def test_threads_and_backend_choice():
    assert threads_per_rank(2, cores=2) == 1 and threads_per_rank(3, cores=16) == 5 and threads_per_rank(8, cores=2) == 1
    assert threads_per_rank(1) >= 1
    with pytest.raises(ValueError, match="local_size"):
        threads_per_rank(0)
    assert backend_for(None) == backend_for("cpu") == backend_for(torch.device("cpu")) == "gloo"
    assert backend_for(torch.device("cuda", 1)) == "cpu:gloo,cuda:nccl"


# ------------------------------------------------------------------------------------------------
# torchrun --nproc-per-node 2 -m torch_ifd denoise FOLDER -o OUT
# ------------------------------------------------------------------------------------------------


def _torchrun(*argv, threads=None):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.pop("OMP_NUM_THREADS", None)  # as a user's shell: torchrun sets it to 1 per worker itself
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "torch_ifd", *map(str, argv)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


def _photo(seed, C, H, W):
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(0, 1, W).expand(1, C, H, W)
    return (0.2 + 0.6 * (x > 0.5) + 0.08 * torch.randn(1, C, H, W, generator=g)).clamp(0, 1)


def test_torchrun_two_ranks_write_what_one_process_writes(tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    sizes = [(3, 72, 96), (1, 40, 52), (3, 36, 44), (3, 56, 40), (1, 30, 90)]
    for i, (C, H, W) in enumerate(sizes):  # float TIFFs: the outputs keep every bit of the result
        write_image(folder / f"img{i}.tif", _photo(i, C, H, W), bit_depth=32)
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)  # fails on whichever rank reads it

    code = main(["denoise", str(folder), "-o", str(tmp_path / "one"), "-q"])
    capsys.readouterr()
    assert code == 1  # the broken file
    res = _torchrun("denoise", folder, "-o", tmp_path / "two")
    assert res.returncode == 1, res.stderr  # the failure on one rank is the run's exit status

    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert names == [f"img{i}.tif" for i in range(len(sizes))]
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == names  # the other ranks' work is kept
    for name in names:
        a, info_a = read_image(tmp_path / "one" / name)
        b, info_b = read_image(tmp_path / "two" / name)
        assert info_b.bit_depth == 32 and b.shape == a.shape
        assert torch.equal(a, b), (name, float((a - b).abs().max()))  # bit for bit
    summary = [line for line in res.stdout.splitlines() if line.startswith("denoised")]
    assert len(summary) == 1, res.stdout  # rank 0 alone reports, for all ranks
    assert summary[0].startswith("denoised 5 of 6 image(s)") and "1 failed" in summary[0]
    # shares balanced by work (pixels x colour planes: 20736 | 6720 + 4752 + 2700 + 2080 + 1), not by file count
    assert "(2 processes: 1 + 5 images" in summary[0], summary
    errors = [line for line in res.stderr.splitlines() if line.startswith("torch-ifd: error:")]
    assert len(errors) == 1 and "broken.png" in errors[0] and "nothing written for it" in errors[0], res.stderr
    assert errors[0].startswith(("torch-ifd: error: rank 0: ", "torch-ifd: error: rank 1: "))
    assert not list((tmp_path / "two").glob(".*"))  # no temporary files left behind


def test_torchrun_usage_error_is_reported_once_and_nothing_is_written(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    write_image(folder / "a.png", _photo(0, 3, 24, 24))
    write_image(folder / "b.png", _photo(1, 3, 24, 24))
    out = tmp_path / "out"
    out.mkdir()
    (out / "b.png").write_bytes(b"keep me")
    res = _torchrun("denoise", folder, "-o", out)
    assert res.returncode != 0
    errors = [line for line in res.stderr.splitlines() if line.startswith("torch-ifd: error:")]
    assert len(errors) == 1 and "exists; pass --overwrite" in errors[0], res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["b.png"] and (out / "b.png").read_bytes() == b"keep me"


def test_threads_option_is_range_checked(tmp_path, capsys):
    src = write_image(tmp_path / "a.png", _photo(0, 1, 16, 16))
    saved = torch.get_num_threads()
    try:
        assert main(["denoise", str(src), "-o", str(tmp_path / "b.png"), "-q", "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(saved)
    assert main(["denoise", str(src), "-o", str(tmp_path / "c.png"), "--threads", "0"]) == 2
    assert "--threads" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# the modules under DistributedDataParallel (2 gloo processes)
# ------------------------------------------------------------------------------------------------


class _LearnedLighting(nn.Module):
    """A learnable environment map, shaded by a SphericalIFD (its tables are buffers)."""

    def __init__(self):
        super().__init__()
        self.env = nn.Parameter(torch.rand(3, 8, 16, dtype=torch.float64) + 0.5)
        self.shader = ifd.SphericalIFD(ifd.sphere.Lambert(), order=3, lights=0, view_samples=4)

    def forward(self, normal, view):
        return self.shader.prefilter(self.env.clamp_min(0))(normal, view)


class _GainThenDenoise(nn.Module):
    """A learnable per-channel gain followed by the (differentiable) denoiser."""

    def __init__(self):
        super().__init__()
        self.gain = nn.Parameter(torch.full((1, 1, 1, 1), 0.8, dtype=torch.float64))
        self.denoiser = ifd.Denoiser(sigma=0.05)

    def forward(self, image):
        return self.denoiser(image * self.gain)


def _unit(v):
    return v / v.norm(dim=1, keepdim=True)


def _ddp_cases():
    """(name, model, full-batch inputs, targets) of each module; the batch splits over the ranks."""
    g = torch.Generator().manual_seed(1)
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(3.0, 1.5), terms=8)
    image = torch.rand(4, 1, 16, 16, generator=g, dtype=torch.float64)
    normal = _unit(torch.randn(4, 3, 2, 2, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 2.0]).view(1, 3, 1, 1))
    view = _unit(torch.tensor([0.2, 0.1, 1.0], dtype=torch.float64).view(1, 3, 1, 1)).expand(4, 3, 2, 2)
    noisy = torch.rand(4, 1, 24, 24, generator=g, dtype=torch.float64)
    torch.manual_seed(0)
    return [
        ("IFDFilter2d", ifd.IFDFilter2d(dec, learnable_weights=True).double(), (image,),
         torch.rand(4, 1, 16, 16, generator=g, dtype=torch.float64)),
        ("SphericalIFD", _LearnedLighting(), (normal, view), torch.rand(4, 3, 2, 2, generator=g, dtype=torch.float64)),
        ("Denoiser", _GainThenDenoise(), (noisy,), torch.rand(4, 1, 24, 24, generator=g, dtype=torch.float64)),
    ]


STEPS, LR = 3, 0.5


def _halves(inputs, target, which=(0, 1)):
    """The ranks' shares of the batch: ((inputs, target) of rank r for r in which)."""
    return [(tuple(x[2 * r:2 * r + 2] for x in inputs), target[2 * r:2 * r + 2]) for r in which]


def _train(model, halves):
    """STEPS of SGD on the mean over ``halves`` of their mean squared errors.

    With one half per DDP rank this is what DDP optimises: it averages the ranks' gradients.
    Returns the first step's outputs (one per half) and the final parameters.
    """
    opt = torch.optim.SGD(model.parameters(), lr=LR)
    first = None
    for _ in range(STEPS):
        outputs = [model(*x) for x, _ in halves]
        first = [o.detach() for o in outputs] if first is None else first
        loss = sum(((o - t) ** 2).mean() for o, (_, t) in zip(outputs, halves)) / len(halves)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, [p.detach().clone() for p in model.parameters()]


def _state(model):
    return {k: v.detach().clone() for k, v in itertools.chain(model.named_parameters(), model.named_buffers())}


def _ddp_worker(rank, world_size, init_file, cases_file, out_dir):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size)
    try:
        results = {}
        for name, model, inputs, target in torch.load(cases_file, weights_only=False):
            if rank == 1:  # a rank that starts out different must be overwritten by rank 0's state
                with torch.no_grad():
                    for t in itertools.chain(model.parameters(), model.buffers()):
                        if t.is_floating_point():
                            t.add_(0.25)
            ddp = DDP(model)
            synced = _state(model)
            first, final = _train(ddp, _halves(inputs, target, (rank,)))  # the ranks see different halves
            results[name] = dict(synced=synced, first=first[0], final=final)
        torch.save(results, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_modules_train_under_ddp_like_one_process_on_both_shares(tmp_path):
    cases_file = tmp_path / "cases.pt"
    torch.save(_ddp_cases(), cases_file)  # built once; every rank (and the reference) loads its own copy
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "store"), str(cases_file), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    for name, model, inputs, target in torch.load(cases_file, weights_only=False):
        state = _state(model)
        r0, r1 = ranks[0][name], ranks[1][name]
        assert r0["synced"].keys() == state.keys()
        for key, value in state.items():  # DDP broadcast rank 0's parameters and buffers; rank 1's offsets are gone
            assert torch.equal(r0["synced"][key], value), (name, key)
            assert torch.equal(r1["synced"][key], value), (name, key)
        first, reference = _train(model, _halves(inputs, target))
        for r in range(2):  # each rank computed with the synced state on its own half
            torch.testing.assert_close(ranks[r][name]["first"], first[r], rtol=1e-12, atol=1e-12)
        assert any(not torch.equal(p, state[k]) for (k, _), p in zip(model.named_parameters(), reference))  # it learnt
        for p0, p1, p in zip(r0["final"], r1["final"], reference):
            assert torch.equal(p0, p1), name  # the ranks stay in step bit for bit
            torch.testing.assert_close(p0, p, rtol=1e-9, atol=1e-12)


def test_torchrun_outcome_is_what_the_docs_say(tmp_path):
    """Issue 21, finding 19: under torchrun a failed file or a usage error ends in torchrun's own
    ChildFailedError report and exit status 1 (torchrun's, not the workers'). The workers' part, as
    docs/distributed.rst describes it: one error line, rank 0's summary, and rank 0 alone carrying
    the status (1 for a failed file, 2 for a usage error; the other rank exits 0), so that no rank is
    stopped by torchrun before it is done."""
    import re

    folder = tmp_path / "in"
    folder.mkdir()
    write_image(folder / "a.png", _photo(0, 3, 24, 24))
    (folder / "bad.png").write_bytes(b"not a png")
    res = _torchrun("denoise", folder, "-o", tmp_path / "out", "--noise", "0.05")
    assert res.returncode == 1, res.stderr
    assert re.findall(r"^\s*exitcode\s*:\s*(-?\d+)", res.stderr, re.M) == ["1"], res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("torch-ifd: error:")]
    assert len(errors) == 1 and "bad.png" in errors[0], res.stderr
    assert "denoised 1 of 2 image(s)" in res.stdout, res.stdout
    res = _torchrun("denoise", folder, "-o", tmp_path / "out", "--noise", "0.05")  # out/a.png exists now
    assert re.findall(r"^\s*exitcode\s*:\s*(-?\d+)", res.stderr, re.M) == ["2"], res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("torch-ifd: error:")]
    assert len(errors) == 1 and "exists; pass --overwrite" in errors[0], res.stderr
