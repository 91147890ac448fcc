"""Accuracy of IFD filtering with per-pixel angle and scale against the exact float64 filter.

For anisotropic Gaussians (aspect 1..16, sigma_v >= 1.5 px, sigma_u <= 64 px) and second
derivatives of Gaussians, on interior pixels of ``skimage.data.camera()``, with angle and scale
(0.75..1.25) varying smoothly over the image. PSNR is relative to peak 1 for Gaussians and to the
exact output's range for derivatives (the issue's targets: >= 50 dB for aspect <= 8 at s <= 64,
>= 45 dB for aspect 16 at s <= 128, >= 40 dB for second derivatives).

Each case is run twice: fitted for and applied with bilinear lookups (``interpolation="linear"``,
the default) and with quadratic lookups (``interpolation="quadratic"``), side by side.

``--dtype float32`` filters a float32 copy of the image (the lookups then compute in float32; the
exact filter stays float64).

Run:  python benchmarks/accuracy_filter2d.py [--pixels 64] [--quick] [--dtype float64|float32]
"""
import argparse
import math
import time

import numpy as np
import skimage.data
import torch

import torch_ifd as ifd
from torch_ifd.planar.reference import anisotropic_gaussian_fn, exact_filter2d, gaussian_derivative_fn


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pixels", type=int, default=64, help="output pixels per side of the evaluated region")
    ap.add_argument("--quick", action="store_true", help="the cases up to 64 terms and sigma_u <= 16 only")
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="dtype of the filtered image")
    args = ap.parse_args()
    dtype = getattr(torch, args.dtype)
    print(f"image dtype {args.dtype}; exact filter float64", flush=True)
    img = torch.from_numpy(skimage.data.camera().astype(np.float64) / 255)[None, None]
    N = args.pixels

    def run(su, sv, terms, order=None):
        R = int(math.ceil(4 * max(su, sv) * 1.25)) + 2
        y0 = x0 = max(R, 256 - N // 2 - 0)
        crop = img[..., y0 - R:y0 + N + R, x0 - R:x0 + N + R]
        H, W = crop.shape[-2:]
        yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
        angle = (0.3 + 0.02 * xx - 0.015 * yy)[None, None]
        scale = (1.0 + 0.25 * torch.sin(xx / 23) * torch.cos(yy / 17))[None, None]
        if order is None:
            k, fn = ifd.anisotropic_gaussian(su, sv), anisotropic_gaussian_fn(su, sv)
        else:
            k, fn = ifd.gaussian_derivative(su, sv, order=order), gaussian_derivative_fn(su, sv, order)
        pix = torch.stack(torch.meshgrid(torch.arange(R, R + N), torch.arange(R, R + N), indexing="xy"), -1).reshape(-1, 2)
        ref = exact_filter2d(crop, fn, R, angle, scale, pixels=pix)
        peak = 1.0 if order is None else float(ref.max() - ref.min())
        name = f"G({su:g}, {sv:g})" if order is None else f"d{order} G({su:g}, {sv:g})"
        cols = []
        for interpolation in ("linear", "quadratic"):
            t = time.perf_counter()
            dec = ifd.decompose2d(k, terms=terms, interpolation=interpolation)
            t_fit = time.perf_counter() - t
            out = ifd.ifd_filter2d(crop.to(dtype), dec, angle.to(dtype), scale.to(dtype),
                                   interpolation=interpolation).double()
            e = out[0, 0][pix[:, 1], pix[:, 0]] - ref[0, 0]
            p = 20 * math.log10(peak / float(e.pow(2).mean().sqrt()))
            cols.append(f"{interpolation[:4]}: fit {-20 * math.log10(dec.kernel_error):5.1f} dB "
                        f"max|w| {float(dec.weights.abs().max()):.3f} PSNR {p:6.1f} dB ({t_fit:.1f} s)")
        print(f"{name:18s} aspect {su / sv:5.1f}  terms {dec.num_terms:4d} | " + " | ".join(cols), flush=True)

    big = [] if args.quick else [(32.0, 4.0), (64.0, 8.0)]
    for su, sv in [(8.0, 8.0), (4.0, 2.0), (16.0, 4.0), (16.0, 2.0), (12.0, 1.5)] + big:
        for terms in (32, 64):
            run(su, sv, terms)
    for su, sv in ([] if args.quick else [(24.0, 1.5), (32.0, 2.0), (64.0, 4.0)]):
        for terms in (64, 128):
            run(su, sv, terms)
    for order in ("xx", "xy", "yy"):
        run(3.0, 3.0, 64, order)
    run(6.0, 2.0, 64, "xx")


if __name__ == "__main__":
    main()
