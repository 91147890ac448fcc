"""
Inverse rendering on the CPU: lighting and GGX roughness from four photos of a sphere
=====================================================================================

Four views of a glossy metal sphere (GGX, ``alpha = 0.3``, ``f0 = 0.9``) under the bundled ``city``
map are rendered by brute-force quadrature over every texel (:func:`~torch_ifd.sphere.shade_reference`,
the ground truth). Starting from ``alpha = 0.5`` and no lights, :func:`~torch_ifd.sphere.fit_lighting`
recovers the lighting, as SH coefficients of a residual map at order 8 plus 32 point lights, and
the roughness. A fifth view, never seen by the fit, checks the result.

:class:`~torch_ifd.sphere.FixedGeometryShader` makes this cheap: the views do not move, so the
spherical-IFD radiance of each SH basis function is computed once, in closed form, at a few values
of ``alpha``; the rendering is then linear in the lighting. For each ``alpha`` and set of light
directions the fit solves for the SH coefficients and the light powers exactly (least squares; in
the last solve constrained to a non-negative map and non-negative powers) and searches only
``alpha`` and the directions: lights placed one at a time where the residual asks for them, a
1-D search of ``alpha``, then L-BFGS-B on both, with gradients through spherical IFD. The figure
shows the views (truth and fit), the held-back view, the true and the recovered maps, and the loss
and ``alpha`` at every evaluation of the fit.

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
    sh_synthesize,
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
    ap.add_argument("--steps", type=int, default=40, help="L-BFGS-B iterations")
    ap.add_argument("--lights", type=int, default=32)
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
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # products over a few thousand pixels: a second thread costs more than it gives
    fit = fit_lighting(shader, images, lights=args.lights, param_init=0.5, steps=args.steps)
    torch.set_num_threads(threads)
    t3 = time.perf_counter()
    fitted = fit.render(shader)
    predicted = fit.render(held_shader)
    error = float((predicted - truth).norm() / truth.norm())
    recovered = fit.envmap(64)
    sh_map = sh_synthesize(fit.sh, 64)
    print(f"ground truth {t1 - t0:.1f} s, transfer {t2 - t1:.1f} s, fit {t3 - t2:.1f} s ({len(fit.losses)} evaluations), "
          f"total {t3 - t0:.1f} s (load average {os.getloadavg()[0]:.1f})")
    print(f"alpha {fit.param:.4f} (truth {alpha_true}), held-out relative RMS error {100 * error:.2f}%, "
          f"training views {100 * float((fitted - images).norm() / images.norm()):.2f}%")
    print(f"recovered SH map: min {float(sh_map.min()):.4g}, max {float(sh_map.max()):.4g} (64 x 128 texels); "
          f"light powers >= {float(fit.light_power.min()):.3g}")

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
    for r, (m, label) in enumerate(((env, f"true map ({args.map})"), (recovered, "recovered (SH 8 + lights)"))):
        ax = fig.add_subplot(grid[r, 5])
        ax.imshow(tonemap(m.float(), env_exposure))
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    stages = {"lights": "lights placed", "search": "alpha search", "refine": "L-BFGS-B", "final": "non-negative"}
    ax = fig.add_subplot(grid[2, :3])
    for stage, label in stages.items():
        at = [i for i, s in enumerate(fit.stages) if s == stage]
        ax.semilogy(at, [fit.losses[i] for i in at], ".", ms=4, label=label)
    ax.set_xlabel("evaluation (lighting solved for alpha and the light directions)")
    ax.set_ylabel("relative squared error")
    ax.legend(fontsize=7)
    ax.set_title(f"loss on the four views (fit: {t3 - t2:.1f} s)", fontsize=9)
    ax = fig.add_subplot(grid[2, 3:])
    ax.plot(fit.params, ".-", ms=3, lw=0.8, label="fitted")
    ax.axhline(alpha_true, color="k", ls="--", lw=1, label="truth")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("GGX alpha")
    ax.legend(fontsize=8)
    ax.set_title(f"roughness: {fit.param:.3f} (truth {alpha_true})", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "inverse_rendering.png"), dpi=90)


if __name__ == "__main__":
    main()
