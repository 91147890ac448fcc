"""Edge-preserving denoising with Hessian/structure-guided anisotropic smoothing.

``torch_ifd.anisotropic_smooth`` estimates the noise level, reads the local orientation and
eccentricity of the image from the structure tensor, and applies — with IFD, ``24`` lookups per
pixel — an anisotropic Gaussian that is long along edges and thin across them, blended back to
the input in textured regions and widened in flat ones. The top row compares it with total
variation (``skimage.restoration.denoise_tv_chambolle``) on a crop of scikit-image's ``astronaut``
with noise sigma 0.1; the bottom row shows the guidance: filter orientation (hue), aspect ratio
(along / across width) and the smoothing weight. Run ``python examples/plot_denoise.py``.
"""
import math
import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import hsv_to_rgb  # noqa: E402
from skimage import data  # noqa: E402
from skimage.restoration import denoise_tv_chambolle  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_ifd as ifd  # noqa: E402
from torch_ifd.smoothing import estimate_noise_sigma, smoothing_guidance  # noqa: E402

GALLERY = Path(__file__).resolve().parents[1] / "docs" / "_static" / "gallery"


def psnr(a, b):
    return 10 * math.log10(1.0 / float(np.mean((np.clip(a, 0, 1) - b) ** 2)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(GALLERY), help="output folder (default: docs/_static/gallery)")
    OUT = Path(ap.parse_args().out)
    OUT.mkdir(parents=True, exist_ok=True)
    clean = data.astronaut()[30:286, 100:356].astype(np.float32) / 255.0
    rng = np.random.default_rng(0)
    noisy = np.clip(clean + 0.1 * rng.standard_normal(clean.shape), 0, 1).astype(np.float32)
    x = torch.from_numpy(noisy.transpose(2, 0, 1).copy())[None]
    with torch.no_grad():
        ours = ifd.anisotropic_smooth(x)[0].numpy().transpose(1, 2, 0)
        sigma = estimate_noise_sigma(x)
        angle, aspect, weight = smoothing_guidance(x, sigma)
    tv = denoise_tv_chambolle(noisy, weight=0.8 * float(sigma[0]), channel_axis=-1)

    fig, ax = plt.subplots(2, 4, figsize=(13, 6.8))
    panels = [(noisy, f"noisy ({psnr(noisy, clean):.2f} dB)"), (ours, f"ours, IFD ({psnr(ours, clean):.2f} dB)"),
              (tv, f"TV-Chambolle ({psnr(tv, clean):.2f} dB)"), (clean, "clean")]
    for a, (im, title) in zip(ax[0], panels):
        a.imshow(np.clip(im, 0, 1))
        a.set_title(title)
    hue = ((angle[0, 0].numpy() % math.pi) / math.pi)
    sat = np.clip((aspect[0, 0].numpy() - 1) / 3, 0, 1)
    ax[1, 0].imshow(hsv_to_rgb(np.stack([hue, sat, np.ones_like(hue)], -1)))
    ax[1, 0].set_title("orientation (hue), anisotropy", fontsize=10)
    im = ax[1, 1].imshow(aspect[0, 0].numpy(), cmap="magma", vmin=1, vmax=6.67)
    ax[1, 1].set_title("aspect ratio along / across")
    fig.colorbar(im, ax=ax[1, 1], fraction=0.046)
    im = ax[1, 2].imshow(weight[0, 0].numpy(), cmap="gray", vmin=0, vmax=1)
    ax[1, 2].set_title("smoothing weight (texture -> 0)")
    fig.colorbar(im, ax=ax[1, 2], fraction=0.046)
    ax[1, 3].imshow(np.clip(np.abs(ours - clean) * 5, 0, 1))
    ax[1, 3].set_title("|ours - clean| x 5")
    for a in ax.ravel():
        a.set_axis_off()
    fig.tight_layout()
    path = OUT / "plot_denoise.png"
    fig.savefig(path, dpi=60)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
