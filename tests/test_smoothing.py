"""Tests for torch_ifd.smoothing: IFD result vs a brute-force per-pixel filter, edges, masks, tiling, errors."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter

from torch_ifd.smoothing import (
    ASPECTS,
    FAMILY_SIGMA,
    AnisotropicSmoothing,
    aspect_to_param,
    base_sigma,
    anisotropic_smooth,
    estimate_noise_sigma,
    smoothing_family,
    smoothing_guidance,
)


def _noisy_step(H=40, W=40, sigma=0.08, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    clean = (0.25 + 0.5 * (x + 0.4 * y > 0.6 * W)).to(dtype)[None, None]
    noisy = clean + sigma * torch.randn(clean.shape, generator=g, dtype=dtype)
    return clean, noisy


def _psnr(a, b):
    return float(10 * torch.log10(1 / ((a - b) ** 2).mean()))


def _brute_force(image, angle, aspect, sigma_along, weight):
    """Float64 per-pixel anisotropic Gaussian (unit sum on its window), blended by ``weight``."""
    img = image.double()
    B, C, H, W = img.shape
    R = int(math.ceil(4 * sigma_along))
    pad = F.pad(img, (R, R, R, R), mode="reflect")
    c, s = torch.cos(angle.double()), torch.sin(angle.double())
    su = sigma_along
    sv = sigma_along / aspect.double()
    num = torch.zeros_like(img)
    den = torch.zeros_like(img[:, :1])
    for dy in range(-R, R + 1):
        for dx in range(-R, R + 1):
            u = c * dx + s * dy
            v = -s * dx + c * dy
            w = torch.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2))
            num += w * pad[..., R + dy : R + dy + H, R + dx : R + dx + W]
            den += w
    return img + weight.double() * (num / den - img)


def test_family_is_packaged_and_fits():
    fam = smoothing_family()
    assert fam.is_family and fam.num_members == len(ASPECTS) and fam.num_terms == 24
    assert float(torch.as_tensor(fam.kernel_error).max()) < 0.1


def test_matches_brute_force_per_pixel_filter():
    # the IFD path against the exact per-pixel filter it approximates (same guidance maps)
    clean, noisy = _noisy_step(36, 36, seed=1)
    noise = torch.tensor([0.08])
    angle, aspect, weight = smoothing_guidance(noisy, noise)
    # the exact reference at the family's interpolated aspect: snap params to members to compare kernels
    p = aspect_to_param(aspect).round()
    aspect_snapped = torch.tensor(ASPECTS)[p.long()]
    sigma_along = float(base_sigma(noise)[0])
    ref = _brute_force(noisy, angle, aspect_snapped, sigma_along, weight)
    from torch_ifd.smoothing import family_filter

    layer = family_filter(24, torch.float64, "cpu")
    ifd = layer(noisy.double(), angle=angle.double(), scale=sigma_along / FAMILY_SIGMA, param=p.double())
    ifd = noisy.double() + weight.double() * (ifd - noisy.double())
    change = (ref - noisy.double()).norm()
    rel = float((ifd - ref).norm() / change)
    assert rel < 0.12, rel
    # and the public function reproduces the same computation (fractional params -> a little more error)
    out = anisotropic_smooth(noisy.double(), noise_sigma=0.08)
    assert float((out - ref).norm() / change) < 0.2


def test_constant_image_stays_constant():
    img = torch.full((1, 3, 32, 32), 0.4)
    out = anisotropic_smooth(img, noise_sigma=0.05)
    assert torch.allclose(out, img, atol=1e-5)


def test_strength_zero_is_isotropic_gaussian():
    _, noisy = _noisy_step(48, 48, seed=2, dtype=torch.float64)
    out = anisotropic_smooth(noisy, noise_sigma=0.05, strength=0.0)
    ref = gaussian_filter(noisy[0, 0].numpy(), sigma=float(base_sigma(torch.tensor(0.05))), mode="mirror", truncate=4)
    inner = (slice(8, -8), slice(8, -8))
    err = np.abs(out[0, 0].numpy()[inner] - ref[inner]).max()
    assert err < 0.02, err  # vs noise of 0.08 and a smoothing change of ~0.07


def test_preserves_edges_better_than_gaussian_blur():
    clean, noisy = _noisy_step(64, 64, sigma=0.1, seed=3)
    ours = anisotropic_smooth(noisy, noise_sigma=0.1)
    iso = anisotropic_smooth(noisy, noise_sigma=0.1, strength=0.0)
    assert _psnr(ours, clean) > _psnr(iso, clean) + 2.0
    assert _psnr(ours, clean) > _psnr(noisy, clean) + 6.0
    # the paper's variant: guidance from the IFD Hessian
    hess = anisotropic_smooth(noisy, noise_sigma=0.1, guidance="hessian")
    assert _psnr(hess, clean) > _psnr(iso, clean) + 1.0


def test_guidance_orientation_follows_structures():
    y, x = torch.meshgrid(torch.arange(40.0), torch.arange(40.0), indexing="ij")
    stripes = torch.sin(x / 2.0)[None, None]  # vertical stripes: structure runs along y
    for guidance in ("structure", "hessian"):
        angle, aspect, weight = smoothing_guidance(stripes, torch.tensor([0.01]), guidance=guidance)
        a = angle[0, 0, 10:30, 10:30]
        # direction along the stripes is +-y: cos(angle) ~ 0
        ridge = aspect[0, 0, 10:30, 10:30] > 2
        assert ridge.float().mean() > 0.5, guidance
        assert float(torch.cos(a[ridge]).abs().max()) < 0.05, guidance
        assert float(weight.max()) <= 1.0 and float(weight.min()) > 0


def test_colour_shares_guidance_and_batches():
    _, noisy = _noisy_step(32, 32, seed=4)
    gray = anisotropic_smooth(noisy, noise_sigma=0.08)
    rgb = anisotropic_smooth(noisy.expand(1, 3, 32, 32).contiguous(), noise_sigma=0.08)
    # with identical channels the summed colour structure tensor is 3x the gray one and the noise
    # normalisation is 3x too, so every channel equals the gray result
    assert torch.allclose(rgb, gray.expand_as(rgb), atol=1e-5)
    _, other = _noisy_step(32, 32, seed=5)
    both = anisotropic_smooth(torch.cat([noisy, other]), noise_sigma=0.08)
    assert torch.allclose(both[:1], gray, atol=1e-5)
    assert torch.allclose(both[1:], anisotropic_smooth(other, noise_sigma=0.08), atol=1e-5)


def test_module_equals_function():
    _, noisy = _noisy_step(32, 32, seed=6)
    mod = AnisotropicSmoothing(strength=1.5, passes=2, noise_sigma=0.08)
    assert torch.allclose(mod(noisy), anisotropic_smooth(noisy, strength=1.5, passes=2, noise_sigma=0.08))
    assert "strength=1.5" in repr(mod)


def test_mask_brush():
    _, noisy = _noisy_step(32, 32, seed=7)
    zeros = torch.zeros(1, 1, 32, 32)
    assert torch.equal(anisotropic_smooth(noisy, mask=zeros, noise_sigma=0.08), noisy)
    ones = torch.ones(1, 1, 32, 32)
    full = anisotropic_smooth(noisy, mask=ones, noise_sigma=0.08)
    plain = anisotropic_smooth(noisy, noise_sigma=0.08)
    # a mask of ones is a scale map of ones: the per-pixel-scale path gives the plain result
    assert float((full - plain).abs().max()) < 0.02
    half = torch.zeros(1, 1, 32, 32)
    half[..., :, 16:] = 1.0
    out = anisotropic_smooth(noisy, mask=half, noise_sigma=0.08)
    assert torch.equal(out[..., :16], noisy[..., :16])
    assert float((out[..., 20:] - noisy[..., 20:]).abs().mean()) > 0.02


def test_scale_map_and_passes():
    clean, noisy = _noisy_step(40, 40, seed=8)
    small = anisotropic_smooth(noisy, scale=0.5, noise_sigma=0.08)
    big = anisotropic_smooth(noisy, scale=1.5, noise_sigma=0.08)
    tv = lambda t: float((t[..., 1:, :] - t[..., :-1, :]).abs().mean() + (t[..., 1:] - t[..., :-1]).abs().mean())
    assert tv(big) < tv(small) < tv(noisy)
    scale_map = torch.full((1, 1, 40, 40), 1.5)
    assert float((anisotropic_smooth(noisy, scale=scale_map, noise_sigma=0.08) - big).abs().max()) < 0.02
    assert tv(anisotropic_smooth(noisy, passes=2, noise_sigma=0.08)) < tv(anisotropic_smooth(noisy, noise_sigma=0.08))


def test_tiling_matches_whole_image():
    _, noisy = _noisy_step(64, 56, seed=9)
    whole = anisotropic_smooth(noisy, noise_sigma=0.08, tile_size=None)
    tiled = anisotropic_smooth(noisy, noise_sigma=0.08, tile_size=32)
    assert torch.allclose(whole, tiled, atol=1e-5)


def test_estimate_noise_sigma():
    y, x = torch.meshgrid(torch.arange(128.0), torch.arange(128.0), indexing="ij")
    smooth = 0.5 + 0.3 * torch.sin(x / 15) * torch.cos(y / 20)
    g = torch.Generator().manual_seed(0)
    for sigma in (0.02, 0.05, 0.1):
        noisy = (smooth + sigma * torch.randn(128, 128, generator=g))[None, None].expand(2, 3, 128, 128)
        est = estimate_noise_sigma(noisy)
        assert est.shape == (2,) and abs(float(est[0]) / sigma - 1) < 0.1


def test_gradients_flow():
    _, noisy = _noisy_step(16, 16, seed=10, dtype=torch.float64)
    noisy.requires_grad_(True)
    anisotropic_smooth(noisy, noise_sigma=0.08).sum().backward()
    assert noisy.grad is not None and torch.isfinite(noisy.grad).all() and float(noisy.grad.abs().sum()) > 0


def test_errors():
    img = torch.rand(1, 1, 16, 16)
    with pytest.raises(TypeError, match="image"):
        anisotropic_smooth(np.zeros((1, 1, 16, 16)))
    with pytest.raises(ValueError, match="finite"):
        anisotropic_smooth(torch.full((1, 1, 8, 8), float("nan")))
    with pytest.raises(ValueError, match="scale"):
        anisotropic_smooth(img, scale=0.0)
    with pytest.raises(ValueError, match="scale"):
        anisotropic_smooth(img, scale=torch.ones(1, 1, 8, 8))
    with pytest.raises(ValueError, match="strength"):
        anisotropic_smooth(img, strength=-1.0)
    with pytest.raises(ValueError, match="passes"):
        anisotropic_smooth(img, passes=0)
    with pytest.raises(ValueError, match="guidance"):
        anisotropic_smooth(img, guidance="sobel")
    with pytest.raises(ValueError, match="mask values"):
        anisotropic_smooth(img, mask=torch.full((1, 1, 16, 16), 2.0))
    with pytest.raises(ValueError, match="mask"):
        anisotropic_smooth(img, mask=torch.ones(1, 1, 4, 4))
    with pytest.raises(TypeError, match="mask"):
        anisotropic_smooth(img, mask=0.5)
    with pytest.raises(ValueError, match="noise_sigma"):
        anisotropic_smooth(img, noise_sigma=0.0)
    with pytest.raises(ValueError, match="noise_sigma"):
        anisotropic_smooth(img, noise_sigma=torch.ones(3))
    with pytest.raises(ValueError, match="tile_size"):
        anisotropic_smooth(img, tile_size=4)
    with pytest.raises(ValueError, match="2x2"):
        estimate_noise_sigma(torch.rand(1, 1, 1, 8))
    with pytest.raises(ValueError, match="guidance"):
        AnisotropicSmoothing(guidance="x")


def test_guidance_is_validated():
    # before: smoothing_guidance(guidance="sobel") silently ran the Hessian branch
    with pytest.raises(ValueError, match="guidance must be one of"):
        smoothing_guidance(torch.rand(1, 1, 16, 16), torch.tensor([0.05]), guidance="sobel")
