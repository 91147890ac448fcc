"""Tests of torch_ifd.camera, the simulated camera pipeline, against independent oracles.

Oracles: sample moments of the raw noise against ``a x + b`` (sampling error from the Gaussian
approximation of the sample variance), colour-science's sRGB curves, constant images (every
linear demosaicker reproduces a constant), Pillow's own JPEG round trip, and the opponent
projection written out with the explicit matrix in numpy.
"""
import io

import colour  # colour-science, installed with colour-demosaicing
import numpy as np
import pytest
import torch
from PIL import Image

from torch_ifd import camera


def gradient_image(h=40, w=52):
    """A smooth colour image in (0, 1): no clipping, every value distinct."""
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    return np.stack([0.2 + 0.6 * x, 0.3 + 0.4 * y, 0.5 + 0.3 * np.sin(3 * x + 2 * y)], -1)


# ------------------------------------------------------------------------------ curves, mosaic, noise
def test_srgb_curves_match_colour_science_and_invert_each_other():
    v = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(camera.srgb_to_linear(v), colour.models.eotf_sRGB(v), atol=1e-12)
    np.testing.assert_allclose(camera.linear_to_srgb(v), colour.models.eotf_inverse_sRGB(v), atol=1e-12)
    np.testing.assert_allclose(camera.linear_to_srgb(camera.srgb_to_linear(v)), v, atol=1e-12)


def test_mosaic_takes_red_at_even_even_blue_at_odd_odd_green_elsewhere():
    rgb = np.random.default_rng(0).random((6, 8, 3))
    cfa = camera.mosaic_rggb(rgb)
    for i in range(6):
        for j in range(8):
            channel = 0 if (i % 2, j % 2) == (0, 0) else 2 if (i % 2, j % 2) == (1, 1) else 1
            assert cfa[i, j] == rgb[i, j, channel]


@pytest.mark.parametrize("a,b", [(2e-3, 8e-6), (1.8e-2, 7.2e-5), (0.0, 1e-4)])
@pytest.mark.parametrize("x", [0.02, 0.2, 0.8])
def test_raw_noise_mean_is_x_and_variance_is_a_x_plus_b_on_a_flat_patch(a, b, x):
    n = 400 * 500
    y = camera.poisson_gaussian_noise(np.full((400, 500), x), a, b, np.random.default_rng(7))
    var = a * x + b
    # sample mean error sd = sqrt(var / n); sample variance error sd ~ var * sqrt(2 / n) (+ a small
    # Poisson excess-kurtosis term); 5 sd bounds
    assert abs(y.mean() - x) < 5 * np.sqrt(var / n)
    assert abs(y.var() - var) < 5 * var * np.sqrt(2 / n + a / (x * n) if a else 2 / n)


def test_raw_noise_is_poisson_counts_times_a_without_read_noise():
    a = 1e-2
    y = camera.poisson_gaussian_noise(np.full((50, 50), 0.3), a, 0.0, np.random.default_rng(1))
    np.testing.assert_allclose(y / a, np.round(y / a), atol=1e-9)  # integer photo-electron counts


def test_no_noise_leaves_the_mosaic_unchanged():
    cfa = np.random.default_rng(0).random((10, 12))
    out = camera.poisson_gaussian_noise(cfa, 0.0, 0.0, np.random.default_rng(0))
    np.testing.assert_array_equal(out, cfa)
    assert out is not cfa


@pytest.mark.parametrize("method", ["malvar", "bilinear"])
@pytest.mark.parametrize("shape", [(16, 16), (15, 21), (2, 2)])
def test_demosaic_of_a_constant_image_is_that_constant_borders_included(method, shape):
    rgb = np.broadcast_to(np.array([0.3, 0.55, 0.8]), shape + (3,))
    out = camera.demosaic_rggb(camera.mosaic_rggb(np.ascontiguousarray(rgb)), method)
    assert out.shape == shape + (3,)
    np.testing.assert_allclose(out, rgb, atol=1e-12)


def test_demosaic_rejects_an_unknown_method_by_name():
    with pytest.raises(ValueError, match="demosaic"):
        camera.demosaic_rggb(np.zeros((4, 4)), "ahd")


