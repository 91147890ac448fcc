"""torch.compile on the CPU: graph breaks (torch._dynamo.explain) and compiled vs eager time, side by side.

Cases (``backend="auto"``: the numba kernels eager, their custom ops compiled; ``--torch`` for the
torch path): ``IFDFilter2d.forward`` with a per-pixel angle map (prefiltering included),
``IFDFilter2d.forward`` with a constant transform (the shift path), the lookup path
``filter_prefiltered`` alone, ``SphericalIFD.forward``, the denoiser's Wiener step
``dct_shrink`` on three planes and the whole denoiser ``denoise`` (its noise model estimated, on an
RGB image of ``--size`` plus 8 px: enough blocks for a model). Times: eager and compiled calls
interleaved, ``--repeat`` rounds after one warm-up call each, min of the rounds; one intra-op
thread by default (``--threads``), as a loaded machine's timings are otherwise noise.

Run:  python benchmarks/bench_compile.py [--size 128] [--repeat 5] [--threads 1] [--torch] [--no-time]
"""
from __future__ import annotations

import argparse
import time

import torch
import torch._dynamo

import torch_ifd as ifd
from torch_ifd.planar.filter import filter_prefiltered, prefilter_stack
from torch_ifd.shrinkage import dct_shrink
from torch_ifd.sphere import GGX, SphericalIFD, sphere_gbuffer


def cases(size: int, backend: str):
    torch.manual_seed(0)
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(6.0, 2.0), terms=16)
    x = torch.rand(1, 3, size, size)
    a, s = torch.rand(1, 1, size, size), 1 + torch.rand(1, 1, size, size)
    pre = prefilter_stack(x, dec, (1.0, 2.0))
    layer = ifd.IFDFilter2d(dec, backend=backend)
    shader = SphericalIFD(GGX(0.4), order=6, lights=8, view_samples=16, backend=backend)
    shader.prefilter(torch.rand(3, 32, 64) + 0.1)
    gb = sphere_gbuffer(size // 2, dtype=torch.float32)
    guide = torch.rand(3, 1, size, size)
    noisy = guide + 0.1 * torch.randn_like(guide)
    psd, level = torch.ones(3, 8, 8), torch.full_like(noisy, 0.01)
    side = size + 8  # 128 px hold too few blocks to estimate a noise model from (it falls back, with a notice)
    photo = torch.linspace(0.1, 0.9, side).expand(1, 3, side, side) + 0.05 * torch.randn(1, 3, side, side)
    return {
        "IFDFilter2d.forward (angle map)": (lambda x, a: layer(x, angle=a), (x, a)),
        "IFDFilter2d.forward (constant)": (lambda x: layer(x, angle=0.5, scale=1.5), (x,)),
        "filter_prefiltered (lookup path)": (lambda a, s: filter_prefiltered(pre, dec, a, s, backend=backend), (a, s)),
        "SphericalIFD.forward": (lambda n, v: shader(n, v), (gb["normal"], gb["view"])),
        "dct_shrink (Wiener step)": (lambda y, g: dct_shrink(y, g, psd=psd, level=level, backend=backend)[0],
                                     (noisy, guide)),
        "denoise (estimated noise model)": (lambda x: ifd.denoise(x), (photo,)),
    }


def interleaved_best(fns, args, repeat: int):
    """Min over ``repeat`` rounds of each function's time, the functions called in turn each round."""
    for fn in fns:
        fn(*args)
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn(*args)
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--torch", action="store_true", help="backend='torch' (the path dynamo traces op by op)")
    ap.add_argument("--only", default="", help="run the cases whose name contains this text")
    ap.add_argument("--no-time", action="store_true", help="graph breaks only (no inductor compilation)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    backend = "torch" if args.torch else "auto"
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, image {args.size}^2, backend {backend!r}")
    for name, (fn, inputs) in cases(args.size, backend).items():
        if args.only not in name:
            continue
        torch._dynamo.reset()
        e = torch._dynamo.explain(fn)(*inputs)
        line = f"{name:34s} graphs {e.graph_count}, graph breaks {e.graph_break_count}"
        if not args.no_time:
            torch._dynamo.reset()
            compiled = torch.compile(fn, fullgraph=e.graph_break_count == 0)
            err = float((compiled(*inputs) - fn(*inputs)).abs().max())
            te, tc = interleaved_best([fn, compiled], inputs, args.repeat)
            line += (f"; eager {te * 1e3:.1f} ms, compiled {tc * 1e3:.1f} ms, compiled/eager {tc / te:.3f}, "
                     f"max|diff| {err:.1e}")
        print(line, flush=True)
        for reason in sorted({str(b.reason).splitlines()[0][:100] for b in e.break_reasons}):
            print("    break:", reason)


if __name__ == "__main__":
    main()
