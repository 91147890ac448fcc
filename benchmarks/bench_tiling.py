"""Tiled filtering of large images: peak memory, equality with one pass, and the time it costs.

A grayscale image with a per-pixel angle and scale (scales 1..4) is filtered with a 64-term
decomposition of an 8 x 2 anisotropic Gaussian through :func:`torch_ifd.ifd_filter2d`.

* **ratio** (in this process): the same image filtered in one pass (``max_memory`` unbounded),
  tiled (the default bound) and tiled in place (``out=image``, on a copy made outside the timing),
  interleaved, min of ``--repeats``; prints wall and CPU times per pixel, the ratios to one pass
  and the max abs differences.
* **rss** (a fresh subprocess per run): peak resident memory (``getrusage``) of filtering a
  ``--rss-size`` image, next to the memory its inputs and output take by themselves. The maps are
  float16 by default (``--maps-dtype``): at 16384^2 each float32 map is 1 GiB. ``--in-place``
  filters with ``out=image``: no output beyond the inputs (with float32 maps at 16384^2 the
  inputs alone are 3 GiB, and a separate output would make it 4).

At 4096^2 and above the default bound gives the tiles of a 16384^2 image (2048 px, halo 236);
``--max-memory`` picks smaller tiles for a quicker, more pessimistic run (more halo per pixel); it
applies to the rss run too, where a smaller bound trades time for headroom.

Run:  python benchmarks/bench_tiling.py [--size 4096] [--repeats 2] [--max-memory BYTES] [--rss-size 16384]
      [--maps-dtype float32] [--in-place] [--skip-ratio] [--skip-rss]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import torch

import torch_ifd as ifd


def decomposition():
    return ifd.decompose2d(ifd.anisotropic_gaussian(8.0, 2.0), terms=64)


def make_inputs(n: int, maps_dtype: torch.dtype, seed: int = 0):
    """Image (1, 1, n, n) float32 and smooth angle/scale maps, filled row band by row band (no
    full-size temporaries)."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(1, 1, n, n, generator=g)
    angle = torch.empty(1, 1, n, n, dtype=maps_dtype)
    scale = torch.empty(1, 1, n, n, dtype=maps_dtype)
    x = torch.arange(n, dtype=torch.float32)
    band = max(1, 2**22 // n)
    for y0 in range(0, n, band):
        y = torch.arange(y0, min(n, y0 + band), dtype=torch.float32)[:, None]
        angle[0, 0, y0:y0 + band] = 3.0 * x / n + 2.0 * y / n
        scale[0, 0, y0:y0 + band] = 2.5 + 1.5 * torch.sin(x / 97.0 + y / 131.0)
    return image, angle, scale


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def child_rss(n: int, maps_dtype: str, in_place: bool = False, max_memory=None) -> None:
    """Filter an n x n image in this (fresh) process and print a JSON line of memory and time."""
    dtype = getattr(torch, maps_dtype)
    dec = decomposition()
    ifd.ifd_filter2d(torch.rand(1, 1, 64, 64), dec, torch.rand(1, 1, 64, 64), 1 + torch.rand(1, 1, 64, 64))  # compile
    image, angle, scale = make_inputs(n, dtype)
    before = peak_rss_mib()
    t = time.perf_counter()
    out = ifd.ifd_filter2d(image, dec, angle, scale, out=image if in_place else None, max_memory=max_memory)
    wall = time.perf_counter() - t
    peak = peak_rss_mib()
    lo, hi = torch.aminmax(out)  # no temporaries (isfinite(out) would take 1.8 GB at 16384^2)
    finite = bool(torch.isfinite(lo) & torch.isfinite(hi))
    data = sum(v.numel() * v.element_size() for v in {id(v): v for v in (image, angle, scale, out)}.values()) / 2**20
    print(json.dumps({"size": n, "maps_dtype": maps_dtype, "in_place": in_place, "max_memory": max_memory,
                      "peak_rss_mib": peak,
                      "rss_before_call_mib": before, "inputs_and_output_mib": data, "wall_s": wall,
                      "finite": finite, "process_peak_rss_mib": peak_rss_mib()}))


def ratio(n: int, repeats: int, max_memory: int) -> None:
    dec = decomposition()
    image, angle, scale = make_inputs(n, torch.float32)
    runs = {"one pass": dict(max_memory=2**62), "tiled": dict(max_memory=max_memory),
            "in place": dict(max_memory=max_memory, in_place=True)}
    ifd.ifd_filter2d(image[..., :64, :64], dec, angle[..., :64, :64], scale[..., :64, :64])  # compile
    best = {k: (float("inf"), float("inf")) for k in runs}
    outs = {}
    for _ in range(repeats):
        for name, kw in runs.items():
            kw = dict(kw)
            src = image.clone() if kw.pop("in_place", False) else image  # the copy is not timed
            w, c = time.perf_counter(), time.process_time()
            outs[name] = ifd.ifd_filter2d(src, dec, angle, scale, out=src if src is not image else None, **kw)
            w, c = time.perf_counter() - w, time.process_time() - c
            best[name] = (min(best[name][0], w), min(best[name][1], c))
    plan = ifd.planar._plan.tile_plan(image, dec, (float(scale.min()), float(scale.max())), 3, max_memory)
    mpx = n * n / 1e6
    print(f"{n} x {n} grayscale, 64 terms, per-pixel angle and scale 1..4; tile, halo = {plan}; "
          f"load average {os.getloadavg()[0]:.1f}")
    for name, (w, c) in best.items():
        print(f"  {name:9s} wall {w:8.2f} s ({w / mpx:.3f} s/Mpx)   cpu {c:8.2f} s")
    for name in ("tiled", "in place"):
        print(f"  {name} / one pass: wall {best[name][0] / best['one pass'][0]:.3f}, "
              f"cpu {best[name][1] / best['one pass'][1]:.3f}; max |{name} - one pass| = "
              f"{float((outs[name] - outs['one pass']).abs().max()):.3g} (output max {float(outs['one pass'].abs().max()):.3g})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--max-memory", type=int, default=None,
                    help="max_memory (bytes) of the tiled and rss runs (default: the library's default bound)")
    ap.add_argument("--rss-size", type=int, default=16384)
    ap.add_argument("--maps-dtype", default="float16", choices=["float16", "bfloat16", "float32"])
    ap.add_argument("--in-place", action="store_true", help="rss run: filter with out=image")
    ap.add_argument("--skip-ratio", action="store_true")
    ap.add_argument("--skip-rss", action="store_true")
    ap.add_argument("--child-rss", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_rss:
        return child_rss(args.child_rss, args.maps_dtype, args.in_place, args.max_memory)
    if not args.skip_ratio:
        ratio(args.size, args.repeats, args.max_memory or ifd.planar.filter.DEFAULT_MAX_MEMORY)
    if not args.skip_rss:
        proc = subprocess.run([sys.executable, __file__, "--child-rss", str(args.rss_size), "--maps-dtype", args.maps_dtype]
                              + ["--in-place"] * args.in_place
                              + ([] if args.max_memory is None else ["--max-memory", str(args.max_memory)]),
                              capture_output=True, text=True, check=True)
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        print(f"{r['size']} x {r['size']} grayscale, {r['maps_dtype']} maps{', in place' if r['in_place'] else ''}, max_memory {r['max_memory'] or 'default'}: peak RSS {r['peak_rss_mib']:.0f} MiB "
              f"(inputs and output alone {r['inputs_and_output_mib']:.0f} MiB; RSS before the call "
              f"{r['rss_before_call_mib']:.0f} MiB), {r['wall_s']:.0f} s, finite {r['finite']}; "
              f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
