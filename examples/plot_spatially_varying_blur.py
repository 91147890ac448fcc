"""
Spatially varying anisotropic blur
==================================

A long, thin anisotropic Gaussian (``sigma_u = 12`` px along the filter's axis, ``sigma_v = 1.5``
px across) is decomposed once into 64 displaced isotropic Gaussians. The photograph is then
prefiltered with the few isotropic kernels, and every output pixel is 64 lookups into that stack,
with the filter turned to follow circles around the image centre and growing from half to twice
its size toward the corners — a different filter at every pixel, at the cost of one.

The script writes ``spatially_varying_blur.png`` into ``--out``, four labelled panels: the input,
the per-pixel angle map (hue = filter direction, mod 180 degrees), the per-pixel scale map (black
0.5, white 2) and the output.
"""
import argparse
import math
import time
from pathlib import Path

import numpy as np
import skimage.data
import torch

import torch_ifd as ifd
from skimage.color import hsv2rgb

from torch_ifd.io import labelled_row, write_image


def main(argv=None):
    ap = argparse.ArgumentParser(description="Filter a bundled photograph with a spatially varying anisotropic Gaussian.")
    ap.add_argument("--out", default="out", help="output folder (default: ./out)")
    ap.add_argument("--terms", type=int, default=64, help="number of IFD terms (lookups per pixel)")
    args = ap.parse_args(argv)

    # scikit-image ships this photograph (public domain, NASA)
    img = torch.from_numpy(skimage.data.astronaut().astype(np.float32) / 255).permute(2, 0, 1)[None]
    B, C, H, W = img.shape

    t = time.perf_counter()
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(sigma_u=12.0, sigma_v=1.5), terms=args.terms)
    t_fit = time.perf_counter() - t

    # per-pixel transform: the filter's long axis runs along circles around the centre
    # (angle = polar angle + 90 deg) and its size grows with the distance to the centre
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    dx, dy = xx - (W - 1) / 2, yy - (H - 1) / 2
    angle = (torch.atan2(dy, dx) + math.pi / 2)[None, None]
    radius = torch.sqrt(dx**2 + dy**2) / math.hypot(W / 2, H / 2)
    scale = (0.5 + 1.5 * radius)[None, None]

    layer = ifd.IFDFilter2d(dec)
    t = time.perf_counter()
    out = layer(img, angle=angle, scale=scale)
    t_filter = time.perf_counter() - t

    Path(args.out).mkdir(parents=True, exist_ok=True)
    hue = (angle[0, 0] % math.pi) / math.pi  # a filter turned by 180 degrees is the same filter
    angle_rgb = torch.from_numpy(hsv2rgb(torch.stack([hue, torch.full_like(hue, 0.8), torch.ones_like(hue)], -1).numpy()))
    scale_gray = (scale[0] - 0.5) / 1.5
    figure = labelled_row(
        [img, angle_rgb.permute(2, 0, 1).float(), scale_gray, out.clamp(0, 1)],
        ["input", "angle map (hue: direction)", "scale map (0.5 black .. 2 white)", f"output, {dec.num_terms} lookups/pixel"],
    )
    path = write_image(Path(args.out) / "spatially_varying_blur.png", figure)
    print(f"decomposition: {dec.num_terms} terms, kernel error {dec.kernel_error:.1e}, fitted in {t_fit:.2f} s")
    print(f"filtered {W}x{H} RGB with per-pixel angle and scale in {t_filter:.2f} s -> {path}")
    return path


if __name__ == "__main__":
    main()
