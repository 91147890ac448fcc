"""Inverse rendering of lighting and GGX roughness on the CPU, on every shipped HDR map.

Run from the repository root::

    python benchmarks/bench_inverse.py            # the five shipped maps (a few minutes)
    python benchmarks/bench_inverse.py --maps city

The setting of ``examples/plot_inverse_rendering.py``: a GGX sphere (``alpha = 0.3``, ``f0 = 0.9``)
seen from four views (32x32 pixels each) under a map at 32x64 texels, rendered by brute-force
quadrature (``shade_reference``, the ground truth); :func:`~torch_ifd.sphere.fit_lighting` recovers
SH order 8 plus 32 point lights and ``alpha`` from ``alpha = 0.5``; a fifth view, held back, is
predicted. Per map it prints the fitted ``alpha``, the relative RMS error on the training views and
on the held-back view, the lowest value of the recovered SH map relative to its highest, and the
times: ground truth, the two shaders' transfer (the first map with an empty weight-table cache, as
on a first run), the fit (wall and process CPU time, one thread).

For reference, ``floor`` is the held-back error of the same representation built from the *true*
map (its 32 brightest texels as lights, the rest projected on SH order 8): what a perfect fit of
this representation, without the fit's freedom to move lights, would give.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import torch

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from torch_ifd.sphere import (  # noqa: E402
    GGX,
    FixedGeometryShader,
    bundled_envmap_names,
    eye_direction,
    fit_lighting,
    load_bundled_envmap,
    shade_reference,
    sh_synthesize,
    sphere_gbuffer,
)
from torch_ifd.sphere.shading import prefilter_environment  # noqa: E402

EYES = [(0, 10), (90, -10), (180, 10), (270, -10), (45, 35)]  # four training views, one held back


def views(size, eyes):
    gbs = [sphere_gbuffer(size, eye_direction(*e)) for e in eyes]
    return {k: torch.cat([g[k] for g in gbs]) for k in ("normal", "view", "mask")}


def relative_error(a, b):
    return float((a - b).norm() / b.norm())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="*", default=None, help="shipped map names (default: all)")
    ap.add_argument("--lights", type=int, default=32)
    ap.add_argument("--steps", type=int, default=40)
    args = ap.parse_args()
    maps = args.maps or bundled_envmap_names()
    alpha_true, f0, order = 0.3, 0.9, 8
    train, held = views(32, EYES[:4]), views(32, EYES[4:])
    options = dict(order=order, param_range=(0.2, 0.6), param_nodes=4)
    print(f"load average {os.getloadavg()[0]:.1f}; {args.lights} lights, {args.steps} L-BFGS-B steps, order {order}")
    print(f"{'map':10s} {'alpha':>7s} {'train':>7s} {'held':>7s} {'floor':>7s} {'min/max':>8s} "
          f"{'truth s':>8s} {'transfer s':>10s} {'fit s':>6s} {'fit CPU s':>9s} {'evals':>5s}")
    with tempfile.TemporaryDirectory() as cache:
        saved = os.environ.get("TORCH_IFD_CACHE")
        os.environ["TORCH_IFD_CACHE"] = cache  # the first map builds the weight table, as a first run does
        try:
            for name in maps:
                env = load_bundled_envmap(name, 32, torch.float64)
                t0 = time.perf_counter()
                images = shade_reference(env, train["normal"], train["view"], GGX(alpha_true, f0), mask=train["mask"])
                truth = shade_reference(env, held["normal"], held["view"], GGX(alpha_true, f0), mask=held["mask"])
                t1 = time.perf_counter()
                shader = FixedGeometryShader(GGX(0.5, f0), train["normal"], train["view"], mask=train["mask"], **options)
                held_shader = FixedGeometryShader(GGX(0.5, f0), held["normal"], held["view"], mask=held["mask"], **options)
                t2 = time.perf_counter()
                threads = torch.get_num_threads()
                torch.set_num_threads(1)
                c0 = time.process_time()
                fit = fit_lighting(shader, images, lights=args.lights, param_init=0.5, steps=args.steps)
                cpu = time.process_time() - c0
                torch.set_num_threads(threads)
                t3 = time.perf_counter()
                exact = prefilter_environment(env, order, args.lights, 1, lookup="sh")
                floor = relative_error(held_shader(exact.sh, exact.light_dirs, exact.light_power, alpha_true), truth)
                sh_map = sh_synthesize(fit.sh, 64)
                print(f"{name:10s} {fit.param:7.4f} {100 * relative_error(fit.render(shader), images):6.2f}% "
                      f"{100 * relative_error(fit.render(held_shader), truth):6.2f}% {100 * floor:6.2f}% "
                      f"{float(sh_map.min() / sh_map.max()):8.4f} {t1 - t0:8.1f} {t2 - t1:10.1f} {t3 - t2:6.1f} "
                      f"{cpu:9.1f} {len(fit.losses):5d}", flush=True)
        finally:
            if saved is None:
                os.environ.pop("TORCH_IFD_CACHE", None)
            else:
                os.environ["TORCH_IFD_CACHE"] = saved
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
