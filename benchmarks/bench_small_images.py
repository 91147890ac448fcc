"""Small photos (under 128x128 px, the fallback of the noise estimate): the plain Haar white level,
0.7 times it, and the library's fallback (``two_scale_sigma``: the Haar level less what persists at
twice the scale), PSNR gain over the noisy input, in one run.

Crops of 8, 32 and 100 px from the centre and two offsets of scikit-image photos, white Gaussian
noise of sigma 0.005-0.06 then 8-bit rounding; ``denoise(noisy, noise=NoiseModel.white(level))``. Tuning images (the two rules were compared on
them): astronaut, chelsea, coffee, rocket.
Held out: immunohistochemistry, motorcycle (stereo left), hubble deep field.

    python benchmarks/bench_small_images.py [--record docs/_static/bench_small_images.txt]
"""
from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch
from skimage import data

import torch_ifd as ifd
from torch_ifd.noise import NoiseModel, channel_noise_sigma, two_scale_sigma
from torch_ifd.colour import to_opponent

TUNING = {"astronaut": data.astronaut, "chelsea": data.chelsea, "coffee": data.coffee, "rocket": data.rocket}
HELD_OUT = {"immunohistochemistry": data.immunohistochemistry, "motorcycle": lambda: data.stereo_motorcycle()[0],
            "hubble": data.hubble_deep_field}
SIZES = (8, 32, 80)
SIGMAS = (0.005, 0.01, 0.03, 0.1)
RULES = {"haar": lambda planes: channel_noise_sigma(planes)[0],
         "0.7 haar": lambda planes: 0.7 * channel_noise_sigma(planes)[0],
         "two-scale": lambda planes: two_scale_sigma(planes)[0]}


def _psnr(a, b):
    return float(10 * torch.log10(1 / ((a - b) ** 2).mean().clamp_min(1e-12)))


def _crops(image, size):
    x = torch.from_numpy(image.astype(np.float32) / 255).permute(2, 0, 1)[None]
    H, W = x.shape[-2:]
    for off in range(3):
        y0 = H // 2 - size // 2 - 40 * off
        x0 = W // 2 - size // 2 + 60 * off - 30 * (off == 2)
        yield off, x[..., y0:y0 + size, x0:x0 + size]


def gains(images, size, sigma):
    """{rule: [PSNR gain in dB per crop]}"""
    out = {r: [] for r in RULES}
    for load in images.values():
        for off, clean in _crops(load(), size):
            g = torch.Generator().manual_seed(1 + off)
            noisy = torch.round((clean + sigma * torch.randn(clean.shape, generator=g)).clamp(0, 1) * 255) / 255
            planes = to_opponent(noisy)
            for rule, level in RULES.items():
                model = NoiseModel.white(level(planes).double().tolist(), channels=3)
                out[rule].append(_psnr(ifd.denoise(noisy, noise=model), clean) - _psnr(noisy, clean))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--record", help="also write the table to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    lines = [f"PSNR gain over the noisy crop, dB: mean / worst, per white-level rule: {', '.join(RULES)}"]
    for label, images in (("tuning", TUNING), ("held out", HELD_OUT)):
        lines.append(f"-- {label}: {', '.join(images)}")
        for size in SIZES:
            for sigma in SIGMAS:
                g = gains(images, size, sigma)
                cells = "   ".join(f"{r}: {np.mean(v):+6.2f} / {np.min(v):+6.2f}" for r, v in g.items())
                lines.append(f"{size:4d} px  sigma {sigma:.3f}   {cells}")
                print(lines[-1], flush=True)
    if args.record:
        with open(args.record, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
