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
    # the estimated model on a 192 px crop; on a smaller, all-texture crop it mistakes texture for
    # (low-pass) noise, and the white estimate is the one to use there (docs/denoise.rst)
    clean = _astronaut(192).float()
    noisy = _noisy(clean, 0.08)
    given = _psnr(ifd.denoise(noisy, sigma=0.08), clean)
    assert abs(_psnr(ifd.denoise(noisy), clean) - given) < 0.5
    small = _astronaut(80).float()
    noisy = _noisy(small, 0.08)
    assert abs(_psnr(ifd.denoise(noisy, noise="white"), small) - _psnr(ifd.denoise(noisy, sigma=0.08), small)) < 0.5


def test_strength_moves_the_result_the_way_its_name_says():
    clean = _camera(64).float()
    noisy = _noisy(clean, 0.1)
    change = [float((ifd.denoise(noisy, sigma=0.1, strength=s) - noisy).pow(2).mean()) for s in (0.0, 0.5, 1.0, 2.0)]
    assert change[0] == 0.0
    assert change[0] < change[1] < change[2] < change[3]


def test_clean_image_comes_back_almost_untouched():
    # a whole photo (a film scan: the estimate reads its grain, about 3/255 in luma, as noise and
    # smooths it slightly; the RMS change stays under 2/255)
    clean = torch.from_numpy(data.astronaut().astype(np.float32) / 255).permute(2, 0, 1)[None]
    assert _psnr(ifd.denoise(clean), clean) > 42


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


def test_integer_white_noise_estimate_equals_the_floating_one():
    # the integer path converts in blocks of rows; the floating oracle converts the whole image
    from torch_ifd.noise import estimate_noise_sigma

    img = _noisy_uint8(75, 62, 3)
    ref = estimate_noise_sigma(img.to(torch.float32) / 255)
    got = dn.noise_models(img, noise="white")
    assert torch.allclose(torch.tensor([float(m.std[0]) for m in got], dtype=torch.float64), ref.double(), rtol=1e-6)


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
    with pytest.raises(TypeError, match=r"out must be a (tensor|torch\.Tensor), got (numpy\.)?ndarray"):
        ifd.denoise(img, out=np.empty((1, 1, 16, 16)))


def test_out_may_be_the_image_only_when_it_is_one_tile():
    # tiles read a halo around them: in place, a tile would read what its neighbour already wrote
    img = torch.rand(1, 1, 160, 160, generator=torch.Generator().manual_seed(3))
    with pytest.raises(ValueError, match="out shares memory with image, which is denoised in overlapping tiles"):
        ifd.denoise(img, sigma=0.1, tile_size=64, out=img)
    x = img.clone()
    assert ifd.denoise(x, sigma=0.1, tile_size=None, out=x) is x
    assert torch.equal(x, ifd.denoise(img, sigma=0.1, tile_size=None))


# ------------------------------------------------------------------------------------------------
# noise models
# ------------------------------------------------------------------------------------------------
def test_a_constant_image_stays_constant_under_any_given_noise():
    # every patch keeps its DC and the scales only exchange low frequencies: nothing moves a constant
    for value, sigma, strength in ((0.123, 0.2, 1.0), (31 / 255, 0.5, 4.0)):
        const = torch.full((1, 1, 64, 64), value)
        assert float((ifd.denoise(const, sigma=sigma, strength=strength) - value).abs().max()) <= 1e-6
    u8 = torch.full((1, 3, 40, 40), 31, dtype=torch.uint8)
    assert torch.equal(ifd.denoise(u8, sigma=0.5, strength=4.0), u8)


def _correlated_noise(shape, sigma, seed=0):
    # white noise blurred by a 3x3 binomial kernel: strongly low-pass, like demosaicked noise
    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([1.0, 2.0, 1.0])
    k = (k[:, None] * k[None]) / 16
    w = torch.randn(shape[0] * shape[1], 1, shape[2] + 2, shape[3] + 2, generator=g)
    n = torch.nn.functional.conv2d(w, k[None, None]).reshape(shape)
    return sigma * n / n.std()


def test_the_estimated_model_beats_white_noise_on_correlated_noise():
    clean = _astronaut(160).float()
    noisy = clean + _correlated_noise(clean.shape, 0.06)
    auto = _psnr(ifd.denoise(noisy), clean)
    white = _psnr(ifd.denoise(noisy, noise="white"), clean)
    assert auto > white + 0.5, (auto, white)


def test_given_models_sigma_and_white_agree():
    from torch_ifd.noise import NoiseModel, estimate_noise_sigma

    noisy = _noisy(_camera(64).float(), 0.08)
    by_sigma = ifd.denoise(noisy, sigma=0.08)
    assert torch.equal(by_sigma, ifd.denoise(noisy, noise=NoiseModel.white(0.08)))
    assert torch.equal(by_sigma, ifd.denoise(noisy, noise=[NoiseModel.white(0.08)]))
    assert torch.equal(ifd.denoise(noisy, noise="white"), ifd.denoise(noisy, sigma=float(estimate_noise_sigma(noisy))))
    assert torch.equal(ifd.Denoiser(noise=NoiseModel.white(0.08))(noisy), by_sigma)


