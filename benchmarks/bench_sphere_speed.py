"""Glossy shading at the defaults, before and after the octahedral residual pyramid, in one run.

GGX 0.3, order 12, 256 lights, ``residual_samples="auto"`` (96), a 512x512 sphere G-buffer
(float32) under the full city map (1024x512), the fused CPU path. Each variant is timed in
interleaved rounds (min of ``--repeat``), with one thread (``torch.set_num_threads(1)``, which also
sets numba's pool) and this process's CPU time, so that the ratio survives other load on the
machine; ``--threads`` adds a row of wall times with more threads.

* ``before``: the residual detail of ``--before`` (``residual.py`` and ``_residual_numba.py`` read
  from git; default the commit before this change): the lat-long pyramid, with two ``atan2``, a
  ``log2`` and the GGX sampling per sample; the band and light kernels (unchanged) and the glue of
  this version;
* ``after``: this version;
* ``no residual``: ``residual_samples=0`` (this version), the floor the correction adds to.

Also prints the largest difference between the two corrections relative to the shaded radiance.

Run:  python benchmarks/bench_sphere_speed.py [--repeat 3] [--threads 2] [--size 512]
"""
from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import time

import torch

# the checkout this file is in, before any installed copy: the "after" is this version
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(1, os.path.dirname(os.path.abspath(__file__)))
import torch_ifd.sphere.environment as environment
import torch_ifd.sphere.shading as shading
from torch_ifd.sphere import GGX, SphericalIFD, bundled_envmap_path, read_envmap, sphere_gbuffer

from bench_sphere import interleaved_min  # noqa: E402 - the interleaved timing of the sphere benchmarks

BEFORE = "4ade134"
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _module_at(revision: str, path: str, name: str):
    """``path`` of the package at ``revision`` (git) as module ``name`` of ``torch_ifd.sphere``."""
    src = subprocess.run(["git", "show", f"{revision}:{path}"], cwd=_ROOT, capture_output=True, text=True,
                         check=True).stdout
    src = src.replace("cache=True", "cache=False").replace("from ._residual_numba import",
                                                           "from torch_ifd.sphere._residual_numba_before import")
    file = os.path.join(tempfile.mkdtemp(prefix="torch_ifd_before_"), os.path.basename(path))
    with open(file, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location(f"torch_ifd.sphere.{name}", file)
    module = importlib.util.module_from_spec(spec)
    module.__package__ = "torch_ifd.sphere"
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def _captured_residual():
    """Record the residual maps and SH coefficients that ``prefilter`` builds the detail from."""
    seen = []
    original = environment.residual_detail

    def capture(residual, sh):
        seen.append((residual, sh))
        return original(residual, sh)

    environment.residual_detail = capture
    try:
        yield seen
    finally:
        environment.residual_detail = original


@contextlib.contextmanager
def _old_residual(old, detail):
    """Inside the block, shading corrects with ``old.detail_correction_fused`` on the old ``detail``,
    with the old default count of directions."""
    saved = shading.detail_correction_fused

    def fused(_detail, brdf, samples, *sub, **_nodes):
        return old.detail_correction_fused(detail, brdf, old.auto_residual_samples(brdf), *sub)

    shading.detail_correction_fused = fused
    try:
        yield
    finally:
        shading.detail_correction_fused = saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="also time with this many threads")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--before", default=BEFORE)
    args = ap.parse_args()
    _module_at(args.before, "torch_ifd/sphere/_residual_numba.py", "_residual_numba_before")
    old = _module_at(args.before, "torch_ifd/sphere/residual.py", "_residual_before")
    env = read_envmap(bundled_envmap_path("city"))
    gb = sphere_gbuffer(args.size, dtype=torch.float32)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    npx = int(m.sum())
    with _captured_residual() as seen:
        after = SphericalIFD(GGX(0.3), 12, 256).prefilter(env)
    residual, sh = seen[-1]
    old_detail = old.residual_detail(residual, sh)
    plain = SphericalIFD(GGX(0.3), 12, 256, residual_samples=0).prefilter(env)

    def before():
        with _old_residual(old, old_detail):
            return after(n, v, mask=m)

    funcs = {"before": before, "after": lambda: after(n, v, mask=m), "no residual": lambda: plain(n, v, mask=m)}
    ref = before()
    diff = float((after(n, v, mask=m) - ref).abs().max() / ref.abs().max())
    print(f"GGX 0.3, order 12, 256 lights, residual_samples='auto' (before {old.auto_residual_samples(GGX(0.3))}, "
          f"after {after.residual_samples}); {args.size}x{args.size} "
          f"sphere ({npx} shaded pixels), city 1024x512, float32; before = {args.before}; load average "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"max |after - before| / max radiance: {diff:.2e}")
    saved = torch.get_num_threads()
    for threads in [1] + ([args.threads] if args.threads else []):
        torch.set_num_threads(threads)  # also numba's pool (torch_ifd._backends)
        clock = time.process_time if threads == 1 else time.perf_counter
        best = interleaved_min(funcs, args.repeat, clock)
        row = ", ".join(f"{k} {t:.3f} s ({npx / t / 1e6:.3f} M px/s, {args.size ** 2 / t / 1e6:.3f} M of the "
                        f"{args.size}² image/s)" for k, t in best.items())
        print(f"{threads} thread(s), {'CPU' if threads == 1 else 'wall'} time, min of {args.repeat} interleaved: {row}; before/after {best['before'] / best['after']:.2f}x",
              flush=True)
    torch.set_num_threads(saved)
    print(f"load average after: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
