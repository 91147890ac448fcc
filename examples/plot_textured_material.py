"""
Spherical IFD: a textured material (albedo and roughness maps)
===============================================================

A brick material on a sphere, lit by a shipped HDR map: the diffuse albedo and the GGX roughness
both vary per pixel, derived from the brick texture that scikit-image ships (``skimage.data.brick``,
wrapped around the sphere by longitude and latitude).

* The diffuse lobe is ``Lambert`` shaded once and multiplied by the per-pixel RGB ``albedo``.
* The specular lobe is ``GGX`` with a per-pixel ``alpha`` map: rough mortar (α up to 0.7), smoother
  brick faces (α down to 0.12). ``SphericalIFD`` interpolates its IFD weights from a table over the
  view and α (16 values in [0.1, 1]), built on the first call with an α map and cached on disk, so
  the next run, or another module with the same BRDF and order, starts at once.

The figure shows the two maps as they land on the sphere, the material with one constant roughness
(the map's mean) and with the roughness map: the map makes the mortar lines matte and the brick
faces glossy, which a constant α cannot do. The script prints the time from the constructor to the
first frame.

Run::

    python examples/plot_textured_material.py --out out
"""
import argparse
import math
import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import os as _os
import sys as _sys

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    _sys.path.insert(0, _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))

from skimage import data  # noqa: E402

from torch_ifd.sphere import GGX, Lambert, SphericalIFD, load_bundled_envmap, sphere_gbuffer  # noqa: E402


def tonemap(img, exposure):
    x = (img[0].permute(1, 2, 0).clamp_min(0) * exposure).numpy()
    return (x / (1 + x)) ** (1 / 2.2)


def sphere_texture(texture, normal, repeat=(4, 2)):
    """Sample a (1, C, h, w) texture at the sphere's longitude (columns) and latitude (rows), tiled."""
    x, y, z = normal[0]
    u = torch.remainder(torch.atan2(y, x) / (2 * math.pi) * repeat[0], 1.0)
    v = torch.remainder(torch.acos(z.clamp(-1, 1)) / math.pi * repeat[1], 1.0)
    grid = torch.stack([u * 2 - 1, v * 2 - 1], -1)[None]
    return F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)


def main():
    ap = argparse.ArgumentParser(description="textured material on a sphere (albedo + roughness maps)")
    ap.add_argument("--out", default="out")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--order", type=int, default=12)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    gb = sphere_gbuffer(args.size, eye=(0.4, -1.0, 0.35), dtype=torch.float32)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    brick = torch.from_numpy(data.brick().T.copy()).float()[None, None] / 255.0  # (1, 1, 512, 512), courses along longitude
    b = sphere_texture(brick, n)
    lo, hi = torch.quantile(b[m], 0.05), torch.quantile(b[m], 0.97)
    b = ((b - lo) / (hi - lo)).clamp(0, 1)  # 0 = brick face, 1 = the bright mortar lines
    alpha = 0.12 + 0.58 * b ** 2  # (1, 1, H, W) GGX roughness: glossy faces, matte mortar
    brick_red = torch.tensor([0.30, 0.09, 0.05]).reshape(1, 3, 1, 1)
    mortar = torch.tensor([0.55, 0.53, 0.50]).reshape(1, 3, 1, 1)
    albedo = brick_red + (mortar - brick_red) * b  # (1, 3, H, W) diffuse albedo

    env = load_bundled_envmap("courtyard", 128)
    t0 = time.perf_counter()
    specular = SphericalIFD(GGX(0.3, f0=0.05), args.order, lights=256).prefilter(env)
    spec = specular(n, v, params={"alpha": alpha}, mask=m)  # builds (or loads) the alpha table
    first = time.perf_counter() - t0
    diffuse = SphericalIFD(Lambert(1.0), 8, lights=64).prefilter(env)
    diff = diffuse(n, v, params={"albedo": albedo}, mask=m)
    mean_alpha = float(alpha[m].mean())
    spec_const = specular(n, v, params={"alpha": mean_alpha}, mask=m)
    textured, constant = diff + spec, diff + spec_const
    print(f"first frame with an alpha map ({args.size}x{args.size}, order {args.order}, 256 lights): {first:.2f} s")

    exposure = 0.6 / float(textured[m.expand_as(textured)].median())
    shown_albedo = torch.where(m, albedo, torch.ones(()))
    shown_alpha = torch.where(m, alpha, torch.full((), float("nan")))
    fig, axes = plt.subplots(1, 4, figsize=(11, 3.1))
    axes[0].imshow(shown_albedo[0].permute(1, 2, 0).numpy())
    axes[0].set_title("albedo map", fontsize=9)
    im = axes[1].imshow(shown_alpha[0, 0].numpy(), cmap="viridis", vmin=0.1, vmax=0.7)
    axes[1].set_title("GGX roughness map (alpha)", fontsize=9)
    fig.colorbar(im, ax=axes[1], fraction=0.046, pad=0.02)
    axes[2].imshow(tonemap(constant, exposure))
    axes[2].set_title(f"constant alpha = {mean_alpha:.2f}", fontsize=9)
    axes[3].imshow(tonemap(textured, exposure))
    axes[3].set_title("roughness map", fontsize=9)
    for a in axes:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    path = os.path.join(args.out, "textured_material.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print("wrote", path)


if __name__ == "__main__":
    main()
