"""Tests of torch_ifd.denoising: each step against an independent computation, then the whole denoiser."""
import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter
from skimage import data

import torch_ifd as ifd
from torch_ifd import denoising as dn


def _psnr(a, b):
    return 10 * math.log10(1.0 / float(((a - b) ** 2).mean()))


def _camera(size=96):
    return torch.from_numpy(data.camera()[100:100 + size, 200:200 + size].astype(np.float64) / 255)[None, None]


def _astronaut(size=80):
    arr = data.astronaut()[30:30 + size, 180:180 + size].astype(np.float64) / 255
    return torch.from_numpy(arr.transpose(2, 0, 1).copy())[None]


def _noisy(clean, sigma, seed=0):
    g = torch.Generator().manual_seed(seed)
    return clean + sigma * torch.randn(clean.shape, generator=g, dtype=clean.dtype)


# ------------------------------------------------------------------------------------------------ colour
def test_opponent_matrix_is_orthonormal_and_keeps_gray_on_luminance():
    M = dn.opponent_matrix()
    assert torch.allclose(M @ M.T, torch.eye(3, dtype=M.dtype), atol=1e-15)
    gray = torch.full((1, 3, 4, 5), 0.4, dtype=torch.float64)
    opp = dn.to_opponent(gray)
    assert torch.allclose(opp[:, 1:], torch.zeros_like(opp[:, 1:]), atol=1e-15)
    assert torch.allclose(dn.from_opponent(opp), gray, atol=1e-15)


# ------------------------------------------------------------------------------------------------ Wiener
@pytest.mark.parametrize("step", [1, 2, 3])
def test_wiener_with_exact_pilot_and_no_noise_is_the_identity(step):
    # all gains are 1 when sigma -> 0: the sliding orthonormal DCT reconstructs every patch exactly
    y = torch.rand(2, 1, 23, 31, dtype=torch.float64)
    out, div = dn.wiener_dct(y, y, torch.full((2,), 1e-9, dtype=torch.float64), step=step)
    assert torch.allclose(out, y, atol=1e-12)
    assert torch.allclose(div, torch.ones_like(div), atol=1e-9)


