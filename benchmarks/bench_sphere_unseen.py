"""Glossy shading on environment maps the library was not tuned on: error vs brute-force quadrature.

The five shipped maps chose the defaults (``residual_samples="auto"``, the light clusters); this
script measures them on maps from elsewhere, given as ``.exr``/``.hdr`` files, e.g. the CC0 HDRIs
of the npm package ``@pmndrs/assets`` (``hdri/*.exr.js``: base64 EXR, 512x256; decode with
``sed -e "s/^export default 'data:application\\/exr;base64,//" -e "s/'.*$//" F | base64 -d``).

Per map, downsampled to 128x256 like ``bench_sphere.py``'s tables: GGX 0.3 and anisotropic GGX
(0.2, 0.5) at order 12 with 256 lights, with no residual samples and with the default, relative
RMSE vs :func:`~torch_ifd.sphere.shade_reference` on a 24x24 sphere G-buffer, over all pixels, the
rims (n.v < 0.2) and the rest. A bundled map's name (``city``, ...) works as well as a path.

``--exactness``: instead, band-limited exactness with ``lights=0`` (plain IFD, no residual samples):
GGX 0.3 at orders 6, 10 and 12, the default table lookups against ``lookup="sh"`` (the exact
band-limited result of the same order), max error over 400 random pixels relative to the largest
value (as ``bench_sphere.py``'s section ``lookups``).

``--float32``: the shaded G-buffer in float32 (the fused kernels then compute in float32); the
reference stays float64. ``--brdf 'GGX 0.3'``: only that BRDF.

Run:  python benchmarks/bench_sphere_unseen.py MAP.exr [MAP.exr ...] [--exactness] [--float32] [--brdf NAME]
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


def _load(path, height):
    env = read_envmap(path, dtype=torch.float64)
    return downsample_envmap(env, max(1, env.shape[1] // height))


def exactness(maps, height, orders=(6, 10, 12)) -> None:
    g = torch.Generator().manual_seed(1)
    n = torch.nn.functional.normalize(torch.randn(400, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(400, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(torch.where((v * n).sum(-1, keepdim=True) < 0, -v, v) + 0.05 * n, dim=-1)
    ni, vi = (x.T.reshape(1, 3, -1, 1).contiguous() for x in (n, v))
    print(f"lights=0, GGX 0.3, maps at {height}x{2 * height}: default lookups vs lookup='sh', max rel error, "
          f"orders {', '.join(map(str, orders))}")
    for path in maps:
        env = _load(path, height)
        row = []
        for order in orders:
            s = SphericalIFD(GGX(0.3), order, lights=0)
            table = s.prefilter(env)(ni, vi)
            s.lookup = "sh"
            exact = s.prefilter(env)(ni, vi)
            row.append(float((table - exact).abs().max() / exact.abs().max()))
        name = os.path.splitext(os.path.basename(path))[0]
        print(f"{name:>10}: " + " ".join(f"{e:.2e}" for e in row), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("maps", nargs="+")
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--order", type=int, default=12)
    ap.add_argument("--exactness", action="store_true", help="band-limited exactness with lights=0 instead")
    ap.add_argument("--float32", action="store_true",
                    help="shade a float32 G-buffer (the float32 kernels; the reference stays float64)")
    ap.add_argument("--brdf", choices=list(BRDFS), action="append", help="only these BRDFs (default: both)")
    args = ap.parse_args()
    if args.exactness:
        exactness(args.maps, args.height)
        return
    gb = sphere_gbuffer(24)
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    nv = (n * v).sum(1, keepdim=True)
    rim, rest = m & (nv < 0.2), m & (nv >= 0.2)
    low = {k: x.float() if x.is_floating_point() else x for k, x in gb.items()} if args.float32 else gb
    print(f"order {args.order}, lights 256, maps at {args.height}x{2 * args.height}, 24x24 "
          f"{'float32 ' if args.float32 else ''}sphere "
          f"({int(rim.sum())} of {int(m.sum())} pixels are rims); rel RMSE all / rims / rest")
    for path in args.maps:
        env = _load(path, args.height)
        name = os.path.splitext(os.path.basename(path))[0]
        for label, brdf in BRDFS.items():
            if args.brdf and label not in args.brdf:
                continue
            ref = shade_reference(env, n, v, brdf, t, mask=m)
            for samples in (0, "auto"):
                s = SphericalIFD(brdf, args.order, 256, residual_samples=samples)
                out = s.prefilter(env)(low["normal"], low["view"], low["tangent"], mask=low["mask"]).double()
                e = [rel_rmse(out, ref, k) * 100 for k in (m, rim, rest)]
                shown = f"{samples}={s.residual_samples}" if samples == "auto" else str(samples)
                print(f"{name:>10} {label:>20} samples {shown:>8}: {e[0]:5.2f}% {e[1]:5.2f}% {e[2]:5.2f}%", flush=True)


if __name__ == "__main__":
    main()
