"""
PSNR against the number of terms
================================

How many displaced isotropic Gaussians does an anisotropic Gaussian need? This is the question of
the paper's Figure 4: we decompose Gaussians of aspect ratio 1 to 16 (``sigma_v = 2`` px across,
``sigma_u = aspect * sigma_v`` along) with an increasing budget of terms and measure the
image-domain accuracy. For a spatially constant transform the IFD output is the image correlated
with the rasterised decomposition, so the PSNR of ``camera ⋆ fit`` against ``camera ⋆ g`` is exactly
the accuracy of IFD filtering (before any lookup interpolation).

Thin filters need many small atoms along their length: the curves for large aspects start low and
climb steeply once the budget covers the filter's length at about one atom per ``sigma_v``.

Run::

    python examples/plot_decomposition_terms.py --out out
"""
import argparse
import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import skimage.data  # noqa: E402
from scipy.signal import fftconvolve  # noqa: E402

from torch_ifd.planar.decompose import decompose2d  # noqa: E402
from torch_ifd.planar.kernels import anisotropic_gaussian  # noqa: E402


def image_psnr(fit, g, img):
    K = max(fit.shape[0], g.shape[0])
    pad = lambda a: np.pad(a, (K - a.shape[0]) // 2)  # noqa: E731
    fit, g = pad(fit), pad(g)
    padded = np.pad(img, K // 2, mode="reflect")
    a = fftconvolve(padded, fit[::-1, ::-1], mode="valid")
    b = fftconvolve(padded, g[::-1, ::-1], mode="valid")
    return 10 * np.log10(1.0 / np.mean((a - b) ** 2))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--out", default="out", help="output folder for the PNG")
    ap.add_argument("--sigma-v", type=float, default=2.0, help="width across the filter, pixels")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    img = skimage.data.camera().astype(np.float64) / 255.0
    aspects = [1, 2, 4, 8, 16]
    budgets = [4, 8, 16, 24, 32, 48, 64, 96, 128]
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for a in aspects:
        g = anisotropic_gaussian(a * args.sigma_v, args.sigma_v)
        terms, psnrs = [], []
        for T in budgets:
            t0 = time.perf_counter()
            dec = decompose2d(g, terms=T)
            p = min(image_psnr(dec.rasterize().numpy(), g.numpy(), img), 140.0)
            terms.append(dec.num_terms)
            psnrs.append(p)
            print(f"aspect {a:>2}: terms {T:>3} -> {dec.num_terms:>3}  PSNR {p:6.1f} dB  ({time.perf_counter() - t0:.2f} s)")
        ax.plot(terms, psnrs, "o-", label=f"aspect {a}")
    ax.axhline(50, color="gray", ls=":", lw=1)
    ax.axhline(45, color="gray", ls="--", lw=1)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("number of terms s")
    ax.set_ylabel("PSNR vs exact filtering (dB)")
    ax.set_title(f"IFD of anisotropic Gaussians, sigma_v = {args.sigma_v:g} px (camera)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = os.path.join(args.out, "decomposition_terms.png")
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
