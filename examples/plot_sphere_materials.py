"""
Spherical IFD: glossiness, anisotropy and textured BRDFs (paper Figures 7-9)
============================================================================

Once an environment map is prefiltered (one table per SH band, O(N n) time), any BRDF costs the
same N^2 lookups per pixel, whatever its width, orientation or shape (N = 16 here):

* **Glossiness** (Figure 7): a diffuse and a glossy GGX sphere under each of the five shipped CC0
  maps; the diffuse lobe is wide, the glossy one (GGX 0.25) narrow, the cost is the same.
  Narrower lobes need more bands: GGX 0.1 at N = 12 visibly rings.
* **Anisotropy** (Figure 8): anisotropic GGX with ``alpha_u = 0.25`` along the tangent (the
  direction of increasing longitude) and ``alpha_v`` going from 0.25 (isotropic) to 0.9; the
  highlight stretches along the latitude lines.
* **Textured BRDFs** (Figure 9): a height-field-free demo of spatially varying filters on one
  sphere, where a stripe texture drives ``alpha_v`` of the anisotropic lobe per pixel (IFD weights
  interpolated from a table over the view and the parameter) and a checker texture modulates the
  albedo of a diffuse lobe added to it.

Run::

    python examples/plot_sphere_materials.py --out out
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

from torch_ifd.sphere import (  # noqa: E402
    GGX,
    AnisotropicGGX,
    Lambert,
    SphericalIFD,
    bundled_envmap_names,
    load_bundled_envmap,
    sphere_gbuffer,
)


def tonemap(img, exposure):
    x = (img[0].permute(1, 2, 0).clamp_min(0) * exposure).numpy()
    return (x / (1 + x)) ** (1 / 2.2)


def exposure_of(img, mask):
    return 1.0 / float(img[mask.expand_as(img)].mean())


def main():
    ap = argparse.ArgumentParser(description="spherical IFD material figures")
    ap.add_argument("--out", default="out")
    ap.add_argument("--size", type=int, default=160)
    ap.add_argument("--order", type=int, default=16)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    gb = sphere_gbuffer(args.size, dtype=torch.float32)
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    N = args.order

    # Figure 7: glossiness x maps
    names = bundled_envmap_names()
    diffuse = SphericalIFD(Lambert(0.8), N, lights=64)
    glossy = SphericalIFD(GGX(0.25, 0.9), N, lights=256)
    fig, axes = plt.subplots(2, len(names), figsize=(2.4 * len(names), 5.4))  # room for each title
    for c, name in enumerate(names):
        env = load_bundled_envmap(name, 256)
        for r, s in enumerate((diffuse, glossy)):
            img = s.prefilter(env)(n, v, mask=m)
            axes[r, c].imshow(tonemap(img, exposure_of(img, m)))
            axes[r, c].set_title(f"{name}: {'Lambert' if r == 0 else 'GGX 0.25'}", fontsize=8)
    for a in axes.flat:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "sphere_glossiness.png"), dpi=110)
    plt.close(fig)

    # Figure 8: anisotropy sweep
    env = load_bundled_envmap("courtyard", 256)
    alphas = (0.25, 0.4, 0.6, 0.9)
    fig, axes = plt.subplots(1, len(alphas), figsize=(2.6 * len(alphas), 2.8))
    for c, av in enumerate(alphas):
        img = SphericalIFD(AnisotropicGGX(0.25, av, 0.9), N, lights=256).prefilter(env)(n, v, t, mask=m)
        axes[c].imshow(tonemap(img, exposure_of(img, m)))
        axes[c].set_title(f"alpha_u 0.25, alpha_v {av}", fontsize=8)
        axes[c].set_xticks([])
        axes[c].set_yticks([])
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "sphere_anisotropy.png"), dpi=110)
    plt.close(fig)

    # Figure 9: textures modulating anisotropy and albedo
    H = args.size
    cols = torch.arange(H, dtype=torch.float32)
    stripes = 0.5 + 0.5 * torch.sin(cols / H * 6 * 3.14159)
    alpha_v = (0.25 + 0.6 * stripes).reshape(1, 1, 1, H).expand(1, 1, H, H).contiguous()
    ii, jj = torch.meshgrid(cols, cols, indexing="ij")
    checker = (((ii // (H / 8)).long() + (jj // (H / 8)).long()) % 2).float()
    albedo = torch.stack([0.2 + 0.6 * checker, 0.2 + 0.3 * checker, 0.6 - 0.4 * checker])[None]
    spec = SphericalIFD(AnisotropicGGX(0.25, 0.5, 0.9), N, lights=256, param_range=(0.25, 0.85), param_samples=8).prefilter(env)
    diff = SphericalIFD(Lambert(1.0), 8, lights=64).prefilter(env)
    a = spec(n, v, t, params={"alpha_v": alpha_v}, mask=m)
    b = diff(n, v, params={"albedo": albedo}, mask=m)
    e = exposure_of(a + b, m)
    fig, axes = plt.subplots(1, 3, figsize=(8, 2.9))
    for ax, img, title in zip(axes, (a, b, a + b), ("anisotropy from a stripe texture", "albedo from a checker texture", "sum of both lobes")):
        ax.imshow(tonemap(img, e))
        ax.set_title(title, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "sphere_textured.png"), dpi=110)
    plt.close(fig)
    print("wrote", [os.path.join(args.out, f) for f in ("sphere_glossiness.png", "sphere_anisotropy.png", "sphere_textured.png")])


if __name__ == "__main__":
    main()
