"""
Inverse rendering on the CPU: lighting and GGX roughness from four photos of a sphere
=====================================================================================

Four views of a glossy metal sphere (GGX, ``alpha = 0.3``, ``f0 = 0.9``) under the bundled ``city``
map are rendered by brute-force quadrature over every texel (:func:`~torch_ifd.sphere.shade_reference`,
the ground truth). Starting from a constant grey map and ``alpha = 0.5``, gradient descent through
spherical IFD (:func:`~torch_ifd.sphere.fit_lighting`) recovers the lighting, as SH coefficients
of a residual map at order 8 plus 8 point lights, and the roughness. A fifth view, never seen by
the fit, checks the result.

:class:`~torch_ifd.sphere.FixedGeometryShader` makes this cheap: the views do not move, so
:class:`~torch_ifd.sphere.SphericalIFD` shades each SH basis function once, at a few values of
``alpha``, and every step of the descent is then one matrix product plus the exact evaluation of
the lights. The figure shows the views (truth and fit), the held-back view, the true and the
recovered maps, and the loss and ``alpha`` along the descent.

Run::

    python examples/plot_inverse_rendering.py --out out
"""
import argparse
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from torch_ifd.sphere import (  # noqa: E402
    GGX,
    FixedGeometryShader,
    eye_direction,
    fit_lighting,
    load_bundled_envmap,
    shade_reference,
    sphere_gbuffer,
)


def views(size, eyes):
    """The sphere seen from each (azimuth, elevation), stacked along the batch."""
    gbs = [sphere_gbuffer(size, eye_direction(*e)) for e in eyes]
    return {k: torch.cat([g[k] for g in gbs]) for k in ("normal", "view", "mask")}


def tonemap(img, exposure):
    x = (img.permute(1, 2, 0).clamp_min(0) * exposure).numpy()
    return (x / (1 + x)) ** (1 / 2.2)


def main():
    ap = argparse.ArgumentParser(description="inverse rendering of lighting and roughness")
    ap.add_argument("--out", default="out")
    ap.add_argument("--map", default="city")
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--lights", type=int, default=8)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    alpha_true, f0, order = 0.3, 0.9, 8
    t0 = time.perf_counter()
    env = load_bundled_envmap(args.map, 32, torch.float64)
    eyes = [(0, 10), (90, -10), (180, 10), (270, -10), (45, 35)]
    train, held = views(args.size, eyes[:4]), views(args.size, eyes[4:])
    images = shade_reference(env, train["normal"], train["view"], GGX(alpha_true, f0), mask=train["mask"])
    truth = shade_reference(env, held["normal"], held["view"], GGX(alpha_true, f0), mask=held["mask"])
    t1 = time.perf_counter()
    options = dict(order=order, param_range=(0.2, 0.6), param_nodes=4)
    shader = FixedGeometryShader(GGX(0.5, f0), train["normal"], train["view"], mask=train["mask"], **options)
    held_shader = FixedGeometryShader(GGX(0.5, f0), held["normal"], held["view"], mask=held["mask"], **options)
    t2 = time.perf_counter()
    fit = fit_lighting(shader, images, lights=args.lights, param_init=0.5, steps=args.steps)
    t3 = time.perf_counter()
    fitted = fit.render(shader)
    predicted = fit.render(held_shader)
    error = float((predicted - truth).norm() / truth.norm())
    print(f"ground truth {t1 - t0:.1f} s, transfer {t2 - t1:.1f} s, descent {t3 - t2:.1f} s, total {t3 - t0:.1f} s "
          f"(load average {os.getloadavg()[0]:.1f})")
    print(f"alpha {fit.param:.4f} (truth {alpha_true}), held-out relative RMS error {100 * error:.2f}%")

    exposure = 1.0 / float(images[train["mask"].expand_as(images)].mean())
    fig = plt.figure(figsize=(12, 7.2))
    grid = fig.add_gridspec(3, 6, height_ratios=[1, 1, 1.1])
    for k in range(4):
        for r, (img, label) in enumerate(((images, "truth"), (fitted, "fit"))):
            ax = fig.add_subplot(grid[r, k])
            ax.imshow(tonemap(img[k], exposure))
            ax.set_title(f"view {k + 1}: {label}", fontsize=8)
            ax.axis("off")
    for r, (img, label) in enumerate(((truth, "held-back view: truth"), (predicted, f"prediction ({100 * error:.1f}% error)"))):
        ax = fig.add_subplot(grid[r, 4])
        ax.imshow(tonemap(img[0], exposure))
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    env_exposure = 1.0 / float(env.mean())
    for r, (m, label) in enumerate(((env, f"true map ({args.map})"), (fit.envmap(32), "recovered (SH 8 + lights)"))):
        ax = fig.add_subplot(grid[r, 5])
        ax.imshow(tonemap(m.float(), env_exposure))
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    ax = fig.add_subplot(grid[2, :3])
    ax.semilogy(fit.losses)
    ax.set_xlabel("Adam step")
    ax.set_ylabel("relative squared error")
    ax.set_title("loss on the four views", fontsize=9)
    ax = fig.add_subplot(grid[2, 3:])
    ax.plot(fit.params, label="fitted")
    ax.axhline(alpha_true, color="k", ls="--", lw=1, label="truth")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("GGX alpha")
    ax.legend(fontsize=8)
    ax.set_title(f"roughness: {fit.param:.3f} (truth {alpha_true})", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "inverse_rendering.png"), dpi=90)


if __name__ == "__main__":
    main()
