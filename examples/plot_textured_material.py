"""
Spherical IFD: a textured material (albedo and roughness maps)
===============================================================

A brick dome lit by the shipped ``studio`` map (``--map`` picks another): the diffuse albedo
and the GGX roughness both vary per pixel. The bricks are procedural and laid on the sphere
itself, so the maps have no seam and no pole: courses of equal height run along the parallels,
each course holds a whole number of bricks (fewer toward the poles, as in a real dome, where one
cap brick closes it), every other course is shifted by half a brick, and the mortar joints are
equally wide everywhere. Each brick gets its own colour and gloss, and a fine grain (3D value
noise, a function of the surface point) is added on top. The maps are drawn at 3x3 samples per
pixel and averaged, so the thin joints do not alias.

* The diffuse lobe is ``Lambert`` shaded once and multiplied by the per-pixel RGB ``albedo``.
* The specular lobe is ``GGX`` with a per-pixel ``alpha`` map: matte mortar (α 0.7), smoother
  brick faces (α about 0.1 to 0.2). ``SphericalIFD`` interpolates its IFD weights from a table over
  the view and α (16 values in [0.1, 1]), built on the first call with an α map and cached on disk,
  so the next run, or another module with the same BRDF and order, starts at once.

The figure shows the two maps as they land on the sphere, the material with one constant roughness
(the map's mean) and with the roughness map: the map makes the mortar lines matte and the brick
faces glossy, so the studio lights stay sharp on the bricks and break at every joint, which a
constant α cannot do. The script prints the time from the constructor to the first frame.

Run::

    python examples/plot_textured_material.py --out out
"""
import argparse
import math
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

from torch_ifd.sphere import GGX, Lambert, SphericalIFD, load_bundled_envmap, sphere_gbuffer  # noqa: E402


def tonemap(img, exposure):
    x = (img[0].permute(1, 2, 0).clamp_min(0) * exposure).numpy()
    return (x / (1 + x)) ** (1 / 2.2)


def hash01(*ints):
    """A deterministic pseudo-random value in [0, 1) per tuple of integer tensors (a multiply-xorshift hash)."""
    h = torch.zeros_like(ints[0])
    for k, i in enumerate(ints):
        h = (h ^ (i * (0x9E3779B1 + 0x632BE5AB * k))) & 0xFFFFFFFF
        h = ((h ^ (h >> 15)) * 0x2C1B3C6D) & 0xFFFFFFFF
        h = ((h ^ (h >> 12)) * 0x297A2D39) & 0xFFFFFFFF
        h = h ^ (h >> 15)
    return h.double() / 2.0**32


def value_noise(p, frequency):
    """Smooth 3D value noise in [0, 1] at points ``p`` ``(..., 3)``: hashed lattice values, smoothstep-blended."""
    q = p * frequency
    cell = torch.floor(q)
    f = q - cell
    f = f * f * (3 - 2 * f)
    i = cell.long()
    out = torch.zeros(p.shape[:-1], dtype=p.dtype)
    for corner in range(8):
        d = [(corner >> a) & 1 for a in range(3)]
        w = torch.ones_like(out)
        for a in range(3):
            w = w * (f[..., a] if d[a] else 1 - f[..., a])
        out = out + w * hash01(i[..., 0] + d[0], i[..., 1] + d[1], i[..., 2] + d[2])
    return out


