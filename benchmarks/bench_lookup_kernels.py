"""The point lookup kernel (``_gather_kernel``) before and after a change, and with other fastmath flags.

The point kernel does the per-pixel lookups of stacks of three or more channels (RGB images through
``filter_prefiltered`` / ``ifd_filter2d`` with per-pixel maps) and of quadratic lookups, and
``sample_prefiltered``'s. Each variant is swapped in for the module's kernel while it runs, in this
process: the ratios compare kernels under the same load. Variants:

* ``before``: the kernel at git revision ``BEFORE`` (read with ``git show``; it summed the channels in
  ``out[b, n, c]`` term by term), compiled with its own flags (``fastmath=True``),
* ``library``: the kernel ``torch_ifd`` uses (channels summed in local scalars, groups of three),
* the library kernel's Python source compiled again with other flags: ``no reassoc`` (all LLVM
  fast-math flags but reassociation, the flags of the spherical shading kernels) and ``no fastmath``
  (IEEE arithmetic, as the block kernel ``_gather_image_kernel`` is compiled).

Cases: an RGB image with a 64-term decomposition of ``anisotropic_gaussian(8, 2)``, per-pixel angle
and scale maps, linear and quadratic lookups, float32 and float64, then ``sample_prefiltered`` on
random points; with 2 and with 1 threads (torch and numba). Wall time, min of repeats whose order
rotates; ratios are variant / before. ``2T/1T``: the library's 2-thread time over its 1-thread time.

Run:  python benchmarks/bench_lookup_kernels.py [--size 512] [--terms 64] [--repeat 5] [--threads 2,1]
"""
from __future__ import annotations

import argparse
import os
import time

import importlib.util
import subprocess
import tempfile

import numba
import torch

import torch_ifd as ifd
from torch_ifd.planar import _lookup_numba
from torch_ifd.planar.filter import filter_prefiltered, prefilter_stack, sample_prefiltered

from bench_filter2d import make_image, make_maps  # noqa: E402  (benchmarks/ is on sys.path)

BEFORE = "60756f0"
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGS = {
    "no reassoc": {"nnan", "ninf", "nsz", "arcp", "contract", "afn"},
    "no fastmath": False,
}


def kernel_before(revision: str = BEFORE):
    """``_gather_kernel`` of ``torch_ifd/planar/_lookup_numba.py`` at ``revision``, or None outside a
    git checkout that has it."""
    try:
        src = subprocess.run(["git", "show", f"{revision}:torch_ifd/planar/_lookup_numba.py"], cwd=_ROOT,
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = os.path.join(tempfile.mkdtemp(prefix="torch_ifd_before_"), "lookup_numba_before.py")
    with open(path, "w") as f:
        f.write(src.replace("from .._backends", "from torch_ifd._backends").replace("cache=True", "cache=False"))
    spec = importlib.util.spec_from_file_location("lookup_numba_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module._gather_kernel


def variants():
    """The kernel before, the library's, and the library's source compiled with each of FLAGS."""
    library = _lookup_numba._gather_kernel
    before = kernel_before()
    compiled = {name: numba.njit(parallel=True, fastmath=flags)(library.py_func) for name, flags in FLAGS.items()}
    return {**({"before": before} if before is not None else {}), "library": library, **compiled}


def rotated(fns, repeat):
    """Min wall time of each of ``fns`` over ``repeat`` rounds (after one warm-up each); each round
    starts one later in the list, so that no variant always runs first (after the reference's
    allocations) or last."""
    for fn in fns:
        fn()
    best = [float("inf")] * len(fns)
    for r in range(repeat):
        for k in range(len(fns)):
            i = (r + k) % len(fns)
            t = time.perf_counter()
            fns[i]()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def run_with(kernel, fn):
    """``fn()`` with ``kernel`` as the point kernel."""
    saved = _lookup_numba._gather_kernel
    _lookup_numba._gather_kernel = kernel
    try:
        return fn()
    finally:
        _lookup_numba._gather_kernel = saved


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--terms", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", default="2,1", help="comma-separated thread counts")
    args = ap.parse_args()

    kmin, kmax = 0.75, 1.25
    n = args.size
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(8.0, 2.0), terms=args.terms)
    img32 = make_image(n)
    angle32, scale32, _ = make_maps(n, kmin, kmax)
    g = torch.Generator().manual_seed(0)
    npts = n * n // 4
    points32 = torch.rand(1, npts, 2, generator=g) * (n - 1)
    pt_angle32 = torch.rand(1, npts, generator=g) * 6.28
    pt_scale32 = kmin + (kmax - kmin) * torch.rand(1, npts, generator=g)
    kernels = variants()
    names = list(kernels)

    cases = []
    for dt in (torch.float32, torch.float64):
        pre = prefilter_stack(img32.to(dt), dec, (kmin, kmax))
        pre.channels_last_numpy()
        pre.channels_last_numpy(quadratic=True)
        angle, scale = angle32.to(dt), scale32.to(dt)
        tag = str(dt).replace("torch.", "")
        for interp in ("linear", "quadratic"):
            cases.append((f"filter {tag} {interp}",
                          lambda pre=pre, a=angle, s=scale, i=interp: filter_prefiltered(pre, dec, a, s, interpolation=i)))
        pts, pa, ps = (t.to(dt) for t in (points32, pt_angle32, pt_scale32))
        cases.append((f"sample {tag} linear", lambda pre=pre, pts=pts, pa=pa, ps=ps: sample_prefiltered(pre, dec, pts, pa, ps)))

    print(f"RGB {n} x {n}, {dec.num_terms} terms, sample: {npts} points; wall time, min of {args.repeat} "
          f"rotated repeats; library flags: fastmath={_lookup_numba._gather_kernel.targetoptions.get('fastmath')}")
    library_times = {}
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        numba.set_num_threads(threads)
        print(f"\n== {threads} thread(s), load average {os.getloadavg()[0]:.2f} ==")
        print(f"{'case':24s}" + "".join(f"{name:>17s}" for name in names) + "  max |variant - library|")
        for label, fn in cases:
            ref = run_with(kernels["library"], fn)
            diff = max(float((run_with(kernels[name], fn) - ref).abs().max()) for name in names if name != "library")
            times = rotated([lambda k=kernels[name]: run_with(k, fn) for name in names], repeat=args.repeat)
            library_times.setdefault(label, {})[threads] = times[names.index("library")]
            cells = [f"{t:.3f} s {t / times[0]:.2f}x" for t in times]
            print(f"{label:24s}" + "".join(f"{c:>17s}" for c in cells) + f"  {diff:.1e}")
    if 1 in next(iter(library_times.values())) and 2 in next(iter(library_times.values())):
        print("\nRATIO library 2 threads / 1 thread: " + ", ".join(
            f"{label} {t[2] / t[1]:.2f}" for label, t in library_times.items()))


if __name__ == "__main__":
    main()
