"""Small photos (under 128x128 px, the fallback of the noise estimate): the plain Haar white level,
0.7 times it, the two-scale level (``two_scale_sigma``: the Haar level less what persists at twice the
scale, the fallback before issue 19) and the library's fallback (``denoise(noisy)``: the conservative
level of ``conservative_sigma``), with the true level for reference; PSNR gain over the noisy input,
in one run.

Crops of 8, 16, 32 and 80 px from the centre and two offsets of scikit-image photos, and the whole
photo decimated to 8 x 8 px without antialiasing (every (side / 8)-th pixel from three offsets: all
texture); white Gaussian noise of sigma 0-0.1 then 8-bit rounding. At sigma 0 the input is the clean
8-bit image: any change is a loss (PSNR capped at 120 dB). Tuning images (the rules were tuned on
them): astronaut, chelsea, coffee, rocket. Held out: immunohistochemistry, motorcycle (stereo left),
hubble deep field.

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
SIZES = (8, 16, 32, 80, "decimated 8")
SIGMAS = (0.0, 0.005, 0.01, 0.03, 0.1)
#: 8-bit rounding noise, the least level the true-level reference denoises at
ROUNDING = 1 / 255 / 12 ** 0.5
LEVELS = {"haar": lambda planes: channel_noise_sigma(planes)[0],
          "0.7 haar": lambda planes: 0.7 * channel_noise_sigma(planes)[0],
          "two-scale": lambda planes: two_scale_sigma(planes)[0]}
RULES = (*LEVELS, "library", "true")


def _psnr(a, b):
    return float(10 * torch.log10(1 / ((a.double() - b.double()) ** 2).mean().clamp_min(1e-12)))


def _crops(image, size):
    x = torch.from_numpy(image.astype(np.float32) / 255).permute(2, 0, 1)[None]
    H, W = x.shape[-2:]
    for off in range(3):
        if size == "decimated 8":
            step = min(H, W) // 8
            yield off, x[..., 7 * off::step, 11 * off::step][..., :8, :8].contiguous()
            continue
        y0 = H // 2 - size // 2 - 40 * off
        x0 = W // 2 - size // 2 + 60 * off - 30 * (off == 2)
        yield off, x[..., y0:y0 + size, x0:x0 + size]


def _denoised(noisy, rule, sigma):
    if rule == "library":
        return ifd.denoise(noisy)
    if rule == "true":
        return ifd.denoise(noisy, sigma=max(sigma, ROUNDING))
    return ifd.denoise(noisy, noise=NoiseModel.white(LEVELS[rule](to_opponent(noisy)).double().tolist(), channels=3))


def gains(images, size, sigma):
    """{rule: [PSNR gain in dB per crop]}"""
    out = {r: [] for r in RULES}
    for load in images.values():
        for off, clean in _crops(load(), size):
            g = torch.Generator().manual_seed(1 + off)
            noisy = torch.round((clean + sigma * torch.randn(clean.shape, generator=g)).clamp(0, 1) * 255) / 255
            for rule in RULES:
                result = _denoised(noisy, rule, sigma)
                unchanged = torch.equal(result, noisy)  # exactly 0, not a float64 rounding of the two PSNRs
                out[rule].append(0.0 if unchanged else _psnr(result, clean) - _psnr(noisy, clean))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--record", help="also write the table to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    lines = ["PSNR gain over the noisy crop, dB: mean / worst, per white-level rule: " + ", ".join(RULES),
             "(two-scale: the fallback before issue 19; library: denoise(noisy), the conservative fallback; "
             "true: the injected level, for reference)"]
    for label, images in (("tuning", TUNING), ("held out", HELD_OUT)):
        lines.append(f"-- {label}: {', '.join(images)}")
        for size in SIZES:
            for sigma in SIGMAS:
                g = gains(images, size, sigma)
                cells = "   ".join(f"{r}: {np.mean(v):+6.2f} / {np.min(v):+6.2f}" for r, v in g.items())
                lines.append(f"{size!s:>11}  sigma {sigma:.3f}   {cells}")
                print(lines[-1], flush=True)
    if args.record:
        with open(args.record, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