@pytest.mark.parametrize("step", [1, 2, 3])
def test_wiener_divergence_equals_the_autograd_jacobian_diagonal(step):
    # at fixed pilot the filter is linear in y; its exact diagonal from autograd is the oracle
    torch.manual_seed(0)
    H = W = 20
    pilot = _camera(H)
    y = pilot + 0.05 * torch.randn_like(pilot)
    sigma = torch.tensor([0.05], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda z: dn.wiener_dct(z, pilot, sigma, step=step)[0], y)
    diag = jac.reshape(H * W, H * W).diagonal().reshape(H, W)
    _, div = dn.wiener_dct(y, pilot, sigma, step=step)
    inner = (slice(7, H - 7), slice(7, W - 7))  # reflections into the border padding are neglected there
    assert torch.allclose(div[0, 0][inner], diag[inner], atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("step", [1, 2, 3, 5])
def test_wiener_kernel_equals_the_torch_path(dtype, step):
    # the fused numba kernel (separable transforms, strip-shared passes, rows in disjoint rounds)
    # against the unfold / (64, 64) matrix / fold path
    g = torch.Generator().manual_seed(step)
    y = torch.rand(3, 1, 29, 41, generator=g, dtype=torch.float64)
    pilot = y + 0.1 * torch.randn(y.shape, generator=g, dtype=torch.float64)
    sigma = torch.tensor([0.02, 0.1, 0.3], dtype=torch.float64)
    ref = dn.wiener_dct(y, pilot, sigma, step=step, backend="torch")
    got = dn.wiener_dct(y.to(dtype), pilot.to(dtype), sigma, step=step, backend="numba")
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for a, b in zip(got, ref):
        assert a.dtype == dtype and a.shape == b.shape
        assert float((a.double() - b).abs().max()) < tol
    with pytest.raises(ValueError, match="gradient"):
        dn.wiener_dct(y.requires_grad_(), pilot, sigma, backend="numba")
    with pytest.raises(ValueError, match="8 x 8 patches"):
        dn.wiener_dct(y.detach(), pilot, sigma, patch=4, backend="numba")


def test_wiener_shrinks_noise_toward_the_pilot():
    clean = _camera(64)
    noisy = _noisy(clean, 0.1)
    out, _ = dn.wiener_dct(noisy, clean, torch.tensor([0.1], dtype=torch.float64))
    assert _psnr(out, clean) > _psnr(noisy, clean) + 8


# ------------------------------------------------------------------------------------------------ pilot
def test_pilot_applies_one_linear_filter_to_image_and_probe():
    clean = _camera(48).float()
    noisy = _noisy(clean, 0.08)
    sigma = torch.tensor([0.08])
    probe = (torch.randint(0, 2, noisy.shape, generator=torch.Generator().manual_seed(1)) * 2 - 1).float()
    pilot, fp = dn.steered_pilot(noisy, sigma, probe)
    _, f_noisy = dn.steered_pilot(noisy, sigma, noisy)  # the image itself as the probe: F y = pilot
    _, f_mix = dn.steered_pilot(noisy, sigma, 2 * probe - 0.5 * noisy)  # linearity at fixed guidance
    assert torch.allclose(f_noisy, pilot, atol=1e-6)
    assert torch.allclose(f_mix, 2 * fp - 0.5 * pilot, atol=1e-5)
    assert _psnr(pilot, clean) > _psnr(noisy, clean) + 5


def test_pilot_keeps_a_constant_image_constant():
    const = torch.full((1, 1, 40, 40), 0.3)
    pilot, _ = dn.steered_pilot(const, torch.tensor([0.05]), torch.zeros_like(const))
    assert torch.allclose(pilot, const, atol=1e-5)


# ------------------------------------------------------------------------------------------------ SURE
def test_sure_blend_with_a_global_window_minimises_sure_over_alpha():
    # window=None makes alpha one number: it must be the minimiser of the SURE of alpha*a + (1-alpha)*b,
    # found here by brute-force search over alpha
    torch.manual_seed(2)
    clean = _camera(40)
    sigma = 0.1
    y = _noisy(clean, sigma)
    a = torch.from_numpy(gaussian_filter(y[0, 0].numpy(), 1.0, mode="reflect"))[None, None]
    b = y.clone()
    div_a = torch.full_like(y, float(gaussian_filter(np.pad([[1.0]], 20), 1.0, mode="constant")[20, 20]))
    div_b = torch.ones_like(y)
    out = dn.sure_blend(y, a, div_a, b, div_b, torch.tensor([sigma], dtype=torch.float64), window=None)
    alphas = torch.linspace(0, 1, 2001, dtype=torch.float64)
    sure = [float(((t * a + (1 - t) * b - y) ** 2).mean() + 2 * sigma**2 * (t * div_a + (1 - t) * div_b).mean())
            for t in alphas]
    best = float(alphas[int(np.argmin(sure))])
    alpha = float(((out - b) / (a - b))[0, 0, 10, 10])
    assert abs(alpha - best) < 1e-3


def test_sure_blend_prefers_the_better_estimate_locally():
    clean = _camera(64)
    sigma = torch.tensor([0.1], dtype=torch.float64)
    y = _noisy(clean, 0.1)
    good = clean.clone()
    out = dn.sure_blend(y, good, torch.zeros_like(y), y, torch.ones_like(y), sigma)
    assert _psnr(out, clean) > _psnr(y, clean) + 15


# ------------------------------------------------------------------------------------------------ denoise
@pytest.mark.parametrize("make", [_camera, _astronaut])
def test_denoise_beats_the_best_gaussian_blur(make):
    clean = make().float()
    noisy = _noisy(clean, 0.1)
    out = ifd.denoise(noisy)
    best_blur = max(
        _psnr(torch.from_numpy(np.stack([gaussian_filter(noisy[0, c].numpy(), s, mode="mirror") for c in range(noisy.shape[1])]))[None], clean)
        for s in (0.5, 0.7, 1.0, 1.4, 2.0))
    assert _psnr(out, clean) > best_blur + 0.5
    assert out.shape == noisy.shape and out.dtype == noisy.dtype


def test_denoise_estimates_sigma_close_to_given_sigma_result():
    clean = _astronaut().float()
    noisy = _noisy(clean, 0.08)
    est = _psnr(ifd.denoise(noisy), clean)
    given = _psnr(ifd.denoise(noisy, sigma=0.08), clean)
    assert abs(est - given) < 0.5


def test_strength_moves_the_result_the_way_its_name_says():
    clean = _camera(64).float()
    noisy = _noisy(clean, 0.1)
    change = [float((ifd.denoise(noisy, sigma=0.1, strength=s) - noisy).pow(2).mean()) for s in (0.0, 0.5, 1.0, 2.0)]
    assert change[0] == 0.0
    assert change[0] < change[1] < change[2] < change[3]


def test_clean_image_comes_back_almost_untouched():
    # a whole photo: on a small textured crop the noise estimate mistakes texture for noise
    clean = torch.from_numpy(data.astronaut().astype(np.float32) / 255).permute(2, 0, 1)[None]
    assert _psnr(ifd.denoise(clean), clean) > 45


def test_tiling_gives_the_untiled_result():
    noisy = _noisy(_astronaut(150).float(), 0.1)
    whole = ifd.denoise(noisy, tile_size=None)
    tiled = ifd.denoise(noisy, tile_size=64)
    assert (whole - tiled).abs().max() < 1e-4


def test_module_equals_function_and_batches_are_independent():
    a = _noisy(_camera(48).float(), 0.05)
    b = _noisy(_camera(48).float().flip(-1), 0.1, seed=3)
    batch = ifd.Denoiser(sigma=None)(torch.cat([a, b]))
    assert torch.allclose(batch[:1], ifd.denoise(a), atol=1e-5)
    assert torch.allclose(batch[1:], ifd.denoise(b), atol=1e-5)


def test_denoise_is_differentiable_with_respect_to_the_image():
    x = _noisy(_camera(24), 0.1).requires_grad_(True)
    out = ifd.denoise(x, sigma=0.1)
    out.square().sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().sum()) > 0


