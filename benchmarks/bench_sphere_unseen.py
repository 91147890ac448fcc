"""Glossy shading on environment maps the library was not tuned on: error vs brute-force quadrature.

The five shipped maps chose the defaults (``residual_samples="auto"``, the light clusters); this
script measures them on maps from elsewhere, given as ``.exr``/``.hdr`` files, e.g. the CC0 HDRIs
of the npm package ``@pmndrs/assets`` (``hdri/*.exr.js``: base64 EXR, 512x256; decode with
``sed -e "s/^export default 'data:application\\/exr;base64,//" -e "s/'.*$//" F | base64 -d``).

Per map, downsampled to 128x256 like ``bench_sphere.py``'s tables: GGX 0.3 and anisotropic GGX
(0.2, 0.5) at order 12 with 256 lights, with no residual samples and with the default, relative
RMSE vs :func:`~torch_ifd.sphere.shade_reference` on a 24x24 sphere G-buffer, over all pixels, the
rims (n.v < 0.2) and the rest.

Run:  python benchmarks/bench_sphere_unseen.py MAP.exr [MAP.exr ...]
"""
from __future__ import annotations

import argparse
import os

import torch

from torch_ifd.sphere import (GGX, AnisotropicGGX, SphericalIFD, downsample_envmap, read_envmap, shade_reference,
                              sphere_gbuffer)

BRDFS = {"GGX 0.3": GGX(0.3), "aniso GGX (0.2,0.5)": AnisotropicGGX(0.2, 0.5)}


def rel_rmse(a, ref, mask):
    m = mask.expand_as(ref)
    return float(((a[m] - ref[m]) ** 2).mean().sqrt() / (ref[m] ** 2).mean().sqrt())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("maps", nargs="+")
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--order", type=int, default=12)
    args = ap.parse_args()
    gb = sphere_gbuffer(24)
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    nv = (n * v).sum(1, keepdim=True)
    rim, rest = m & (nv < 0.2), m & (nv >= 0.2)
    print(f"order {args.order}, lights 256, maps at {args.height}x{2 * args.height}, 24x24 sphere "
          f"({int(rim.sum())} of {int(m.sum())} pixels are rims); rel RMSE all / rims / rest")
    for path in args.maps:
        env = read_envmap(path, dtype=torch.float64)
        env = downsample_envmap(env, env.shape[1] // args.height)
        name = os.path.splitext(os.path.basename(path))[0]
        for label, brdf in BRDFS.items():
            ref = shade_reference(env, n, v, brdf, t, mask=m)
            for samples in (0, "auto"):
                s = SphericalIFD(brdf, args.order, 256, residual_samples=samples)
                e = [rel_rmse(s.prefilter(env)(n, v, t, mask=m), ref, k) * 100 for k in (m, rim, rest)]
                shown = f"{samples}={s.residual_samples}" if samples == "auto" else str(samples)
                print(f"{name:>10} {label:>20} samples {shown:>8}: {e[0]:5.2f}% {e[1]:5.2f}% {e[2]:5.2f}%", flush=True)


if __name__ == "__main__":
    main()