def brick_dome(normal, courses=24, brick_length=2.1, joint=0.12):
    """Brick maps of a sphere from its unit normals ``(1, 3, H, W)``: mortar ``(H, W)`` in {0, 1} and a brick tone and
    gloss ``(H, W)`` in [0, 1).

    ``courses`` courses from pole to pole, each of height ``h = pi / courses`` along the meridians; a course
    at polar angle ``theta`` holds ``round(2 pi sin(theta) / (brick_length h))`` bricks; joints are ``joint h``
    wide (arc length) in both directions. Everything is a function of the point, so nothing has a seam.
    """
    x, y, z = normal[0].double()
    theta, phi = torch.acos(z.clamp(-1, 1)), torch.atan2(y, x)
    h = math.pi / courses
    course = torch.floor(theta / h).clamp(0, courses - 1)
    per_course = torch.round(2 * math.pi * torch.sin((course + 0.5) * h) / (brick_length * h)).clamp_min(1)
    along = (phi / (2 * math.pi) + 0.5) * per_course + 0.5 * (course % 2)  # in bricks, running bond
    brick = torch.remainder(torch.floor(along), per_course)
    s = along - torch.floor(along)
    to_head = torch.minimum(s, 1 - s) * 2 * math.pi * torch.sin(theta) / per_course  # arc length to the head joint
    to_bed = torch.minimum(theta - course * h, (course + 1) * h - theta)  # arc length to the bed joint
    head = torch.where(per_course > 1, to_head, torch.full_like(to_head, math.inf))  # a cap brick has no head joint
    mortar = (torch.minimum(head, to_bed) < 0.5 * joint * h).double()
    c, b = course.long(), brick.long()
    return mortar, hash01(c, b, torch.zeros_like(c)), hash01(c, b, torch.ones_like(c))


def material_maps(size, eye, samples=3):
    """Albedo ``(1, 3, S, S)`` and GGX alpha ``(1, 1, S, S)``, the mean of ``samples**2`` points per pixel."""
    fine = sphere_gbuffer(size * samples, eye=eye)
    n, inside = fine["normal"], fine["mask"][0, 0].double()
    mortar, tone, gloss = brick_dome(n)
    grain = value_noise(n[0].permute(1, 2, 0), 40.0)  # the same fine texture on bricks and mortar
    brick_red = torch.tensor([0.30, 0.085, 0.05], dtype=torch.float64)
    brick_dark = torch.tensor([0.17, 0.06, 0.04], dtype=torch.float64)
    mortar_grey = torch.tensor([0.52, 0.50, 0.46], dtype=torch.float64)
    face = brick_dark + (brick_red - brick_dark) * (0.35 + 0.65 * tone)[..., None]
    face = face * (0.85 + 0.3 * grain)[..., None]
    albedo = torch.where(mortar[..., None] > 0, mortar_grey * (0.9 + 0.2 * grain)[..., None], face)
    alpha = torch.where(mortar > 0, torch.full_like(mortar, 0.7), 0.1 + 0.08 * gloss + 0.04 * grain)

    def pool(values):  # (C, Hs, Ws) -> (1, C, S, S), averaging the samples inside the sphere
        total = F.avg_pool2d((values * inside)[None], samples)
        return (total / F.avg_pool2d(inside[None, None], samples).clamp_min(1e-12)).float()

    return pool(albedo.permute(2, 0, 1)), pool(alpha[None])


def main():
    ap = argparse.ArgumentParser(description="textured material on a sphere (albedo + roughness maps)")
    ap.add_argument("--out", default="out")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--order", type=int, default=12)
    ap.add_argument("--map", default="studio", help="a bundled environment map")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    eye = (0.4, -1.0, 0.35)
    gb = sphere_gbuffer(args.size, eye=eye, dtype=torch.float32)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    albedo, alpha = material_maps(args.size, eye)
    alpha = alpha.clamp(0.1, 1.0)  # the tabulated range; the pooling keeps it, this only makes it explicit

    env = load_bundled_envmap(args.map, 128)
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

    exposure = 0.4 / float(textured[m.expand_as(textured)].median())
    shown_albedo = torch.where(m, albedo, torch.ones(()))
    shown_alpha = torch.where(m, alpha, torch.full((), float("nan")))
    fig, axes = plt.subplots(1, 4, figsize=(11, 3.1))
    axes[0].imshow(shown_albedo[0].permute(1, 2, 0).clamp(0, 1).numpy() ** (1 / 2.2))
    axes[0].set_title("albedo map (sRGB)", fontsize=9)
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
