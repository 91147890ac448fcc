"""
Relighting a normal map: a material preview under shipped HDR maps
===================================================================

The Python counterpart of ``torch-ifd shade ENVMAP --normals normal.png``: a tangent-space normal
map, an albedo map and a roughness map are relit by spherical IFD, seen straight on. The script
draws a bevelled brick wall itself (a height field with bevelled bricks, recessed mortar and a
little grain, its normals encoded as an 8-bit OpenGL normal map), so that it needs no files, then
uses the public API as on a user's images:

* :func:`~torch_ifd.sphere.decode_normal_map` decodes the RGB image (``2 v - 1``; ``"opengl"``:
  green is +y up, ``"directx"``: green is +y down);
* :func:`~torch_ifd.sphere.normal_map_gbuffer` turns the tangent normals into a G-buffer of a flat
  square facing the camera (image right and up are tangent x and y);
* :class:`~torch_ifd.sphere.SphericalIFD` shades it: GGX with the per-pixel roughness map
  (``params={"alpha": ...}``, whose parameter table is built once and cached on disk) plus a
  Lambert layer times the albedo map.

The figure shows the three input maps, the wall under the ``courtyard`` and the ``studio`` maps,
and the same image decoded with the wrong green convention (DirectX): the bevels that face the sky
turn dark and the lower ones light up, which is how a flipped normal map gives itself away.

Run::

    python examples/plot_normal_map.py --out out
"""
import argparse
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from torch_ifd.sphere import (  # noqa: E402
    GGX,
    Lambert,
    SphericalIFD,
    decode_normal_map,
    load_bundled_envmap,
    normal_map_gbuffer,
)


def brick_wall(size, rows=6, bevel=0.12, seed=0):
    """Height ``(1, 1, S, S)``, brick mask ``(1, 1, S, S)`` (1 on bricks) and a brick id per pixel.

    Bricks twice as wide as high, every other row shifted by half a brick; the height rises over
    ``bevel`` (in brick heights) from the mortar to the brick's flat face.
    """
    gen = torch.Generator().manual_seed(seed)
    t = (torch.arange(size, dtype=torch.float64) + 0.5) / size * rows  # brick heights
    v, u = torch.meshgrid(t, t, indexing="ij")  # v: down the image, u: right
    row = torch.floor(v)
    u = u + 0.5 * (row % 2)  # running bond
    col = torch.floor(u / 2)
    fv, fu = v - row, u / 2 - col  # position inside the brick, in [0, 1)
    mortar = 0.06
    edge = torch.minimum(torch.minimum(fv, 1 - fv), 2 * torch.minimum(fu, 1 - fu))  # distance to the edge, brick heights
    face = ((edge - mortar) / bevel).clamp(0, 1)
    height = 0.08 * (face * (2 - face))  # a rounded bevel up to the flat face
    height = height + 0.002 * torch.randn(size, size, generator=gen, dtype=torch.float64)  # grain
    ids = (row * 1000 + col).long()
    return height[None, None], (edge > mortar).to(torch.float64)[None, None], ids


def encode_opengl(height, pixel):
    """8-bit OpenGL normal map ``(1, 3, S, S)`` in [0, 1] of a height field (x right, y up, z out)."""
    h = F.pad(height, (1, 1, 1, 1), mode="replicate")
    dh_dx = (h[..., 1:-1, 2:] - h[..., 1:-1, :-2]) / (2 * pixel)
    dh_dup = -(h[..., 2:, 1:-1] - h[..., :-2, 1:-1]) / (2 * pixel)  # image rows run down: up is -row
    n = torch.cat([-dh_dx, -dh_dup, torch.ones_like(dh_dx)], 1)
    n = n / n.norm(dim=1, keepdim=True)
    return torch.round((n + 1) / 2 * 255) / 255  # what a PNG stores


def tonemap(img, exposure):
    x = (img[0].permute(1, 2, 0).clamp_min(0) * exposure).numpy()
    return (x / (1 + x)) ** (1 / 2.2)


