"""End-to-end accuracy of IFD filtering with fitted decompositions (issue targets, small sizes).

Oracle: exact per-pixel correlation with the analytically transformed filter, float64
(torch_ifd.planar.reference), on interior pixels of skimage.data.camera(), with angle and scale
varying smoothly over the image. The benchmark scripts measure the same at larger sizes.
"""
import math

import numpy as np
import pytest
import skimage.data
import torch

import torch_ifd as ifd
from torch_ifd.planar.reference import anisotropic_gaussian_fn, exact_filter2d, gaussian_derivative_fn

N = 24  # output pixels per side


def setup(reach, y0=180, x0=200):
    img = torch.from_numpy(skimage.data.camera().astype(np.float64) / 255)[None, None]
    crop = img[..., y0 - reach:y0 + N + reach, x0 - reach:x0 + N + reach]
    H, W = crop.shape[-2:]
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    angle = (0.3 + 0.03 * xx - 0.02 * yy)[None, None]
    scale = (1.0 + 0.25 * torch.sin(xx / 13) * torch.cos(yy / 11))[None, None]
    pix = torch.stack(torch.meshgrid(torch.arange(reach, reach + N), torch.arange(reach, reach + N), indexing="xy"), -1).reshape(-1, 2)
    return crop, angle, scale, pix


def psnr_at(out, ref, pix, peak):
    e = out[0, 0][pix[:, 1], pix[:, 0]] - ref[0, 0]
    return 20 * math.log10(peak / float(e.pow(2).mean().sqrt()))


@pytest.mark.parametrize("sigma_u,sigma_v,terms,target", [(12.0, 1.5, 64, 50.0), (24.0, 1.5, 128, 45.0)])
def test_anisotropic_gaussian_per_pixel(sigma_u, sigma_v, terms, target):
    R = int(math.ceil(4 * sigma_u * 1.25)) + 2
    crop, angle, scale, pix = setup(R)
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(sigma_u, sigma_v), terms=terms)
    assert dec.num_terms <= terms
    out = ifd.ifd_filter2d(crop, dec, angle, scale)
    ref = exact_filter2d(crop, anisotropic_gaussian_fn(sigma_u, sigma_v), R, angle, scale, pixels=pix)
    assert psnr_at(out, ref, pix, 1.0) >= target


@pytest.mark.parametrize("order", ["xx", "xy"])
def test_second_derivative_per_pixel(order):
    R = int(math.ceil(4 * 3.0 * 1.25)) + 2
    crop, angle, scale, pix = setup(R)
    dec = ifd.decompose2d(ifd.gaussian_derivative(3.0, 3.0, order=order), terms=64)
    out = ifd.ifd_filter2d(crop, dec, angle, scale)
    ref = exact_filter2d(crop, gaussian_derivative_fn(3.0, 3.0, order), R, angle, scale, pixels=pix)
    assert psnr_at(out, ref, pix, float(ref.max() - ref.min())) >= 40.0


def test_family_with_per_pixel_angle_scale_and_aspect():
    aspects = [1.0, 2.0, 4.0, 8.0]
    kernels = [ifd.anisotropic_gaussian(2.0 * a, 2.0, size=65) for a in aspects]
    fam = ifd.decompose2d_family(kernels, terms=64)
    assert fam.num_terms <= 64 and fam.weights.shape[0] == 4
    R = 42
    crop, angle, scale, pix = setup(R)
    H, W = crop.shape[-2:]
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    param = (1.5 + 1.5 * torch.sin(xx / 9 + yy / 14))[None, None]
    out = ifd.ifd_filter2d(crop, fam, angle, scale, param=param)
    # the family's filter at a fractional index is the linear blend of its neighbours
    p = param[0, 0][pix[:, 1], pix[:, 0]]
    p0 = p.floor().clamp(0, 3).long()
    t = p - p0
    refs = [exact_filter2d(crop, anisotropic_gaussian_fn(2.0 * a, 2.0), R, angle, scale, pixels=pix)[0, 0] for a in aspects]
    refs = torch.stack(refs + [refs[-1]])
    ref = ((1 - t) * refs[p0, torch.arange(p.numel())] + t * refs[(p0 + 1).clamp(max=4), torch.arange(p.numel())])
    assert psnr_at(out, ref[None, None], pix, 1.0) >= 50.0


def test_constant_image_stays_constant_with_fitted_filter():
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(16.0, 2.0), terms=64)
    img = torch.full((1, 1, 40, 40), 0.6, dtype=torch.float64)
    _, angle, scale, _ = setup(8)
    out = ifd.ifd_filter2d(img, dec, angle, scale)
    assert torch.allclose(out, torch.full_like(out, 0.6), atol=1e-9)