@pytest.mark.parametrize("kwargs, exc, words", [
    (dict(strength=5.0), ValueError, ["strength", "<= 4"]),
    (dict(strength=-1.0), ValueError, ["strength", ">= 0"]),
    (dict(sigma=-0.1), ValueError, ["sigma", ">= 0"]),
    (dict(sigma=torch.tensor([0.1, 0.2, 0.3])), ValueError, ["sigma", "(1,)"]),
    (dict(tile_size=8), ValueError, ["tile_size", ">= 64"]),
])
def test_bad_arguments_are_clear_errors(kwargs, exc, words):
    with pytest.raises(exc) as e:
        ifd.denoise(torch.rand(1, 1, 16, 16), **kwargs)
    assert all(w in str(e.value) for w in words), str(e.value)


def test_bad_images_are_clear_errors():
    with pytest.raises(TypeError, match="image"):
        ifd.denoise(np.zeros((1, 1, 8, 8)))
    with pytest.raises(TypeError, match="uint8"):
        ifd.denoise(torch.zeros(1, 1, 8, 8, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        ifd.denoise(torch.zeros(8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match="finite"):
        ifd.denoise(torch.full((1, 1, 8, 8), float("nan")))


# ------------------------------------------------------------------------------------------------
# integer images, out=, the hashed probe
# ------------------------------------------------------------------------------------------------
def _noisy_uint8(H, W, C, seed=0):
    gen = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
    clean = torch.stack([0.5 + 0.3 * torch.sin(6 * xx + c) * torch.cos(4 * yy) for c in range(C)])[None]
    noisy = clean + 0.08 * torch.randn(clean.shape, generator=gen)
    return (noisy.clamp(0, 1) * 255).round().to(torch.uint8)


def _quantised(x, top=255.0, dtype=torch.uint8):
    # the oracle: io.write_image's rounding of a floating result
    return (x.to(torch.float64).clamp(0, 1) * top).round().to(dtype)


def test_rademacher_probe_is_a_function_of_the_coordinates():
    from torch_ifd.denoising import rademacher_probe

    full = rademacher_probe(3, 3, (0, 96), (0, 80))
    assert full.shape == (3, 1, 96, 80) and bool((full.abs() == 1).all())
    assert abs(float(full.mean())) < 0.02  # balanced
    # windows are cut from the same pattern, channels and seeds differ
    assert torch.equal(rademacher_probe(3, 3, (37, 90), (5, 61)), full[..., 37:90, 5:61])
    assert float((full[0] == full[1]).float().mean()) < 0.55
    assert float((rademacher_probe(4, 3, (0, 96), (0, 80)) == full).float().mean()) < 0.55
    # no visible structure: neighbouring pixels are uncorrelated
    assert abs(float((full[..., 1:, :] * full[..., :-1, :]).mean())) < 0.03
    assert abs(float((full[..., :, 1:] * full[..., :, :-1]).mean())) < 0.03


def test_integer_noise_estimate_equals_the_floating_one():
    from torch_ifd.denoising import _noise_level_blocks
    from torch_ifd.smoothing import estimate_noise_sigma

    img = _noisy_uint8(75, 62, 3)
    ref = estimate_noise_sigma(img.to(torch.float32) / 255)
    assert torch.equal(_noise_level_blocks(img, 255.0, rows=7), ref)  # several blocks, odd sizes


@pytest.mark.parametrize("C", [1, 3])
def test_uint8_image_equals_the_floating_result_rounded(C):
    img = _noisy_uint8(150, 170, C, seed=C)
    as_float = img.to(torch.float32) / 255
    for tile in (None, 96):  # untiled, and tiled with the halo crossing tiles
        got = ifd.denoise(img, tile_size=tile)
        assert got.dtype == torch.uint8 and got.shape == img.shape
        assert torch.equal(got, _quantised(ifd.denoise(as_float, tile_size=tile))), tile


def test_uint16_image_and_out_view_with_alpha_left_alone():
    # an (H, W, 4) array as the CLI holds it: colour denoised in place of the output's colour, alpha kept
    rgba = torch.from_numpy(np.random.default_rng(0).integers(0, 65536, (40, 50, 4), dtype=np.uint16))
    out = rgba.clone()
    colour_in = rgba[..., :3].permute(2, 0, 1)[None]
    colour_out = out[..., :3].permute(2, 0, 1)[None]
    got = ifd.denoise(colour_in, sigma=0.1, out=colour_out)
    assert got is colour_out and got.dtype == torch.uint16
    assert torch.equal(out[..., 3], rgba[..., 3])
    ref = _quantised(ifd.denoise(colour_in.to(torch.float32) / 65535, sigma=0.1), 65535.0, torch.uint16)
    assert torch.equal(colour_out, ref)
    # a floating image into an integer output, and strength 0 copies
    f = colour_in.to(torch.float32) / 65535
    o8 = torch.empty(colour_in.shape, dtype=torch.uint8)
    ifd.denoise(f, strength=0, out=o8)
    assert torch.equal(o8, _quantised(f))


def test_out_argument_errors():
    img = torch.rand(1, 1, 16, 16)
    with pytest.raises(ValueError, match=r"out must have the image's shape \(1, 1, 16, 16\)"):
        ifd.denoise(img, out=torch.empty(1, 1, 16, 15))
    with pytest.raises(TypeError, match="out must be a floating, uint8 or uint16"):
        ifd.denoise(img, out=torch.empty(1, 1, 16, 16, dtype=torch.int64))
    with pytest.raises(TypeError, match="out must be a tensor"):
        ifd.denoise(img, out=np.empty((1, 1, 16, 16)))


def test_out_may_be_the_image_only_when_it_is_one_tile():
    # tiles read a halo around them: in place, a tile would read what its neighbour already wrote
    img = torch.rand(1, 1, 160, 160, generator=torch.Generator().manual_seed(3))
    with pytest.raises(ValueError, match="out shares memory with image, which is denoised in overlapping tiles"):
        ifd.denoise(img, sigma=0.1, tile_size=64, out=img)
    x = img.clone()
    assert ifd.denoise(x, sigma=0.1, tile_size=None, out=x) is x
    assert torch.equal(x, ifd.denoise(img, sigma=0.1, tile_size=None))
