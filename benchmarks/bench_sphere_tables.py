"""Start-up cost of spatially varying materials: the parameter (roughness) weight table of SphericalIFD.

Run from the repository root::

    python benchmarks/bench_sphere_tables.py            # several minutes: the uniform-rule builds dominate
    python benchmarks/bench_sphere_tables.py --quick    # one repeat, smaller accuracy check

Sections (printed side by side in one run):

* ``build``: the GGX alpha table (16 alphas in [0.1, 1], order 12, 64 view elevations), built with the
  ``"uniform"`` slice quadrature (the rule used before: one Gauss–Legendre x uniform grid per alpha,
  ``36 / alpha`` nodes in θ) and with the ``"lobe"`` rule (one batch, per-view grids graded toward
  the mirror direction), min of interleaved repeats, without the disk cache; then the same table read
  back from the disk cache (warm start); and the process CPU time of both builds with one thread,
  which other processes on the machine barely change.
* ``accuracy``: both tables against a reference table (``"lobe"`` rule with 4x the nodes, and
  ``"uniform"`` rule with 2x the nodes, on a few alphas), and the shaded result of both against
  brute-force quadrature (``shade_reference``) with a roughness map.
* ``first frame``: 512x512 sphere G-buffer with a roughness map and an albedo map, ``city`` map at
  128x256, order 12, 256 lights, from the constructor to the first image: cold (empty disk cache) and
  warm (tables cached by an earlier run); and the shading of that frame alone through the kernels of
  the version before the curvature-corrected lookups (``_sphere_before.py``) and through these.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

import os as _os
import sys as _sys

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    _sys.path.insert(0, _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))

from torch_ifd.sphere import GGX, SphericalIFD, load_bundled_envmap, shade_reference, sphere_gbuffer

_sys.path.insert(0, _os.path.dirname(_os.path.abspath(__file__)))
from _sphere_before import BEFORE, kernels_of, using  # noqa: E402
from torch_ifd.sphere.tables import build_weight_table, cached_weight_table, lobe_quadrature_size, quadrature_size


def alpha_values(samples=16, lo=0.1, hi=1.0):
    u = torch.linspace(0, 1, samples, dtype=torch.float64)
    return (lo * (hi / lo) ** u).tolist()


def rel_rmse(a, ref, mask):
    m = mask.expand_as(ref)
    return float(((a[m] - ref[m]) ** 2).mean().sqrt() / (ref[m] ** 2).mean().sqrt())


def section_build(order, repeats):
    vals = alpha_values()
    brdf = GGX(0.3)
    print(f"\n== build: GGX alpha table, 16 alphas in [0.1, 1], order {order}, 64 view elevations, "
          f"float64, torch threads={torch.get_num_threads()}, min of {repeats} interleaved repeats ==")
    times = {"uniform": [], "lobe": []}
    tables = {}
    for _ in range(repeats):
        for rule in ("uniform", "lobe"):
            t = time.perf_counter()
            tables[rule] = build_weight_table(brdf, order, 64, 16, vals, rule=rule)
            times[rule].append(time.perf_counter() - t)
    old, new = min(times["uniform"]), min(times["lobe"])
    with tempfile.TemporaryDirectory() as folder:
        saved = os.environ.get("TORCH_IFD_CACHE")
        os.environ["TORCH_IFD_CACHE"] = folder
        try:
            cached_weight_table(brdf, order, 64, 16, vals)  # fills the cache
            warm = []
            for _ in range(max(repeats, 3)):
                t = time.perf_counter()
                cached_weight_table(brdf, order, 64, 16, vals)
                warm.append(time.perf_counter() - t)
        finally:
            if saved is None:
                del os.environ["TORCH_IFD_CACHE"]
            else:
                os.environ["TORCH_IFD_CACHE"] = saved
    nt, nph = lobe_quadrature_size(order)
    print(f"{'rule':>22} {'build s':>8} {'vs uniform':>10}")
    print(f"{'uniform (before)':>22} {old:8.2f} {1.0:10.2f}")
    print(f"{'lobe, cold':>22} {new:8.2f} {old / new:10.1f}x   ({nt}x{nph} nodes per view)")
    print(f"{'lobe, warm (cached)':>22} {min(warm):8.3f} {old / min(warm):10.0f}x")
    return tables


def section_build_cpu(order):
    """Process CPU time with one intra-op thread: what one quiet core spends (robust to other load)."""
    vals = alpha_values()
    brdf = GGX(0.3)
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cpu = {}
        for rule in ("uniform", "lobe"):
            t = time.process_time()
            build_weight_table(brdf, order, 64, 16, vals, rule=rule)
            cpu[rule] = time.process_time() - t
    finally:
        torch.set_num_threads(saved)
    print(f"one thread, process CPU time: uniform {cpu['uniform']:.2f} s, lobe {cpu['lobe']:.2f} s "
          f"({cpu['uniform'] / cpu['lobe']:.1f}x)")


def section_accuracy(order, tables, quick):
    vals = alpha_values()
    brdf = GGX(0.3)
    pick = [0, 7, 15] if not quick else [0, 15]
    print(f"\n== accuracy: weight tables vs references (max |difference| / max |reference|, per alpha) ==")
    nt, _ = lobe_quadrature_size(order)
    ref_lobe = build_weight_table(brdf, order, 64, 16, [vals[i] for i in pick], n_theta=4 * nt, rule="lobe")
    print(f"{'alpha':>6} {'uniform vs lobe-4x':>19} {'lobe vs lobe-4x':>16} {'uniform vs uniform-2x':>22} {'lobe vs uniform-2x':>19}")
    for j, i in enumerate(pick):
        ref_u = build_weight_table(brdf, order, 64, 16, [vals[i]], n_theta=2 * quadrature_size(brdf, order, vals[i]))
        rl, ru = ref_lobe.table[:, j], ref_u.table[:, 0]
        err = lambda t, r: float((t.table[:, i] - r).abs().max() / r.abs().max())  # noqa: E731
        print(f"{vals[i]:6.3f} {err(tables['uniform'], rl):19.1e} {err(tables['lobe'], rl):16.1e} "
              f"{err(tables['uniform'], ru):22.1e} {err(tables['lobe'], ru):19.1e}")
    size = 24 if not quick else 16
    gb = sphere_gbuffer(size)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    alpha = 0.1 + 0.9 * (torch.arange(size, dtype=torch.float64) / (size - 1)).reshape(1, 1, 1, size).expand(1, 1, size, size)
    print(f"shading ({size}x{size} sphere, roughness 0.1..1 across the image, order {order}, 256 lights), "
          f"relative RMSE vs shade_reference:")
    for name in ("studio", "city"):
        env = load_bundled_envmap(name, 64, torch.float64)
        ref = shade_reference(env, n, v, brdf, params={"alpha": alpha}, mask=m)
        s = SphericalIFD(brdf, order, 256).prefilter(env)
        errs = []
        for rule in ("uniform", "lobe"):
            s._param_wt = tables[rule]
            errs.append(rel_rmse(s(n, v, params={"alpha": alpha}, mask=m), ref, m))
        print(f"  {name:>8} 64x128: uniform table {errs[0]:.4%}   lobe table {errs[1]:.4%}")


def section_first_frame(order, size=512):
    print(f"\n== first frame: {size}x{size} sphere, roughness + albedo maps, city 128x256, order {order}, 256 lights ==")
    env = load_bundled_envmap("city", 128, torch.float32)
    gb = sphere_gbuffer(size, dtype=torch.float32)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    x = torch.linspace(0, 1, size).reshape(1, 1, 1, size)
    alpha = (0.1 + 0.8 * x).expand(1, 1, size, size).contiguous()
    albedo = torch.cat([0.2 + 0.8 * x, 0.5 + 0 * x, 1.0 - 0.8 * x], 1).expand(1, 3, size, size)

    def frame():
        t = time.perf_counter()
        s = SphericalIFD(GGX(0.3), order, 256).prefilter(env)
        out = s(n, v, params={"alpha": alpha, "albedo": albedo}, mask=m)
        return time.perf_counter() - t, out

    s = SphericalIFD(GGX(0.3), order, 256).prefilter(env)
    s.tables(True)
    t = time.perf_counter()
    s(n, v, mask=m)
    print(f"(shading alone with one constant alpha, tables built: {time.perf_counter() - t:.2f} s)")
    before = kernels_of(BEFORE)
    if before is not None:  # the alpha-map frame, shading alone: the kernels of BEFORE vs these, interleaved
        lin = SphericalIFD(GGX(0.3), order, 256, interpolation="linear").prefilter(env)
        lin._param_wt = s.tables(True).params
        best = {"before": float("inf"), "now": float("inf")}
        for _ in range(3):
            for key in best:
                t = time.perf_counter()
                if key == "before":
                    with using(before):
                        lin(n, v, params={"alpha": alpha, "albedo": albedo}, mask=m)
                else:
                    s(n, v, params={"alpha": alpha, "albedo": albedo}, mask=m)
                best[key] = min(best[key], time.perf_counter() - t)
        print(f"shading the alpha-map frame, min of 3 interleaved: kernels of {BEFORE} (linear lookups) "
              f"{best['before']:.2f} s, now (default lookups) {best['now']:.2f} s ({best['before'] / best['now']:.2f}x faster)")

    frame()  # numba compilation (cached by numba on disk after the first run of the package)
    saved = os.environ.get("TORCH_IFD_CACHE")
    with tempfile.TemporaryDirectory() as folder:
        os.environ["TORCH_IFD_CACHE"] = folder
        try:
            cold, _ = frame()
            warm, _ = frame()
            s = SphericalIFD(GGX(0.3), order, 256).prefilter(env)
            s.tables(True)
            t = time.perf_counter()
            s(n, v, params={"alpha": alpha, "albedo": albedo}, mask=m)
            shade = time.perf_counter() - t
        finally:
            if saved is None:
                del os.environ["TORCH_IFD_CACHE"]
            else:
                os.environ["TORCH_IFD_CACHE"] = saved
    print(f"cold (empty disk cache): {cold:.2f} s    warm (tables on disk): {warm:.2f} s    of which shading: {shade:.2f} s")
    saved_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # also numba's pool (torch_ifd._backends)
    try:
        with tempfile.TemporaryDirectory() as folder:
            os.environ["TORCH_IFD_CACHE"] = folder
            cpu = []
            for _ in range(2):  # cold, then warm
                t = time.process_time()
                frame()
                cpu.append(time.process_time() - t)
    finally:
        torch.set_num_threads(saved_threads)
        if saved is None:
            del os.environ["TORCH_IFD_CACHE"]
        else:
            os.environ["TORCH_IFD_CACHE"] = saved
    print(f"one thread, process CPU time: cold {cpu[0]:.2f} s, warm {cpu[1]:.2f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one repeat, smaller accuracy check")
    ap.add_argument("--order", type=int, default=12)
    args = ap.parse_args()
    print(f"load average: {os.getloadavg()}")
    tables = section_build(args.order, 1 if args.quick else 3)
    section_build_cpu(args.order)
    section_accuracy(args.order, tables, args.quick)
    section_first_frame(args.order)
    print(f"load average: {os.getloadavg()}")


if __name__ == "__main__":
    main()