# ------------------------------------------------------------------------------ the pipeline
@pytest.mark.parametrize("demosaic", ["malvar", "bilinear"])
@pytest.mark.parametrize("jpeg", [None, 92])
def test_the_pipeline_without_noise_is_the_reference(demosaic, jpeg):
    clean = gradient_image()
    reference, noisy = camera.simulate_camera(clean, iso=(0.0, 0.0), demosaic=demosaic, jpeg_quality=jpeg, seed=3)
    ref2, _ = camera.simulate_camera(clean, iso="high", demosaic=demosaic, jpeg_quality=jpeg, seed=4)
    assert torch.equal(reference, noisy)
    assert torch.equal(reference, ref2)  # the reference does not depend on the noise or the seed


def test_outputs_are_8bit_float_tensors_of_the_input_size():
    reference, noisy = camera.simulate_camera(gradient_image(), iso="mid", seed=0)
    for t in (reference, noisy):
        assert t.shape == (1, 3, 40, 52) and t.dtype == torch.float32
        assert torch.equal(t, (t * 255).round() / 255)
        assert float(t.min()) >= 0 and float(t.max()) <= 1


def test_a_flat_grey_photo_without_jpeg_comes_back_as_itself():
    # sRGB -> linear -> mosaic -> demosaic (a constant stays) -> sRGB -> 8 bits: the same 8-bit grey
    for level in (3, 60, 128, 250):
        clean = np.full((12, 14, 3), level, dtype=np.uint8)
        reference, _ = camera.simulate_camera(clean, jpeg_quality=None)
        assert torch.equal(reference, torch.full((1, 3, 12, 14), level / 255.0))


def test_jpeg_is_pillows_420_round_trip_of_the_8bit_pipeline():
    clean = gradient_image()
    ref_png, noisy_png = camera.simulate_camera(clean, iso="mid", jpeg_quality=None, seed=5)
    for quality in (80, 92):
        ref_jpg, noisy_jpg = camera.simulate_camera(clean, iso="mid", jpeg_quality=quality, seed=5)
        for png, jpg in ((ref_png, ref_jpg), (noisy_png, noisy_jpg)):
            arr = (png[0] * 255).round().byte().permute(1, 2, 0).numpy()
            buffer = io.BytesIO()
            Image.fromarray(arr).save(buffer, format="JPEG", quality=quality, subsampling="4:2:0")
            expected = np.array(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))
            assert torch.equal(jpg, torch.from_numpy(expected).permute(2, 0, 1)[None].float() / 255)
        assert not torch.equal(noisy_png, noisy_jpg)


def test_jpeg_420_removes_chroma_noise_and_more_of_it_at_lower_quality():
    clean = np.full((64, 64, 3), 0.5)
    chroma = []
    for quality in (None, 95, 80, 50):
        ref, noisy = camera.simulate_camera(clean, iso="high", jpeg_quality=quality, seed=2)
        chroma.append(camera.residual_noise_stats(noisy, ref)[1:].tolist())
    for channel in range(2):
        levels = [c[channel] for c in chroma]
        assert levels == sorted(levels, reverse=True)
        assert levels[1] < 0.8 * levels[0]  # half the chroma resolution: most of its noise is gone


def test_camera_noise_grows_with_the_iso_preset():
    clean = np.full((64, 64, 3), 0.5)
    stds = [float(camera.residual_noise_stats(*camera.simulate_camera(clean, iso=iso, jpeg_quality=None)[::-1])[0])
            for iso in ("low", "mid", "high")]
    assert stds[0] < stds[1] < stds[2]


def test_white_control_has_the_requested_standard_deviation():
    clean = np.full((200, 200, 3), 0.5)
    for iso, sigma in (("mid", camera.WHITE_SIGMA["mid"]), (0.03, 0.03)):
        ref, noisy = camera.simulate_camera(clean, iso=iso, noise="white", jpeg_quality=None, seed=9)
        # rounding to 8 bits adds (1/255)^2 / 12 of variance; sampling error of 3*40000 values ~ 0.5 %
        expected = np.sqrt(sigma**2 + 1 / (12 * 255**2))
        np.testing.assert_allclose(camera.residual_noise_stats(noisy, ref).numpy(), expected, rtol=0.03)


