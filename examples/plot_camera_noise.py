"""Camera noise: the noise model estimated from one photo against the truth, and crops of a flat sky
and of shadows, noisy / ours (blind) / NL-means at its best ``h`` / the reference.

A scikit-image photo that no constant was tuned on (``rocket``) goes through the simulated camera of
:mod:`torch_ifd.camera` at its middle ISO preset: raw Poisson-Gaussian noise on an RGGB mosaic,
Malvar demosaicking, sRGB, 8 bits, JPEG q92; the reference is the same pipeline without noise.

Top row: the noise standard deviation by brightness per opponent channel (luma, red-blue,
green-magenta) as :func:`torch_ifd.estimate_noise` reads it from the noisy photo (lines) and as it
is in ``noisy - reference`` (dots: pixels binned by the reference's mean RGB); and the noise
spectrum over the 8x8 DCT rings ``i + j`` (estimated, true). Bottom rows: a flat sky crop and the
darkest crop, denoised blind by ``torch_ifd.denoise`` and by scikit-image NL-means (``fast_mode``,
patch 5, distance 6) at its best ``h`` in {0.5, ..., 1.5} x its estimated sigma, chosen with the
reference. PSNR over the crop. Run ``python examples/plot_camera_noise.py``.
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
import torch.nn.functional as F  # noqa: E402
from skimage import data  # noqa: E402
from skimage.restoration import denoise_nl_means, estimate_sigma  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_ifd as ifd  # noqa: E402
from torch_ifd.camera import simulate_camera  # noqa: E402
from torch_ifd.colour import to_opponent  # noqa: E402
from torch_ifd.shrinkage import dct_matrix  # noqa: E402

GALLERY = Path(__file__).resolve().parents[1] / "docs" / "_static" / "gallery"
CROP = 128
CHANNELS = ("luma", "red-blue", "green-magenta")


def psnr(a, b):
    return 10 * math.log10(1.0 / float(((a.clamp(0, 1) - b) ** 2).mean()))


def true_curves(noisy, reference, centres):
    """Residual std per opponent channel in intensity bins around the model's bin centres."""
    res = to_opponent((noisy - reference).double())[0].flatten(1)
    mu = reference.double().mean(dim=1).flatten()
    edges = torch.cat([centres[:1] - 1, (centres[1:] + centres[:-1]) / 2, centres[-1:] + 1])
    out = torch.full((3, len(centres)), float("nan"), dtype=torch.float64)
    for k in range(len(centres)):
        sel = (mu >= edges[k]) & (mu < edges[k + 1])
        if int(sel.sum()) > 500:
            out[:, k] = res[:, sel].std(dim=1)
    return out


def true_spectrum(noisy, reference):
    """Mean square DCT coefficient by ring i + j of the residual's 8x8 blocks, per opponent channel, mean 1."""
    res = to_opponent((noisy - reference).double())[0]
    H, W = (s // 8 * 8 for s in res.shape[-2:])
    blocks = res[:, :H, :W].unfold(1, 8, 8).unfold(2, 8, 8).reshape(3, -1, 8, 8)
    d = dct_matrix(8).double()
    power = (d @ blocks @ d.T).pow(2).mean(dim=1)
    return power / power.mean(dim=(-2, -1), keepdim=True)


def rings(psd):
    ring = torch.arange(8)[:, None] + torch.arange(8)[None]
    return torch.stack([psd[..., ring == r].mean(dim=-1) for r in range(15)], dim=-1)


def nl_means_best(noisy, reference):
    arr, ref = noisy[0].permute(1, 2, 0).double().numpy(), reference[0].permute(1, 2, 0).double().numpy()
    s = float(np.mean(estimate_sigma(arr, channel_axis=-1)))
    outs = [denoise_nl_means(arr, h=f * s, sigma=s, fast_mode=True, patch_size=5, patch_distance=6, channel_axis=-1)
            for f in (0.5, 0.75, 1.0, 1.25, 1.5)]
    best = max(outs, key=lambda o: -float(np.mean((np.clip(o, 0, 1) - ref) ** 2)))
    return torch.from_numpy(best).permute(2, 0, 1)[None].float()


def darkest_crop(reference):
    mean = F.avg_pool2d(reference.mean(dim=1, keepdim=True), CROP, stride=16)[0, 0]
    r, c = divmod(int(mean.argmin()), mean.shape[1])
    return r * 16, c * 16


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(GALLERY), help="folder for camera_noise.png")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    reference, noisy = simulate_camera(data.rocket(), iso="mid", demosaic="malvar", jpeg_quality=92, seed=3)
    model = ifd.estimate_noise(noisy)
    with torch.no_grad():
        ours = ifd.denoise(noisy)
    centres = model.intensity.double()
    truth = true_curves(noisy, reference, centres)
    crops = {"flat sky": (0, 500), "shadows": darkest_crop(reference)}

    fig = plt.figure(figsize=(13, 10.5))
    grid = fig.add_gridspec(3, 4, height_ratios=[1.0, 1.1, 1.1])
    colours = ("k", "tab:red", "tab:green")
    ax = fig.add_subplot(grid[0, :2])
    for c in range(3):
        ax.plot(centres, model.variance[c].sqrt() * 255, "-", color=colours[c], label=f"{CHANNELS[c]}, estimated")
        ax.plot(centres, truth[c] * 255, "o", color=colours[c], label=f"{CHANNELS[c]}, true")
    ax.set_xlabel("intensity (mean RGB)")
    ax.set_ylabel("noise std (of 255)")
    ax.set_title("noise level by brightness")
    ax.legend(fontsize=7, ncol=2)
    ax = fig.add_subplot(grid[0, 2:])
    est, tru = rings(model.psd.double()), rings(true_spectrum(noisy, reference))
    for c in range(3):
        ax.semilogy(range(15), est[c], "-", color=colours[c], label=f"{CHANNELS[c]}, estimated")
        ax.semilogy(range(15), tru[c], "o", color=colours[c], label=f"{CHANNELS[c]}, true")
    ax.set_xlabel("DCT ring i + j")
    ax.set_ylabel("relative noise power")
    ax.set_title("noise spectrum (8x8 DCT)")
    ax.legend(fontsize=7, ncol=2)
    for row, (name, (r, c)) in enumerate(crops.items(), start=1):
        window = (..., slice(r, r + CROP), slice(c, c + CROP))
        nlm = nl_means_best(noisy[window], reference[window])
        panels = [("noisy", noisy[window]), ("ours (blind)", ours[window]), ("NL-means, best h", nlm),
                  ("reference", reference[window])]
        for k, (label, img) in enumerate(panels):
            ax = fig.add_subplot(grid[row, k])
            ax.imshow(img[0].permute(1, 2, 0).clamp(0, 1).numpy(), interpolation="nearest")
            extra = "" if label == "reference" else f", {psnr(img, reference[window]):.2f} dB"
            ax.set_title(f"{name}: {label}{extra}", fontsize=9)
            ax.axis("off")
    fig.suptitle("rocket (held out), simulated camera at the 'mid' ISO preset: Malvar demosaic, sRGB, JPEG q92")
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "camera_noise.png", dpi=80)
    print(f"wrote {out / 'camera_noise.png'}")


if __name__ == "__main__":
    main()