def relight(normals, albedo, alpha, env, order, lights):
    """Plastic: GGX (per-pixel alpha, f0 0.04) plus Lambert times the albedo, as ``torch-ifd shade``."""
    g = normal_map_gbuffer(normals)
    n, v, t, m = g["normal"], g["view"], g["tangent"], g["mask"]
    lo, hi = float(alpha.min()), float(alpha.max())
    specular = SphericalIFD(GGX((lo * hi) ** 0.5, f0=0.04), order, lights=lights, param_range=(lo, hi),
                            param_samples=8).prefilter(env)
    diffuse = SphericalIFD(Lambert(1.0), 8, lights=lights).prefilter(env)
    with torch.no_grad():
        spec = specular(n, v, tangent=t, params={"alpha": alpha}, mask=m)
        return spec + diffuse(n, v, tangent=t, mask=m) * albedo


def main():
    ap = argparse.ArgumentParser(description="relight a normal map with albedo and roughness maps")
    ap.add_argument("--out", default="out")
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--order", type=int, default=12)
    ap.add_argument("--lights", type=int, default=64)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    rows = 6
    height, brick, ids = brick_wall(args.size, rows)
    normal_png = encode_opengl(height, rows / args.size).float()
    # per-brick colour variation, grey mortar; rough mortar, smoother brick faces
    gen = torch.Generator().manual_seed(1)
    shade = 0.75 + 0.5 * torch.rand(int(ids.max()) + 1, generator=gen)
    red = torch.tensor([0.42, 0.13, 0.07]).reshape(1, 3, 1, 1) * shade[ids][None, None].float()
    mortar = torch.tensor([0.50, 0.48, 0.45]).reshape(1, 3, 1, 1)
    b = brick.float()
    albedo = mortar + (red - mortar) * b
    alpha = (0.8 - 0.55 * b).clamp(0.1, 1.0)  # GGX alpha: 0.25 on the faces, 0.8 on the mortar

    normals = decode_normal_map(normal_png, "opengl")
    flipped = decode_normal_map(normal_png, "directx")  # the wrong convention, for comparison
    t0 = time.perf_counter()
    courtyard = load_bundled_envmap("courtyard", 64)
    studio = load_bundled_envmap("studio", 64)
    lit = relight(normals, albedo, alpha, courtyard, args.order, args.lights)
    t1 = time.perf_counter()
    lit_studio = relight(normals, albedo, alpha, studio, args.order, args.lights)
    wrong = relight(flipped, albedo, alpha, courtyard, args.order, args.lights)
    print(f"{args.size}x{args.size} normal map relit (order {args.order}, {args.lights} lights): "
          f"first {t1 - t0:.2f} s, all three {time.perf_counter() - t0:.2f} s")

    # the bevels facing up (toward the courtyard's sky) against those facing down
    up = normals[:, 1:2] > 0.3
    down = normals[:, 1:2] < -0.3
    lum = lit.mean(1, keepdim=True)
    lum_wrong = wrong.mean(1, keepdim=True)
    print(f"mean radiance of upward / downward bevels: {float(lum[up].mean()):.3f} / {float(lum[down].mean()):.3f} "
          f"(OpenGL), {float(lum_wrong[up].mean()):.3f} / {float(lum_wrong[down].mean()):.3f} (decoded as DirectX)")

    fig, axes = plt.subplots(2, 3, figsize=(10, 7))
    panels = [
        (normal_png[0].permute(1, 2, 0).numpy(), "normal map (OpenGL, 8-bit)"),
        (albedo[0].permute(1, 2, 0).numpy(), "albedo map"),
        (None, "GGX roughness map (alpha)"),
        (tonemap(lit, 0.3 / float(lit.median())), "relit: courtyard"),
        (tonemap(lit_studio, 0.3 / float(lit_studio.median())), "relit: studio"),
        (tonemap(wrong, 0.3 / float(lit.median())), "courtyard, decoded as DirectX (wrong)"),
    ]
    for ax, (img, title) in zip(axes.flat, panels):
        if img is None:
            im = ax.imshow(alpha[0, 0].numpy(), cmap="viridis", vmin=0.1, vmax=0.9)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        else:
            ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    path = os.path.join(args.out, "normal_map.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print("wrote", path)


if __name__ == "__main__":
    main()
