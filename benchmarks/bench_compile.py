"""torch.compile on the CPU: graph breaks (torch._dynamo.explain) and compiled vs eager time, side by side.

Cases (torch backend, the one dynamo traces): the lookup path ``filter_prefiltered`` with per-pixel
angle and scale maps, ``IFDFilter2d.forward`` (prefiltering included: choosing the scale-space
slices from the map's range is a data-dependent step and breaks the graph) and
``SphericalIFD.forward``. Times are the min of ``--repeat`` calls after one warm-up call.

Run:  python benchmarks/bench_compile.py [--size 128] [--repeat 3] [--no-time]
"""
from __future__ import annotations

import argparse
import time

import torch
import torch._dynamo

import torch_ifd as ifd
from torch_ifd.planar.filter import filter_prefiltered, prefilter_stack
from torch_ifd.sphere import GGX, SphericalIFD, sphere_gbuffer


def cases(size: int):
    torch.manual_seed(0)
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(6.0, 2.0), terms=16)
    x = torch.rand(1, 3, size, size)
    a, s = torch.rand(1, 1, size, size), 1 + torch.rand(1, 1, size, size)
    pre = prefilter_stack(x, dec, (1.0, 2.0))
    layer = ifd.IFDFilter2d(dec, backend="torch")
    shader = SphericalIFD(GGX(0.4), order=6, lights=8, view_samples=16, backend="torch")
    shader.prefilter(torch.rand(3, 32, 64) + 0.1)
    gb = sphere_gbuffer(size // 2, dtype=torch.float32)
    return {
        "filter_prefiltered (lookup path)": (lambda a, s: filter_prefiltered(pre, dec, a, s, backend="torch"), (a, s)),
        "IFDFilter2d.forward": (lambda x, a: layer(x, angle=a), (x, a)),
        "SphericalIFD.forward": (lambda n, v: shader(n, v), (gb["normal"], gb["view"])),
    }


def best(fn, args, repeat: int) -> float:
    fn(*args)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-time", action="store_true", help="graph breaks only (no inductor compilation)")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, image {args.size}^2")
    for name, (fn, inputs) in cases(args.size).items():
        torch._dynamo.reset()
        e = torch._dynamo.explain(fn)(*inputs)
        line = f"{name:34s} graphs {e.graph_count}, graph breaks {e.graph_break_count}"
        if not args.no_time:
            torch._dynamo.reset()
            compiled = torch.compile(fn)
            err = float((compiled(*inputs) - fn(*inputs)).abs().max())
            te, tc = best(fn, inputs, args.repeat), best(compiled, inputs, args.repeat)
            line += f"; eager {te * 1e3:.1f} ms, compiled {tc * 1e3:.1f} ms, RATIO eager/compiled {te / tc:.2f}, max|diff| {err:.1e}"
        print(line)
        for reason in sorted({str(b.reason).splitlines()[0][:100] for b in e.break_reasons}):
            print("    break:", reason)


if __name__ == "__main__":
    main()
