"""The material of ``torch-ifd shade MAP``: contact sheet, highlight contrast, accuracy and speed.

Run from the repository root::

    python benchmarks/bench_shade_default.py --out out      # all of it (about 15 minutes on 2 cores)
    python benchmarks/bench_shade_default.py --out out --skip-accuracy --skip-speed

Each candidate is a plastic, ``GGX(alpha, f0) + Lambert(albedo)``, shaded as the command shades it:
a sphere seen from ``-y``, ``SphericalIFD(order=12, lights=256, residual_samples="auto")`` on the
full bundled map, tone mapped with the command's auto exposure (median luminance to 0.18, gamma
2.2). It writes ``shade_materials.png`` (one row per bundled map, one column per candidate) and
prints, per map and candidate:

* the highlight contrast, the brightest pixel over the median luminance of the sphere (64 px): a
  matte material stays near 2, one whose highlight mirrors the sun, a window or a lamp goes well
  above 5;
* (unless ``--skip-accuracy``) the relative RMS error against brute-force quadrature
  (``shade_reference``; a 32 px sphere, the map at 256 x 512 texels);
* (unless ``--skip-speed``) the time of constructor + prefilter + shading of a 512 x 512 sphere on
  one thread (process CPU time, which is robust to other load), candidates interleaved, the
  minimum of three.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
import torch
from PIL import Image

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from torch_ifd import sphere  # noqa: E402

#: (alpha, f0, albedo); the first is the command's default before issue 19, the second after
CANDIDATES = [(0.3, 0.04, 0.5), (0.1, 0.04, 0.1), (0.1, 0.04, 0.5), (0.15, 0.04, 0.25), (0.1, 0.04, 0.05)]


def material(alpha, f0, albedo):
    return sphere.GGX(alpha, f0) + sphere.Lambert(albedo)


def shade(env, brdf, size):
    g = sphere.sphere_gbuffer(size, eye=(0.0, -1.0, 0.0), dtype=torch.float32)
    with torch.no_grad():
        shader = sphere.SphericalIFD(brdf, order=12, lights=256, residual_samples="auto").prefilter(env)
        radiance = shader(g["normal"], g["view"], tangent=g["tangent"], mask=g["mask"])
    return radiance * g["mask"], g["mask"]


def luminance(radiance):
    return 0.2126 * radiance[:, 0] + 0.7152 * radiance[:, 1] + 0.0722 * radiance[:, 2]


def tone_mapped(radiance, inside, background=0.35):
    """The command's auto exposure and gamma, as 8-bit RGB ``(H, W, 3)`` on a grey background."""
    median = float(luminance(radiance)[inside[:, 0]].median())
    ldr = ((radiance * 0.18 / median) ** (1 / 2.2)).clamp(0, 1)
    ldr = torch.where(inside, ldr, torch.full_like(ldr, background))
    return (ldr[0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def relative_error(env_name, brdf):
    env = sphere.load_bundled_envmap(env_name, 256, torch.float64)
    g = sphere.sphere_gbuffer(32, eye=(0.0, -1.0, 0.0), dtype=torch.float64)
    inside = g["mask"].expand(1, 3, 32, 32)
    with torch.no_grad():
        ref = sphere.shade_reference(env, g["normal"], g["view"], brdf, mask=g["mask"])
        shader = sphere.SphericalIFD(brdf, order=12, lights=256).prefilter(env.float())
        out = shader(g["normal"].float(), g["view"].float(), tangent=g["tangent"].float(), mask=g["mask"]).double()
    return float((out - ref)[inside].norm() / ref[inside].norm())


def speed(candidates, repeats=3):
    env = sphere.load_bundled_envmap("courtyard")
    shade(env, material(*candidates[0]), 512)  # compile the kernels and fill the table cache first
    best = {c: math.inf for c in candidates}
    for _ in range(repeats):
        for c in candidates:
            t = time.process_time()
            shade(env, material(*c), 512)
            best[c] = min(best[c], time.process_time() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out")
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.set_num_threads(1)
    rows = []
    for name in sphere.bundled_envmap_names():
        env = sphere.load_bundled_envmap(name)
        rows.append(np.concatenate([tone_mapped(*shade(env, material(*c), 256)) for c in CANDIDATES], 1))
        for c in CANDIDATES:
            radiance, inside = shade(env, material(*c), 64)
            lum = luminance(radiance)[inside[:, 0]]
            line = (f"{name:10s} alpha {c[0]:<4} f0 {c[1]:<4} albedo {c[2]:<4}: "
                    f"highlight / median {float(lum.max() / lum.median()):6.2f}")
            if not args.skip_accuracy:
                line += f", error vs quadrature {100 * relative_error(name, material(*c)):.2f}%"
            print(line, flush=True)
    path = os.path.join(args.out, "shade_materials.png")
    Image.fromarray(np.concatenate(rows, 0)).save(path)
    print("wrote", path, "(rows: " + ", ".join(sphere.bundled_envmap_names()) + "; columns: the candidates in order)")
    if not args.skip_speed:
        for c, seconds in speed(CANDIDATES[:2]).items():
            print(f"512x512, one thread: alpha {c[0]}, albedo {c[2]}: {seconds:.2f} s CPU")


if __name__ == "__main__":
    main()
