"""Denoising photos: ``torch_ifd.denoise`` next to NL-means and BM3D, on a face, a flat sky and thin struts.

``torch_ifd.denoise`` estimates a noise model from the photo (level by brightness, spectrum by DCT
frequency, per opponent-colour channel), hard-thresholds and then Wiener-filters sliding 8x8 DCT
patches with it, on three scales. Three crops of scikit-image photographs with white noise sigma
0.1, stored as 8-bit as a user would have them, show the three artifacts a denoiser is judged by:
texture on a face (astronaut), colour blotches on a flat area (the rocket's sky), and thin lines
(the camera tripod). Columns: noisy, ours (blind), NL-means at its best ``h`` (scikit-image,
``fast_mode``, patch 5, distance 6, ``h`` in {0.6, 0.8, 1.0} x sigma chosen with the clean crop),
BM3D (only where the optional ``bm3d`` package is installed; it is never a dependency), clean.
PSNR is over the crop. Camera noise: ``plot_camera_noise.py``. Run ``python examples/plot_denoise.py``.
"""
import argparse
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from skimage import data  # noqa: E402
from skimage.restoration import denoise_nl_means, estimate_sigma  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_ifd as ifd  # noqa: E402

GALLERY = Path(__file__).resolve().parents[1] / "docs" / "_static" / "gallery"
SIGMA = 0.1
#: (image, rows, cols, what the crop shows): a margin of 16 px is denoised with the crop and cut off
CROPS = [("astronaut", (20, 180), (150, 310), "face"),
         ("rocket", (0, 160), (0, 160), "flat sky"),
         ("camera", (250, 410), (300, 460), "thin struts")]
MARGIN = 16


def psnr(a, b):
    return 10 * math.log10(1.0 / float(np.mean((np.clip(a, 0, 1) - b) ** 2)))


def nl_means_best(noisy, clean):
    ax = -1 if noisy.ndim == 3 else None
    s = float(np.mean(estimate_sigma(noisy, channel_axis=ax)))
    outs = [denoise_nl_means(noisy, h=f * s, sigma=s, fast_mode=True, patch_size=5, patch_distance=6, channel_axis=ax)
            for f in (0.6, 0.8, 1.0)]
    return max(outs, key=lambda o: psnr(o, clean))


def bm3d_or_none(noisy):
    try:
        import bm3d
    except ImportError:
        return None
    s = float(np.mean(estimate_sigma(noisy, channel_axis=-1 if noisy.ndim == 3 else None)))
    return bm3d.bm3d_rgb(noisy, s) if noisy.ndim == 3 else bm3d.bm3d(noisy, s)


def panels(name, rows, cols, seed):
    img = getattr(data, name)().astype(np.float64) / 255
    r0, r1 = max(0, rows[0] - MARGIN), rows[1] + MARGIN
    c0, c1 = max(0, cols[0] - MARGIN), cols[1] + MARGIN
    clean = img[r0:r1, c0:c1]
    rng = np.random.default_rng(seed)
    noisy = np.round(np.clip(clean + SIGMA * rng.standard_normal(clean.shape), 0, 1) * 255) / 255
    x = torch.from_numpy(np.atleast_3d(noisy).transpose(2, 0, 1).copy())[None].float()
    with torch.no_grad():
        ours = ifd.denoise(x)[0].double().numpy().transpose(1, 2, 0)
    ours = ours[..., 0] if noisy.ndim == 2 else ours
    out = [("noisy", noisy), ("ours (torch_ifd)", ours), ("NL-means, best h", nl_means_best(noisy, clean))]
    b = bm3d_or_none(noisy)
    if b is not None:
        out.append(("BM3D", b))
    out.append(("clean", clean))
    cut = (slice(rows[0] - r0, rows[1] - r0), slice(cols[0] - c0, cols[1] - c0))
    return [(t, im[cut]) for t, im in out], clean[cut]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(GALLERY), help="output folder (default: docs/_static/gallery)")
    out_dir = Path(ap.parse_args().out)
    out_dir.mkdir(parents=True, exist_ok=True)
    grid = [panels(name, rows, cols, seed) + (what,) for seed, (name, rows, cols, what) in enumerate(CROPS)]
    ncol = len(grid[0][0])
    fig, ax = plt.subplots(len(grid), ncol, figsize=(2.6 * ncol, 2.8 * len(grid)))
    for i, (row, clean, what) in enumerate(grid):
        for j, (title, im) in enumerate(row):
            a = ax[i, j]
            a.imshow(np.clip(im, 0, 1), cmap="gray" if im.ndim == 2 else None, vmin=0, vmax=1)
            label = title if title == "clean" else f"{title}\n{psnr(im, clean):.2f} dB"
            a.set_title(label if i == 0 or title != "clean" else "clean", fontsize=9)
            a.set_xticks([])
            a.set_yticks([])
        ax[i, 0].set_ylabel(what, fontsize=10)
    fig.suptitle(f"white noise sigma = {SIGMA}, 8-bit; PSNR over each crop", fontsize=10)
    fig.tight_layout()
    path = out_dir / "plot_denoise.png"
    fig.savefig(path, dpi=70)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