def test_noise_argument_errors():
    from torch_ifd.noise import NoiseModel

    img = torch.rand(2, 3, 32, 32)
    with pytest.raises(ValueError, match="noise must be one of"):
        ifd.denoise(img, noise="camera")
    with pytest.raises(ValueError, match="noise describes 1 channel"):
        ifd.denoise(img, noise=NoiseModel.white(0.1, channels=1))
    with pytest.raises(TypeError, match="sequence of 2 NoiseModels"):
        ifd.denoise(img, noise=[NoiseModel.white(0.1, channels=3)])
    with pytest.raises(ValueError, match="pilot must be one of"):
        ifd.denoise(img, pilot="nlm")


def test_multiscale_removes_noise_coarser_than_a_patch():
    # a smooth image with strongly correlated noise and its exact model (the DCT variances of the
    # binomial-filtered noise, as in tests/test_noise.py): three scales do better than one
    import scipy.fft
    from torch_ifd import denoising
    from torch_ifd.noise import NoiseModel

    y, x = torch.meshgrid(torch.arange(256.0, dtype=torch.float64), torch.arange(256.0, dtype=torch.float64), indexing="ij")
    clean = (0.5 + 0.2 * torch.sin(x / 40) * torch.cos(y / 50))[None, None]
    h = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]], dtype=torch.float64) / 16
    g = torch.Generator().manual_seed(2)
    noisy = clean + 0.2 * torch.nn.functional.conv2d(torch.randn(1, 1, 258, 258, generator=g, dtype=torch.float64), h[None, None])
    acf = torch.nn.functional.conv2d(torch.nn.functional.pad(h[None, None], (2, 2, 2, 2)), h[None, None])[0, 0]
    idx = torch.arange(64)
    dy, dx = (idx // 8)[:, None] - (idx // 8)[None], (idx % 8)[:, None] - (idx % 8)[None]
    S = torch.where((dy.abs() <= 2) & (dx.abs() <= 2), acf[(dy + 2).clamp(0, 4), (dx + 2).clamp(0, 4)],
                    torch.zeros((), dtype=torch.float64)) * 0.04
    D = torch.from_numpy(scipy.fft.dct(np.eye(8), norm="ortho", axis=0))
    exact = torch.diagonal(torch.kron(D, D) @ S @ torch.kron(D, D).T)
    model = NoiseModel(torch.zeros(1, dtype=torch.float64), exact.mean().view(1, 1), (exact / exact.mean()).view(1, 8, 8))
    one = denoising._multiscale(noisy, denoising.model_pyramid([model], 1), 1.0)
    three = denoising._multiscale(noisy, denoising.model_pyramid([model], 3), 1.0)
    assert _psnr(three, clean) > _psnr(one, clean) + 1.0, (_psnr(three, clean), _psnr(one, clean))


# ------------------------------------------------------------------------------------------------ small images
def _photo_cases():
    """The issue's small images (issue 19): 8 x 8 and 16 x 16 photo crops, and a whole photo decimated
    to 8 x 8 without antialiasing (all texture), each in [0, 1] on the 8-bit grid."""
    cases = {}
    for name, photo in (("astronaut", data.astronaut()), ("hubble", data.hubble_deep_field())):
        x = torch.from_numpy(photo.astype(np.float32) / 255).permute(2, 0, 1)[None]
        H, W = x.shape[-2:]
        for side in (8, 16):
            cases[f"{name} {side} px"] = x[..., H // 2:H // 2 + side, W // 2:W // 2 + side].contiguous()
        step = min(H, W) // 8
        cases[f"{name} decimated"] = x[..., ::step, ::step][..., :8, :8].contiguous()
    return cases


@pytest.mark.parametrize("sigma", [0.0, 0.005, 0.03, 0.1])
def test_small_images_are_never_made_worse_and_say_so_once(sigma):
    # oracle: the clean image. With noise 0 (the input is the clean 8-bit image) the output must be it;
    # with noise the output is never further from the clean image than the noisy input (issue 19)
    import warnings

    for case, clean in _photo_cases().items():
        g = torch.Generator().manual_seed(3)
        noisy = torch.round((clean + sigma * torch.randn(clean.shape, generator=g)).clamp(0, 1) * 255) / 255
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = ifd.denoise(noisy)
        notes = [w for w in caught if issubclass(w.category, ifd.noise.NoiseNotice)]
        assert len(notes) == 1 and "\n" not in str(notes[0].message), case
        assert "too small" in str(notes[0].message) and "--noise" in str(notes[0].message), case
        if sigma == 0.0:
            assert torch.equal(out, noisy), case
        else:
            assert float(((out - clean) ** 2).mean()) <= float(((noisy - clean) ** 2).mean()), case


def test_small_images_under_16_px_are_left_unchanged_unless_a_level_is_given():
    # the note says the image is left unchanged and how to force a level; a given level denoises
    clean = _astronaut(8).float()
    noisy = _noisy(clean, 0.1)
    with pytest.warns(ifd.noise.NoiseNotice, match="left unchanged; pass --noise SIGMA"):
        assert torch.equal(ifd.denoise(noisy), noisy)
    assert _psnr(ifd.denoise(noisy, sigma=0.1), clean) > _psnr(noisy, clean)


def test_small_images_with_much_noise_keep_a_gain():
    # a 32 px crop at sigma 0.1: the conservative level still denoises (oracle: the clean crop)
    clean = _astronaut(32).float()
    noisy = _noisy(clean, 0.1)
    with pytest.warns(ifd.noise.NoiseNotice, match="conservative level"):
        out = ifd.denoise(noisy)
    assert _psnr(out, clean) > _psnr(noisy, clean) + 3.0