def test_same_seed_same_noise_other_seed_other_noise():
    clean = gradient_image()
    a = camera.simulate_camera(clean, seed=11)[1]
    b = camera.simulate_camera(clean, seed=11)[1]
    c = camera.simulate_camera(clean, seed=12)[1]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_input_kinds_give_the_same_result():
    clean8 = (gradient_image() * 255).round().astype(np.uint8)
    as_float = clean8 / 255.0
    as_tensor = torch.from_numpy(as_float).permute(2, 0, 1)
    results = [camera.simulate_camera(x, iso="low", seed=1)[1] for x in (clean8, as_float, as_tensor, as_tensor[None])]
    for r in results[1:]:
        assert torch.equal(results[0], r)


def test_residual_noise_stats_is_the_opponent_projection_of_the_difference():
    rng = np.random.default_rng(0)
    ref = rng.random((30, 40, 3))
    noisy = ref + rng.normal(0, [0.05, 0.02, 0.1], size=ref.shape)
    M = np.array([[1, 1, 1], [1, 0, -1], [1, -2, 1]]) / np.sqrt([[3], [2], [6]])
    expected = (noisy - ref).reshape(-1, 3) @ M.T
    got = camera.residual_noise_stats(torch.from_numpy(noisy).permute(2, 0, 1), torch.from_numpy(ref).permute(2, 0, 1))
    np.testing.assert_allclose(got.numpy(), expected.std(axis=0), rtol=1e-12)
    np.testing.assert_allclose(camera.residual_noise_stats(noisy, ref).numpy(), expected.std(axis=0), rtol=1e-12)


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("kwargs,name", [
    (dict(iso="ultra"), "iso"),
    (dict(iso=(-1e-3, 0.0)), "iso"),
    (dict(iso=(1e-3,)), "iso"),
    (dict(iso=(float("nan"), 0.0)), "iso"),
    (dict(iso=0.1), "iso"),                       # a float is a white-noise sigma only
    (dict(iso=(1e-3, 0.0), noise="white"), "iso"),
    (dict(iso=-0.1, noise="white"), "iso"),
    (dict(demosaic="ahd"), "demosaic"),
    (dict(demosaic=None), "demosaic"),
    (dict(jpeg_quality=0), "jpeg_quality"),
    (dict(jpeg_quality=101), "jpeg_quality"),
    (dict(noise="pink"), "noise"),
    (dict(seed=-1), "seed"),
])
def test_bad_arguments_raise_value_errors_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        camera.simulate_camera(gradient_image(8, 8), **kwargs)


@pytest.mark.parametrize("kwargs,name", [(dict(jpeg_quality=92.5), "jpeg_quality"), (dict(seed=1.0), "seed")])
def test_non_integer_arguments_raise_type_errors_naming_them(kwargs, name):
    with pytest.raises(TypeError, match=name):
        camera.simulate_camera(gradient_image(8, 8), **kwargs)


@pytest.mark.parametrize("image,error", [
    (np.zeros((8, 8)), ValueError),                     # no channel axis
    (np.zeros((8, 8, 4)), ValueError),                  # RGBA
    (np.zeros((1, 8, 3)), ValueError),                  # smaller than one RGGB cell
    (np.full((8, 8, 3), 1.5), ValueError),              # out of [0, 1]
    (np.full((8, 8, 3), np.nan), ValueError),
    (np.zeros((8, 8, 3), dtype=np.int32), TypeError),
    (torch.zeros(1, 1, 8, 8), ValueError),
    (torch.zeros(3, 8, 8, dtype=torch.uint8), TypeError),
    ([[0.5]], TypeError),
])
def test_bad_images_raise_naming_clean_srgb(image, error):
    with pytest.raises(error, match="clean_srgb"):
        camera.simulate_camera(image)


def test_residual_noise_stats_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="same shape"):
        camera.residual_noise_stats(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 9))
    with pytest.raises(ValueError, match="noisy"):
        camera.residual_noise_stats(torch.zeros(1, 1, 8, 8), torch.zeros(1, 1, 8, 8))
