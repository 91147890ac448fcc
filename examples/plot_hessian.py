"""Hessians two ways: exact Gaussian derivatives and IFD at a per-pixel scale.

``torch_ifd.hessian`` applies separable Gaussian-derivative filters (with kornia) at one scale;
``torch_ifd.ifd_hessian`` follows the paper (Section 5.1): the ``xx`` and ``xy`` second-derivative
filters are decomposed once, ``yy`` is the ``xx`` filter rotated by 90 degrees, and the scale may
change at every pixel for the same cost. Top: ``xx``, ``xy``, ``yy`` of scikit-image's ``camera``
at sigma = 3 px by both estimators and their relative error as the number of IFD terms grows.
Bottom: the ridge measure ``sigma^2 |lambda_max|`` with a scale map growing from 1.5 px (left) to
6 px (right), which no single-scale filter can produce. Run ``python examples/plot_hessian.py``.
"""
import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from skimage import data  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_ifd as ifd  # noqa: E402
from torch_ifd.derivatives import eigen2x2  # noqa: E402

GALLERY = Path(__file__).resolve().parents[1] / "docs" / "_static" / "gallery"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(GALLERY), help="output folder (default: docs/_static/gallery)")
    OUT = Path(ap.parse_args().out)
    OUT.mkdir(parents=True, exist_ok=True)
    img = torch.from_numpy(data.camera()[64:320, 128:384].astype(np.float64) / 255.0)[None, None]
    with torch.no_grad():
        exact = ifd.hessian(img, 3.0)
        approx = ifd.ifd_hessian(img, 3.0)
        r = 18
        terms = [16, 32, 64]
        errors = []
        for t in terms:
            h = ifd.ifd_hessian(img, 3.0, terms=t)
            errors.append([float((h[0, 0, c, r:-r, r:-r] - exact[0, 0, c, r:-r, r:-r]).norm()
                                 / exact[0, 0, c, r:-r, r:-r].norm()) for c in range(3)])
        W = img.shape[-1]
        sigma = torch.linspace(1.5, 6.0, W, dtype=torch.float64).expand(1, 1, img.shape[-2], W).contiguous()
        hs = ifd.ifd_hessian(img, sigma)
        l1, l2, _ = eigen2x2(hs[0, 0])
        ridge = sigma[0, 0] ** 2 * torch.maximum(l1.abs(), l2.abs())

    fig, ax = plt.subplots(2, 4, figsize=(14, 7))
    names = ["xx", "xy", "yy"]
    for c in range(3):
        v = float(exact[0, 0, c].abs().max())
        both = np.concatenate([exact[0, 0, c].numpy(), approx[0, 0, c].numpy()], axis=1)
        ax[0, c].imshow(both, cmap="RdBu_r", vmin=-v, vmax=v)
        ax[0, c].set_title(f"H_{names[c]}: exact | IFD (64 terms)", fontsize=9)
        ax[0, c].set_axis_off()
    errors = np.array(errors)
    for c in range(3):
        ax[0, 3].plot(terms, errors[:, c], "o-", label=names[c])
    ax[0, 3].set_xlabel("IFD terms per filter")
    ax[0, 3].set_ylabel("relative L2 error vs exact")
    ax[0, 3].set_title("ifd_hessian vs hessian, sigma = 3")
    ax[0, 3].set_xscale("log", base=2)
    ax[0, 3].legend()
    ax[1, 0].imshow(img[0, 0].numpy(), cmap="gray")
    ax[1, 0].set_title("input")
    ax[1, 1].imshow(sigma[0, 0].numpy(), cmap="viridis")
    ax[1, 1].set_title("per-pixel sigma: 1.5 -> 6 px")
    ax[1, 2].imshow(ridge.numpy(), cmap="magma")
    ax[1, 2].set_title("sigma^2 |lambda_max| (IFD, scale map)")
    for a in ax[1, :3]:
        a.set_axis_off()
    ax[1, 3].set_axis_off()
    fig.tight_layout()
    path = OUT / "plot_hessian.png"
    fig.savefig(path, dpi=64)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
