"""
Spherical IFD: convergence with the number of bands (paper Figure 6)
=====================================================================

A sphere lit by a shipped HDR environment map is shaded with a glossy GGX BRDF (alpha = 0.2) and a
diffuse Lambert BRDF by spherical IFD with N = 2, 4, 8, 12 and 16 bands (s = N^2 lookups per pixel),
next to the ground truth computed by brute-force quadrature over every texel of the map.

Two things show up. The diffuse lobe is smooth, so a handful of bands is enough (order 3 is the
classic 9-coefficient irradiance of Ramamoorthi and Hanrahan). The glossy lobe needs more bands;
the sun of the map is what rings most, which is why the bottom rows split the 64 brightest texels
off as exact point lights (``lights=64``) and let IFD shade the smooth remainder: the ringing goes
and the error drops by an order of magnitude at every N. The panels show the bands alone
(``residual_samples=0``): ``SphericalIFD``'s default also samples what the bands miss of a glossy
lobe (``residual_samples="auto"``, see the theory page), which would hide how the bands converge.

The relative RMSE against the ground truth is printed in each panel. Run::

    python examples/plot_sphere_convergence.py --out out
"""
import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
import os as _os
import sys as _sys

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    _sys.path.insert(0, _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))

from torch_ifd.sphere import GGX, Lambert, SphericalIFD, load_bundled_envmap, shade_reference, sphere_gbuffer  # noqa: E402


def tonemap(img, exposure):
    x = (img[0].permute(1, 2, 0).clamp_min(0) * exposure).numpy()
    return (x / (1 + x)) ** (1 / 2.2)


def main():
    ap = argparse.ArgumentParser(description="spherical IFD convergence figure")
    ap.add_argument("--out", default="out")
    ap.add_argument("--map", default="city")
    ap.add_argument("--size", type=int, default=96)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    env = load_bundled_envmap(args.map, 64, torch.float64)
    gb = sphere_gbuffer(args.size)
    m = gb["mask"]
    orders = (2, 4, 8, 12, 16)
    rows = [("glossy GGX 0.2", GGX(0.2, 0.9), 0), ("glossy, lights=64", GGX(0.2, 0.9), 64),
            ("diffuse Lambert", Lambert(0.8), 0), ("diffuse, lights=64", Lambert(0.8), 64)]
    fig, axes = plt.subplots(len(rows), len(orders) + 1, figsize=(2.2 * (len(orders) + 1), 2.3 * len(rows)))
    refs = {}
    for r, (label, brdf, lights) in enumerate(rows):
        key = repr(brdf)
        if key not in refs:
            refs[key] = shade_reference(env, gb["normal"], gb["view"], brdf, mask=m)
        ref = refs[key]
        exposure = 1.0 / float(ref[m.expand_as(ref)].mean())
        for c, order in enumerate(orders):
            out = SphericalIFD(brdf, order, lights, residual_samples=0).prefilter(env)(gb["normal"], gb["view"], mask=m)
            mm = m.expand_as(ref)
            err = float(((out - ref)[mm] ** 2).mean().sqrt() / (ref[mm] ** 2).mean().sqrt())
            axes[r, c].imshow(tonemap(out, exposure))
            axes[r, c].set_title(f"N={order} (s={order * order})\nRMSE {100 * err:.2f}%", fontsize=8)
        axes[r, -1].imshow(tonemap(ref, exposure))
        axes[r, -1].set_title("ground truth\n(quadrature)", fontsize=8)
        axes[r, 0].set_ylabel(label, fontsize=9)
    for a in axes.flat:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    path = os.path.join(args.out, "sphere_convergence.png")
    fig.savefig(path, dpi=110)
    print("wrote", path)


if __name__ == "__main__":
    main()
