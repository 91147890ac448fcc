"""Glossy shading at the defaults, before and after the float32 / two-pass sphere kernels, in one run.

GGX 0.3, order 12, 256 lights, ``residual_samples="auto"`` (128), a 512x512 sphere G-buffer
(float32) under the full city map (1024x512), the fused CPU path. Each variant is timed in
interleaved rounds (min of ``--repeat``), with one thread (``torch.set_num_threads(1)``, which also
sets numba's pool) and this process's CPU time, so that the ratio survives other load on the
machine; ``--threads`` adds a row of wall times with more threads.

* ``before``: the fused path of ``--before`` (``_evaluate.shade_fused``,
  ``residual.detail_correction_fused`` and the three kernels they call, read from git; default the
  last commit before this change): float64 kernels whatever the pixels' dtype, ``atan2`` from libm,
  one loop per lookup; the tables and the rest of the glue of this version;
* ``after``: this version (float32 pixels: float32 kernels);
* ``no residual``: ``residual_samples=0`` (this version), the floor the correction adds to.

Then, for ``before`` and ``after``, the CPU time of each kernel (band lookups ``shade_kernel``,
lights ``lights_kernel``, residual ``detail_kernel``; min over ``--repeat`` runs, one thread), and
the largest difference of the two results relative to the shaded radiance.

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
import torch_ifd.sphere.shading as shading
from torch_ifd.sphere import GGX, SphericalIFD, bundled_envmap_path, read_envmap, sphere_gbuffer

from bench_sphere import interleaved_min  # noqa: E402 - the interleaved timing of the sphere benchmarks

BEFORE = "2888325"
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the old modules' relative imports of the kernel files, pointed at the old copies
_REDIRECT = {"from ._shade_numba import": "from torch_ifd.sphere._shade_numba_before import",
             "from ._residual_numba import": "from torch_ifd.sphere._residual_numba_before import"}
KERNELS = (("_shade_numba", "shade_kernel"), ("_shade_numba", "lights_kernel"), ("_residual_numba", "detail_kernel"))


def _module_at(revision: str, path: str, name: str):
    """``path`` of the package at ``revision`` (git) as module ``name`` of ``torch_ifd.sphere``."""
    src = subprocess.run(["git", "show", f"{revision}:{path}"], cwd=_ROOT, capture_output=True, text=True,
                         check=True).stdout
    src = src.replace("cache=True", "cache=False")
    for old, new in _REDIRECT.items():
        src = src.replace(old, new)
    file = os.path.join(tempfile.mkdtemp(prefix="torch_ifd_before_"), os.path.basename(path))
    with open(file, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location(f"torch_ifd.sphere.{name}", file)
    module = importlib.util.module_from_spec(spec)
    module.__package__ = "torch_ifd.sphere"
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def old_fused_path(revision: str):
    """``(shade_fused, detail_correction_fused, kernel modules)`` of ``revision``."""
    kernels = {"_shade_numba": _module_at(revision, "torch_ifd/sphere/_shade_numba.py", "_shade_numba_before")}
    kernels["_residual_numba"] = _module_at(revision, "torch_ifd/sphere/_residual_numba.py", "_residual_numba_before")
    evaluate = _module_at(revision, "torch_ifd/sphere/_evaluate.py", "_evaluate_before")
    residual = _module_at(revision, "torch_ifd/sphere/residual.py", "_residual_before")
    return evaluate.shade_fused, residual.detail_correction_fused, kernels


@contextlib.contextmanager
def _patched(module, **attrs):
    saved = {k: getattr(module, k) for k in attrs}
    for k, v in attrs.items():
        setattr(module, k, v)
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(module, k, v)


@contextlib.contextmanager
def kernel_clock(modules, seen):
    """Inside the block, the CPU time of each kernel call of ``modules`` is added to ``seen[name]``."""
    with contextlib.ExitStack() as stack:
        for mod, name in KERNELS:
            kernel = getattr(modules[mod], name)

            def timed(*args, _kernel=kernel, _name=name):
                t = time.process_time()
                _kernel(*args)
                seen[_name] = seen.get(_name, 0.0) + time.process_time() - t
            stack.enter_context(_patched(modules[mod], **{name: timed}))
        yield


def kernel_split(variants, repeat):
    """``{variant: {kernel: min CPU seconds}}`` of ``variants`` ``{name: (callable, kernel modules)}``."""
    best = {}
    for _ in range(repeat):
        for key, (func, modules) in variants.items():
            seen = {}
            with kernel_clock(modules, seen):
                func()
            row = best.setdefault(key, {})
            for name, t in seen.items():
                row[name] = min(row.get(name, float("inf")), t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="also time with this many threads")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--before", default=BEFORE)
    args = ap.parse_args()
    old_shade, old_detail, old_kernels = old_fused_path(args.before)
    import torch_ifd.sphere._residual_numba as residual_numba
    import torch_ifd.sphere._shade_numba as shade_numba
    new_kernels = {"_shade_numba": shade_numba, "_residual_numba": residual_numba}
    env = read_envmap(bundled_envmap_path("city"))
    gb = sphere_gbuffer(args.size, dtype=torch.float32)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    npx = int(m.sum())
    after = SphericalIFD(GGX(0.3), 12, 256).prefilter(env)
    plain = SphericalIFD(GGX(0.3), 12, 256, residual_samples=0).prefilter(env)

    def before():
        with _patched(shading, shade_fused=old_shade, detail_correction_fused=old_detail):
            return after(n, v, mask=m)

    funcs = {"before": before, "after": lambda: after(n, v, mask=m), "no residual": lambda: plain(n, v, mask=m)}
    ref = before()
    diff = float((after(n, v, mask=m) - ref).abs().max() / ref.abs().max())
    print(f"GGX 0.3, order 12, 256 lights, residual_samples='auto' ({after.residual_samples}); {args.size}x{args.size} "
          f"sphere ({npx} shaded pixels), city 1024x512, float32 G-buffer; before = {args.before}; load average "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"max |after - before| / max radiance: {diff:.2e}")
    saved = torch.get_num_threads()
    for threads in [1] + ([args.threads] if args.threads else []):
        torch.set_num_threads(threads)  # also numba's pool (torch_ifd._backends)
        clock = time.process_time if threads == 1 else time.perf_counter
        best = interleaved_min(funcs, args.repeat, clock)
        row = ", ".join(f"{k} {t:.3f} s ({npx / t / 1e6:.3f} M px/s, {args.size ** 2 / t / 1e6:.3f} M of the "
                        f"{args.size}² image/s)" for k, t in best.items())
        clock_name = "CPU" if threads == 1 else "wall"
        print(f"{threads} thread(s), {clock_name} time, min of {args.repeat} interleaved: {row}; "
              f"before/after {best['before'] / best['after']:.2f}x", flush=True)
    torch.set_num_threads(1)
    split = kernel_split({"before": (before, old_kernels), "after": (funcs["after"], new_kernels)}, args.repeat)
    for key, row in split.items():
        print(f"1 thread, CPU s per kernel, {key}: " + ", ".join(f"{k} {t:.3f}" for k, t in row.items())
              + f"; sum {sum(row.values()):.3f}")
    print("kernel before/after: " + ", ".join(f"{k} {split['before'][k] / split['after'][k]:.2f}x"
                                              for k in split["after"]))
    torch.set_num_threads(saved)
    print(f"load average after: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
