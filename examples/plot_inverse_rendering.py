"""
Inverse rendering on the CPU: lighting and GGX roughness from four photos of a sphere
=====================================================================================

Four 64 x 64 views of a glossy metal sphere (GGX, ``alpha = 0.3``, ``f0 = 0.9``) under the bundled ``city``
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
import numpy as np  # noqa: E402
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


def tonemap(img, exposure, mask=None):
    """Display RGB ``(H, W, 3)`` of a radiance image ``(3, H, W)``; RGBA, transparent off the sphere, with ``mask``."""
    x = (img.permute(1, 2, 0).clamp_min(0) * exposure).numpy()
    rgb = (x / (1 + x)) ** (1 / 2.2)
    return rgb if mask is None else np.concatenate([rgb, mask.permute(1, 2, 0).float().numpy()], -1)


def main():
    ap = argparse.ArgumentParser(description="inverse rendering of lighting and roughness")
    ap.add_argument("--out", default="out")
    ap.add_argument("--map", default="city")
    ap.add_argument("--size", type=int, default=64, help="sphere width and height in pixels")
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
    t2, cpu2 = time.perf_counter(), time.process_time()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # products over a few thousand pixels: a second thread costs more than it gives
    fit = fit_lighting(shader, images, lights=args.lights, param_init=0.5, steps=args.steps)
    torch.set_num_threads(threads)
    t3, fit_cpu = time.perf_counter(), time.process_time() - cpu2  # one thread: its CPU time is its time on a quiet machine
    fitted = fit.render(shader)
    predicted = fit.render(held_shader)
    error = float((predicted - truth).norm() / truth.norm())
    recovered = fit.envmap(64)
    sh_map = sh_synthesize(fit.sh, 64)
    print(f"ground truth {t1 - t0:.1f} s, transfer {t2 - t1:.1f} s, fit {t3 - t2:.1f} s ({fit_cpu:.1f} s CPU, "
          f"{len(fit.losses)} evaluations), "
          f"total {t3 - t0:.1f} s (load average {os.getloadavg()[0]:.1f})")
    print(f"alpha {fit.param:.4f} (truth {alpha_true}), held-out relative RMS error {100 * error:.2f}%, "
          f"training views {100 * float((fitted - images).norm() / images.norm()):.2f}%")
    print(f"recovered SH map: min {float(sh_map.min()):.4g}, max {float(sh_map.max()):.4g} (64 x 128 texels); "
          f"light powers >= {float(fit.light_power.min()):.3g}")

    exposure = 1.0 / float(images[train["mask"].expand_as(images)].mean())
    env_exposure = 1.0 / float(env.mean())
    # a square cell per view and a 2:1 cell for the maps, so that every image fills its cell
    fig = plt.figure(figsize=(12, 6.3))
    grid = fig.add_gridspec(3, 6, width_ratios=[1, 1, 1, 1, 1, 2], height_ratios=[1, 1, 1.45],
                            left=0.055, right=0.995, top=0.96, bottom=0.075, wspace=0.04, hspace=0.16)
    held_label = f"prediction ({100 * error:.1f}% error)"
    panels = [[(images[k], train["mask"][k], f"view {k + 1}: truth") for k in range(4)]
              + [(truth[0], held["mask"][0], "held-back view: truth"), (env, None, f"true map ({args.map})")],
              [(fitted[k], train["mask"][k], f"view {k + 1}: fit") for k in range(4)]
              + [(predicted[0], held["mask"][0], held_label), (recovered, None, "recovered (SH 8 + lights)")]]
    for r in range(2):
        for k, (img, mask, label) in enumerate(panels[r]):
            ax = fig.add_subplot(grid[r, k])
            ax.imshow(tonemap(img.float(), env_exposure if mask is None else exposure, mask), interpolation="lanczos")
            ax.set_title(label, fontsize=8, pad=2)
            ax.axis("off")
    stages = {"lights": "lights placed", "search": "alpha search", "refine": "L-BFGS-B", "final": "non-negative"}
    plots = grid[2, :].subgridspec(1, 2, wspace=0.16)
    ax = fig.add_subplot(plots[0])
    for stage, label in stages.items():
        at = [i for i, s in enumerate(fit.stages) if s == stage]
        ax.semilogy(at, [fit.losses[i] for i in at], ".", ms=4, label=label)
    ax.set_xlabel("evaluation (lighting solved for alpha and the light directions)", fontsize=8)
    ax.set_ylabel("relative squared error", fontsize=8)
    ax.legend(fontsize=7)
    ax.set_title(f"loss on the four views (fit: {fit_cpu:.1f} s CPU, one thread)", fontsize=9)
    ax = fig.add_subplot(plots[1])
    ax.plot(fit.params, ".-", ms=3, lw=0.8, label="fitted")
    ax.axhline(alpha_true, color="k", ls="--", lw=1, label="truth")
    ax.set_xlabel("evaluation", fontsize=8)
    ax.set_ylabel("GGX alpha", fontsize=8)
    ax.legend(fontsize=8)
    ax.set_title(f"roughness: {fit.param:.3f} (truth {alpha_true})", fontsize=9)
    fig.savefig(os.path.join(args.out, "inverse_rendering.png"), dpi=100)


if __name__ == "__main__":
    main()
