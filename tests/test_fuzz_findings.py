"""Inputs found by fuzzing the public API that crashed, hung, blew up memory or returned garbage.

Each test reproduces one finding (issue 10, "Found by a first fuzzing trial", and the failures of
the property-based tests in tests/test_fuzz.py) and checks the fixed behaviour against an
independent oracle (closed forms, finite differences, brute-force supersampling) or a clear error
naming the argument.
"""
import math
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_ifd as ifd
from torch_ifd.derivatives import gaussian_kernels1d

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def gauss_dec():
    return ifd.decompose2d(ifd.anisotropic_gaussian(1.5), terms=8)


def _rand(*shape, dtype=torch.float64, seed=0):
    return torch.rand(*shape, dtype=dtype, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------------------------------------
# memory blow-ups on small inputs
# ------------------------------------------------------------------------------------------------
_PEAK_SCRIPT = textwrap.dedent(
    """
    import resource, sys, time
    import torch, torch_ifd as ifd
    ifd.box(3.0)  # imports done
    def peak():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # MiB
    base = peak()
    t = time.perf_counter()
    for make in (lambda: ifd.disk(200.0), lambda: ifd.disk(300.0), lambda: ifd.motion_line(400.0, angle=0.3)):
        k = make()
        assert abs(float(k.sum()) - 1.0) < 1e-12, float(k.sum())
    print(peak() - base, time.perf_counter() - t)
    """
)


def test_area_kernels_allocate_what_their_output_needs():
    """disk(200) peaked at 4.3 GB and disk(300) at 9.2 GB (K x K x 1024 float64 samples); a 603 x 603
    kernel is 2.9 MB. Now only the outline is supersampled, in bounded chunks."""
    out = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT], capture_output=True, text=True, timeout=600,
                         cwd=ROOT, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr
    grown_mib, seconds = map(float, out.stdout.split())
    assert grown_mib < 300, f"peak RSS grew by {grown_mib:.0f} MiB"


def _brute_coverage(K, inside, n=32):
    """Fraction of each pixel's square inside the shape, by plain supersampling in numpy (the oracle)."""
    r = np.arange(K) - K // 2
    sub = (np.arange(n) + 0.5) / n - 0.5
    x = r[None, :, None, None] + sub[None, None, None, :]
    y = r[:, None, None, None] + sub[None, None, :, None]
    x, y = np.broadcast_arrays(x, y)
    cov = inside(x, y).mean(axis=(-1, -2))
    return cov / cov.sum()


@pytest.mark.parametrize("radius", [0.3, 2.0, 7.3])
def test_disk_equals_brute_force_supersampling(radius):
    K = 2 * math.ceil(radius + 1.0) + 1
    ref = _brute_coverage(K, lambda x, y: x * x + y * y <= radius * radius)
    assert np.abs(ifd.disk(radius).numpy() - ref).max() < 1e-15


@pytest.mark.parametrize("length,angle,thickness", [(9.0, 0.3, 1.0), (14.0, 2.2, 3.5), (0.5, -1.0, 0.2)])
def test_motion_line_equals_brute_force_supersampling(length, angle, thickness):
    k = ifd.motion_line(length, angle=angle, thickness=thickness)
    c, s = math.cos(angle), math.sin(angle)

    def inside(x, y):
        u, v = c * x + s * y, -s * x + c * y
        return (np.abs(u) <= length / 2) & (np.abs(v) <= thickness / 2)

    assert np.abs(k.numpy() - _brute_coverage(k.shape[0], inside)).max() < 1e-15


@pytest.mark.parametrize("make", [lambda: ifd.disk(1e6), lambda: ifd.anisotropic_gaussian(1e9), lambda: ifd.box(1e300),
                                  lambda: ifd.motion_line(1e7), lambda: ifd.gaussian_derivative(1e5, order="x"),
                                  lambda: ifd.anisotropic_gaussian(1.0, size=10**9 + 1)])
def test_kernels_too_large_to_allocate_are_refused_at_once(make):
    t = time.perf_counter()
    with pytest.raises(ValueError, match="largest supported size|size must be <="):
        make()
    assert time.perf_counter() - t < 1.0


def test_per_octave_has_a_sane_upper_bound(gauss_dec):
    """per_octave=10**6 built a scale space of millions of slices (> 60 s); now a ValueError at once."""
    x = _rand(1, 1, 16, 16)
    scale = 0.5 + _rand(1, 1, 16, 16, seed=1)
    t = time.perf_counter()
    for call in (lambda: ifd.ifd_filter2d(x, gauss_dec, scale=scale, per_octave=10**6),
                 lambda: ifd.prefilter_stack(x, gauss_dec, (0.5, 1.5), per_octave=10**6),
                 lambda: ifd.IFDFilter2d(gauss_dec, per_octave=10**6)):
        with pytest.raises(ValueError, match="per_octave must be <= 64"):
            call()
    assert time.perf_counter() - t < 1.0
    # the bound itself works, and numpy integers are ints
    a = ifd.ifd_filter2d(x, gauss_dec, scale=scale, per_octave=np.int64(64))
    b = ifd.ifd_filter2d(x, gauss_dec, scale=scale, per_octave=64)
    assert torch.equal(a, b)


def test_smoothing_an_image_in_huge_units_is_a_clear_error():
    """An image scaled by 1e30 has a noise level of ~1e29 in its units: the noise-adaptive filter
    asked for 1e8-px Gaussians and 17.6 TB. Now a ValueError names the noise level and the way out."""
    x = _rand(1, 1, 32, 32, dtype=torch.float32)
    t = time.perf_counter()
    with pytest.raises(ValueError, match="noise_sigma is in the image's units"):
        ifd.anisotropic_smooth(x.double() * 1e30, tile_size=None)
    with pytest.raises(ValueError, match="would be .* px wide"):
        ifd.anisotropic_smooth(x.double() * 1e30, noise_sigma=5e28)
    # float32 values whose guidance (fourth powers) overflows: named, instead of an internal
    # "angle must be finite"
    with pytest.raises(ValueError, match="image values reach 1e\\+15"):
        ifd.anisotropic_smooth(x * 1e15, noise_sigma=0.05e15, scale=1e-15 ** 0.25)
    assert time.perf_counter() - t < 5.0
    # the way out the message gives: with noise_sigma and scale the smoother is scale-equivariant
    c = 2.0**80
    x64 = x.double()
    ref = ifd.anisotropic_smooth(x64, noise_sigma=0.05)
    out = ifd.anisotropic_smooth(x64 * c, noise_sigma=0.05 * c, scale=c ** -0.25)
    assert (out / c - ref).abs().max() < 1e-12


# ------------------------------------------------------------------------------------------------
# numbers at the edges
# ------------------------------------------------------------------------------------------------
def test_gaussian_derivative_of_a_tiny_sigma_is_its_point_sample():
    """gaussian_derivative(1e-100, 'xx') was [[nan]] (sigma**4 underflowed); sigma=5e-324 raised
    ZeroDivisionError. The 1 x 1 kernel is the centre sample, d2G/du2(0) / G(0) = -1/sigma^2."""
    assert ifd.gaussian_derivative(1e-100, order="xx").item() == pytest.approx(-1e200, rel=1e-12)
    assert ifd.gaussian_derivative(1e-100, order="x").item() == 0.0
    assert ifd.gaussian_derivative(1e-100, order="xy").item() == 0.0
    k = ifd.gaussian_derivative(1e-3, order="yy", size=5)  # tails far below float64: exactly 0, not NaN
    assert torch.isfinite(k).all() and k[2, 2].item() == pytest.approx(-1e6, rel=1e-12) and k.abs().sum() == -k[2, 2]
    for sigma, dtype in ((5e-324, torch.float64), (1e-160, torch.float64), (1e-30, torch.float32)):
        with pytest.raises(ValueError, match="too small for a sampled derivative"):
            ifd.gaussian_derivative(sigma, order="xx", dtype=dtype)


def _finite_difference_hessian(x):
    """(xx, xy, yy) by [1, -2, 1] and central differences with mirror borders (numpy, the oracle)."""
    p = np.pad(x, [(0, 0), (0, 0), (1, 1), (1, 1)], mode="reflect")
    c = p[..., 1:-1, 1:-1]
    xx = p[..., 1:-1, 2:] - 2 * c + p[..., 1:-1, :-2]
    yy = p[..., 2:, 1:-1] - 2 * c + p[..., :-2, 1:-1]
    xy = (p[..., 2:, 2:] - p[..., 2:, :-2] - p[..., :-2, 2:] + p[..., :-2, :-2]) / 4
    return np.stack([xx, xy, yy], axis=2)


@pytest.mark.parametrize("sigma", [5e-324, 1e-100, 0.02, 0.05, 0.1])
def test_hessian_at_a_tiny_sigma_is_the_finite_difference_hessian(sigma):
    """hessian(x, sigma=0.02) was all NaN (0 / 0 in the derivative kernels), sigma=5e-324 raised
    ZeroDivisionError, and sigma=0.1 silently gave [1, 0, 1] for d2/dx2 (cancellation). As sigma -> 0
    the Gaussian-derivative Hessian tends to the finite-difference one."""
    x = _rand(2, 1, 9, 11)
    h = ifd.hessian(x, sigma=sigma)
    ref = _finite_difference_hessian(x.numpy())
    tol = 1e-12 + 10 * math.exp(-0.5 / sigma / sigma)  # the Gaussian's weight at +-1 px
    assert np.abs(h.numpy() - ref).max() < tol


@pytest.mark.parametrize("sigma", [1e-300, 0.02, 0.1, 0.15, 0.2, 0.35, 0.7, 1.0, 2.5, 9.0])
def test_gaussian_kernels1d_keep_their_moment_conditions_at_every_sigma(sigma):
    g0, g1, g2 = gaussian_kernels1d(sigma)
    t = torch.arange(g0.numel(), dtype=torch.float64) - g0.numel() // 2
    assert float(g0.sum()) == pytest.approx(1.0, abs=1e-14)
    assert float((t * g1).sum()) == pytest.approx(1.0, abs=1e-14)
    assert abs(float(g2.sum())) < 1e-14 and float((t * t * g2).sum()) == pytest.approx(2.0, abs=1e-13)
    assert torch.equal(g0, g0.flip(0)) and torch.equal(g1, -g1.flip(0)) and torch.equal(g2, g2.flip(0))


def test_float32_values_near_the_top_of_the_range_do_not_overflow_the_fft(gauss_dec):
    """A float32 image of 1e38 came out all NaN: the FFT's sums overflowed. The blur of a constant
    is that constant, and filtering is linear."""
    x = torch.full((1, 1, 16, 16), 1e38)
    out = ifd.ifd_filter2d(x, gauss_dec)
    assert torch.isfinite(out).all() and ((out - 1e38).abs() / 1e38).max() < 1e-5
    y = _rand(1, 2, 20, 24, dtype=torch.float32)
    angle = _rand(1, 1, 20, 24, seed=3, dtype=torch.float32) * 6
    big = ifd.ifd_filter2d(y * 3e37, gauss_dec, angle=angle)
    ref = ifd.ifd_filter2d(y, gauss_dec, angle=angle)
    assert (big / 3e37 - ref).abs().max() < 1e-6
    blur = ifd.gaussian_blur(torch.full((1, 1, 8, 8), 3.0e38), 3.0)
    assert ((blur - 3.0e38).abs() / 3.0e38).max() < 1e-5


@pytest.mark.parametrize("bad", [float("inf"), float("-inf"), float("nan")])
def test_a_non_finite_pixel_is_refused_by_the_fft_filters(gauss_dec, bad):
    """One Inf pixel turned its whole channel NaN (the FFT prefilter spreads it everywhere). The
    Fourier-domain filters refuse non-finite images with a ValueError naming the image."""
    x = _rand(1, 2, 16, 16)
    x[0, 1, 3, 4] = bad
    layer = ifd.IFDFilter2d(gauss_dec)
    for call in (lambda: ifd.ifd_filter2d(x, gauss_dec), lambda: layer(x), lambda: layer.prefilter(x),
                 lambda: ifd.gaussian_blur(x, 2.0), lambda: ifd.prefilter_stack(x, gauss_dec)):
        with pytest.raises(ValueError, match="image must be finite, but 1 of its 512 values"):
            call()


def test_a_non_finite_pixel_stays_local_in_the_spatial_hessian():
    """hessian() filters in the spatial domain: an Inf pixel reaches only the kernel's radius."""
    x = _rand(1, 1, 40, 40)
    x[0, 0, 20, 20] = float("inf")
    h = ifd.hessian(x, sigma=1.0)  # radius ceil(6 sigma) = 6
    bad = ~torch.isfinite(h[0, 0])
    ys, xs = torch.nonzero(bad.any(0), as_tuple=True)
    assert bad.any() and int((ys - 20).abs().max()) <= 6 and int((xs - 20).abs().max()) <= 6


@pytest.mark.parametrize("factor", [1e200, 1e-200, 2.0**-1000])
def test_decomposing_a_scaled_kernel_scales_the_weights(factor):
    """Kernels scaled by 1e200 or 1e-200 gave kernel_error = nan (and 1e-200 took 268 s). The fit is
    linear in the kernel."""
    k = ifd.anisotropic_gaussian(2.0, 1.0)
    ref = ifd.decompose2d(k, terms=12)
    t = time.perf_counter()
    dec = ifd.decompose2d(k * factor, terms=12)
    assert time.perf_counter() - t < 30
    assert dec.kernel_error == pytest.approx(ref.kernel_error, rel=1e-9)
    assert torch.allclose(dec.weights / factor, ref.weights, rtol=1e-9, atol=0)
    assert torch.equal(dec.offsets, ref.offsets)
    fam = ifd.decompose2d_family([k * factor, ifd.anisotropic_gaussian(2.0) * factor], terms=8)
    assert torch.isfinite(fam.weights).all() and float(fam.kernel_error.max()) < 0.05


def test_kernels_whose_weights_exceed_float64_are_a_clear_error():
    with pytest.raises(ValueError, match="beyond float64 range"):
        ifd.decompose2d(ifd.anisotropic_gaussian(2.0) / ifd.anisotropic_gaussian(2.0).max() * 1.7e308, terms=4)


# ------------------------------------------------------------------------------------------------
# unvalidated or misreported arguments
# ------------------------------------------------------------------------------------------------
_KERNELS = [
    lambda dtype: ifd.anisotropic_gaussian(2.0, dtype=dtype),
    lambda dtype: ifd.gaussian_derivative(2.0, order="x", dtype=dtype),
    lambda dtype: ifd.disk(2.0, dtype=dtype),
    lambda dtype: ifd.box(3.0, dtype=dtype),
    lambda dtype: ifd.motion_line(5.0, dtype=dtype),
    lambda dtype: gaussian_kernels1d(2.0, dtype=dtype)[0],
]


@pytest.mark.parametrize("make", _KERNELS)
def test_kernel_dtype_must_be_a_floating_torch_dtype(make):
    """anisotropic_gaussian(2., dtype=torch.int64) returned all zeros, dtype='float32' raised
    "Invalid device string"."""
    with pytest.raises(TypeError, match="dtype must be a floating dtype .* got torch.int64"):
        make(torch.int64)
    with pytest.raises(TypeError, match="dtype must be a floating torch.dtype .*did you mean torch.float32"):
        make("float32")
    with pytest.raises(TypeError, match="dtype must be a floating"):
        make(torch.bool)
    assert make(torch.float32).dtype == torch.float32
    assert torch.equal(make(torch.float32), make(torch.float64).float())


def test_decompose2d_validates_ridge_and_prune():
    """ridge=nan gave NaN weights; prune=1.0 raised torch.cat's "expected a non-empty list"."""
    k = ifd.anisotropic_gaussian(2.0)
    for bad in (float("nan"), float("inf"), -1.0):
        with pytest.raises(ValueError, match="ridge must be"):
            ifd.decompose2d(k, terms=4, ridge=bad)
        with pytest.raises(ValueError, match="ridge must be"):
            ifd.decompose2d_family([k], terms=4, ridge=bad)
    for bad in (1.0, 1.5, -0.1, float("nan")):
        with pytest.raises(ValueError, match="prune must be"):
            ifd.decompose2d(k, terms=4, prune=bad)
    dec = ifd.decompose2d(k, terms=4, prune=0.999)  # only the best atoms survive, but the fit works
    assert dec.num_terms >= 1 and torch.isfinite(dec.weights).all()
    with pytest.raises(ValueError, match="levels must be <= 20"):
        ifd.decompose2d(k, terms=4, levels=10**6)


def test_numpy_integers_are_ints(gauss_dec):
    """np.int64 was refused for terms and per_octave; numpy bools are still not ints."""
    k = ifd.anisotropic_gaussian(2.0)
    assert torch.equal(ifd.decompose2d(k, terms=np.int64(6)).weights, ifd.decompose2d(k, terms=6).weights)
    assert torch.equal(ifd.decompose2d(k, terms=6, levels=np.int32(2)).weights, ifd.decompose2d(k, terms=6, levels=2).weights)
    assert ifd.IFDFilter2d(gauss_dec, per_octave=np.int16(2)).per_octave == 2
    assert ifd.anisotropic_gaussian(1.0, size=np.int64(5)).shape == (5, 5)
    with pytest.raises(TypeError, match="terms must be an int, got numpy.bool"):
        ifd.decompose2d(k, terms=np.bool_(True))
    with pytest.raises(TypeError, match="per_octave must be an int"):
        ifd.IFDFilter2d(gauss_dec, per_octave=3.0)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_sampling_no_points_with_per_point_maps(backend):
    """sample() with 0 points and per-point maps raised min()'s "Expected reduction dim"."""
    fam = ifd.decompose2d_family([ifd.anisotropic_gaussian(2.0, 2.0 / a, size=13) for a in (1, 2)], terms=6)
    layer = ifd.IFDFilter2d(fam, backend=backend)
    layer.prefilter(_rand(2, 3, 12, 12), (0.5, 2.0))
    none = torch.zeros(2, 0, dtype=torch.float64)
    out = layer.sample(torch.zeros(2, 0, 2, dtype=torch.float64), angle=none, scale=none, param=none)
    assert out.shape == (2, 3, 0) and out.dtype == torch.float64
    assert layer.sample(torch.zeros(1, 0, 2, dtype=torch.float64), scale=1.0, param=0.5).shape == (2, 3, 0)


@pytest.mark.parametrize("bad", [torch.tensor([float("nan")]), torch.tensor(float("nan")), float("nan"),
                                 torch.tensor([float("inf")]), torch.tensor([-1.0])])
def test_noise_sigma_errors_name_noise_sigma(bad):
    """noise_sigma=torch.tensor([nan]) reported "scale must be finite"."""
    x = _rand(1, 1, 16, 16, dtype=torch.float32)
    with pytest.raises(ValueError, match="^noise_sigma must be"):
        ifd.anisotropic_smooth(x, noise_sigma=bad)
    with pytest.raises(ValueError, match="^sigma must be"):  # denoise calls it sigma
        ifd.denoise(x, sigma=bad)


def test_envmap_reader_checks_the_declared_size_before_decoding(tmp_path):
    from torch_ifd.sphere import read_envmap, write_envmap

    env = _rand(3, 4, 8, dtype=torch.float32)
    for ext in (".exr", ".hdr"):
        path = tmp_path / f"m{ext}"
        write_envmap(path, env)
        with pytest.raises(ValueError, match="declares 8x4 = 32 pixels, over the limit of 31"):
            read_envmap(path, max_pixels=31)
        assert read_envmap(path, max_pixels=None).shape == (3, 4, 8)
        with pytest.raises(TypeError, match="max_pixels must be an int"):
            read_envmap(path, max_pixels=1.5)
    with pytest.raises(TypeError, match="dtype must be a floating"):
        read_envmap(tmp_path / "m.exr", dtype=torch.int32)


def test_meta_tensors_are_named_not_an_internal_item_error(gauss_dec):
    """A meta-device image raised "Tensor.item() cannot be called on meta tensors" (found by tests/test_fuzz.py)."""
    x = torch.rand(1, 1, 8, 8, device="meta")
    for call in (lambda: ifd.ifd_filter2d(x, gauss_dec), lambda: ifd.anisotropic_smooth(x),
                 lambda: ifd.gaussian_blur(x, 1.0), lambda: ifd.ifd_hessian(x)):  # ifd_hessian: campaign 2
        with pytest.raises(ValueError, match="image is on the meta device"):
            call()
    with pytest.raises(ValueError, match="kernel is on the meta device"):
        ifd.decompose2d(ifd.anisotropic_gaussian(2.0).to("meta"))
    assert ifd.hessian(x).device.type == "meta"  # shape inference only: works


# ------------------------------------------------------------------------------------------------
# found by the hypothesis campaign (tests/test_fuzz.py, IFD_FUZZ_EXAMPLES=1000)
# ------------------------------------------------------------------------------------------------
def test_a_huge_float_angle_on_a_float32_stack(gauss_dec):
    """sample(angle=1e300) on a float16/float32 image raised "value cannot be converted to type float
    without overflow". A float angle far outside [-pi, pi] is reduced exactly first."""
    x = _rand(1, 1, 8, 8, dtype=torch.float32)
    layer = ifd.IFDFilter2d(gauss_dec)
    layer.prefilter(x.half())
    pts = torch.rand(1, 5, 2) * 7
    a = math.atan2(math.sin(1e300), math.cos(1e300))  # libm's exact reduction: the oracle's angle
    assert torch.equal(layer.sample(pts, angle=1e300), layer.sample(pts, angle=a))
    out = ifd.ifd_filter2d(x, gauss_dec, angle=1e300)
    assert torch.allclose(out, ifd.ifd_filter2d(x, gauss_dec, angle=a), atol=1e-6)
    y = x.double()  # float64: the reduction changes nothing but rounding
    ref = ifd.ifd_filter2d(y, gauss_dec, angle=torch.full((1, 1, 8, 8), 12345.678, dtype=torch.float64))
    assert (ifd.ifd_filter2d(y, gauss_dec, angle=12345.678) - ref).abs().max() < 1e-12


@pytest.mark.parametrize("sigma", [1e300, 1e9, 5e-324, 0.01])
def test_ifd_hessian_sigma_range(sigma):
    """ifd_hessian(sigma=1e300) raised OverflowError, 1e9 tried to allocate 80 GB, 5e-324 raised
    ZeroDivisionError (then "scale must be > 0", naming an argument the caller never passed)."""
    x = _rand(1, 1, 12, 12)
    with pytest.raises(ValueError, match="^sigma must be"):
        ifd.ifd_hessian(x, sigma=sigma)
    with pytest.raises(ValueError, match="^sigma must be"):
        ifd.ifd_hessian(x, sigma=torch.full((1, 1, 12, 12), sigma, dtype=torch.float64))


# ================================================================================================
# issue 21, "hostile input, round two": signals, link cycles, half precision, odd scales, metadata
# ================================================================================================
_SIGNAL_SCRIPT = textwrap.dedent(
    """
    import os, random, signal, sys, time
    from pathlib import Path
    import numpy as np
    from torch_ifd.cli import main
    from torch_ifd.io import read_image_array, write_image_array

    root, trials = Path(sys.argv[1]), int(sys.argv[2])
    src = root / "in"
    src.mkdir()
    rng = np.random.default_rng(0)
    for i in range(16):  # 16-bit PNGs: pypng writes them slowly, a large share of the batch
        write_image_array(src / f"im{i}.png", rng.integers(20000, 40000, (32, 32, 3), dtype=np.uint16))

    def run(name, delay=None, sig=None):
        # torch is imported but has computed nothing: forked children start the batch at once
        out = root / name
        pid = os.fork()
        if pid == 0:
            os._exit(main(["denoise", str(src), "-o", str(out), "-q", "--threads", "1"]))
        t = time.perf_counter()
        if sig is not None:
            time.sleep(delay)
            os.kill(pid, sig)
        _, status = os.waitpid(pid, 0)
        code = os.WEXITSTATUS(status) if os.WIFEXITED(status) else -os.WTERMSIG(status)
        hidden = sorted(p.name for p in out.glob(".*")) if out.exists() else []
        return code, hidden, time.perf_counter() - t

    run("warm")  # numba's on-disk cache
    code, _, seconds = run("timed")
    assert code == 0, code
    random.seed(2026)
    for k in range(trials):
        sig = (signal.SIGTERM, signal.SIGHUP)[k % 2]
        code, hidden, _ = run(f"out{k}", random.uniform(0.0, 0.9 * seconds), sig)
        for f in sorted((root / f"out{k}").glob("*.png")) if (root / f"out{k}").exists() else []:
            read_image_array(f)  # every image written is whole
        print(sig.name, code, "|".join(hidden) or "-")
    """
)


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork()")
def test_sigterm_and_sighup_during_a_batch_leave_no_temporary_file(tmp_path):
    """Finding 1: SIGTERM/SIGHUP killed the batch at once, leaving '.im1.lmwsr4mb.png' beside the
    outputs (TERM 2 of 8 runs, HUP 1 of 4). Now they unwind like Ctrl-C: 20 signals at random
    moments of a 16-file batch, every run exits 128 + the signal's number (or 0 when it had already
    finished) and leaves no hidden file."""
    import os

    out = subprocess.run([sys.executable, "-c", _SIGNAL_SCRIPT, str(tmp_path), "20"], capture_output=True, text=True,
                         timeout=300, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr[-3000:]
    rows = [line.split() for line in out.stdout.splitlines()]
    assert len(rows) == 20, out.stdout
    expected = {"SIGTERM": 128 + 15, "SIGHUP": 128 + 1}
    for name, code, hidden in rows:
        assert hidden == "-", rows
        assert int(code) in (0, expected[name]), rows
    assert sum(int(code) != 0 for _, code, _ in rows) >= 10, rows  # most signals came mid-batch


def _cli(capsys, *argv):
    from torch_ifd.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _small_png(path, value=100, side=32, channels=3):
    from torch_ifd.io import write_image_array

    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(value)
    arr = np.clip(value + rng.normal(0, 8, (side, side, channels)), 0, 255).astype(np.uint8)
    return write_image_array(path, arr)


def test_recursive_walk_skips_symlink_cycles_with_a_note(tmp_path, capsys):
    """Finding 2: two links to '..' made `denoise in -o out -r` walk an exponential tree (killed at
    60 s, 583 MiB, nothing said); one loop walked 40 levels deep. Folders are now recognised by
    device and inode: each link back is skipped with a note naming it, in well under 5 s."""
    import os

    _small_png(tmp_path / "in" / "a.png")
    _small_png(tmp_path / "in" / "sub" / "b.png")
    os.symlink("..", tmp_path / "in" / "sub" / "up1")
    os.symlink("..", tmp_path / "in" / "sub" / "up2")
    os.symlink("../..", tmp_path / "in" / "sub" / "root")  # a link out of the tree: walked once, like any folder
    fast = ("-q", "--noise", "0.05", "--strength", "0")  # the walk and the files, not the denoiser, are timed
    _small_png(tmp_path / "warm" / "a.png")
    assert _cli(capsys, "denoise", tmp_path / "warm", "-o", tmp_path / "warm_out", *fast)[0] == 0  # imports
    t = time.perf_counter()
    code, _, err = _cli(capsys, "denoise", tmp_path / "in", "-o", tmp_path / "out", "-r", *fast)
    seconds = time.perf_counter() - t
    assert code == 0, err
    assert seconds < 5.0, seconds
    out = sorted(str(p.relative_to(tmp_path / "out")) for p in (tmp_path / "out").rglob("*.png"))
    assert out == ["a.png", "sub/b.png", "sub/root/warm/a.png", "sub/root/warm_out/a.png"], out
    notes = [line for line in err.splitlines() if "note:" in line]
    for name in ("up1", "up2"):
        assert any(f"sub/{name}'" in n and "a cycle" in n for n in notes), err
    assert any("sub/root/in'" in n and "a cycle" in n for n in notes), err  # root reaches 'in' again


def test_links_that_lead_nowhere_are_named_and_fail_the_run(tmp_path, capsys):
    """Finding 14: a dangling link, a link loop and a '/dev/zero' link named x.png were counted as
    "not a PNG/JPEG/TIFF" without a name, exit 0. Each is now named on an error line, the other
    images are still denoised, exit 1."""
    import os

    _small_png(tmp_path / "in" / "a.png")
    os.symlink(tmp_path / "nowhere.png", tmp_path / "in" / "dangling.png")
    os.symlink("loop.png", tmp_path / "in" / "loop.png")
    os.symlink("/dev/zero", tmp_path / "in" / "zero.png")
    code, _, err = _cli(capsys, "denoise", tmp_path / "in", "-o", tmp_path / "out", "-q")
    assert code == 1, err
    assert (tmp_path / "out" / "a.png").is_file()
    errors = [line for line in err.splitlines() if line.startswith("torch-ifd: error:")]
    assert len(errors) == 3, err
    assert any("dangling.png" in e and "No such file" in e for e in errors), err
    assert any("loop.png" in e and "loop of links" in e for e in errors), err
    assert any("zero.png" in e and "character device" in e for e in errors), err


def test_a_dangling_symlink_output_counts_as_existing(tmp_path, capsys):
    """Finding 14: an output that is a dangling symbolic link was replaced without --overwrite."""
    import os

    src = _small_png(tmp_path / "a.png")
    os.symlink(tmp_path / "gone.png", tmp_path / "out.png")
    code, _, err = _cli(capsys, "denoise", src, "-o", tmp_path / "out.png", "-q")
    assert code == 2 and "exists" in err and "--overwrite" in err, err
    assert os.path.islink(tmp_path / "out.png")
    from torch_ifd.io import write_image

    with pytest.raises(FileExistsError, match="output exists"):  # the library's own check too
        write_image(tmp_path / "out.png", torch.zeros(1, 8, 8), overwrite=False)
    code, _, err = _cli(capsys, "denoise", src, "-o", tmp_path / "out.png", "-q", "--overwrite")
    assert code == 0 and not os.path.islink(tmp_path / "out.png"), err


def test_an_output_folder_inside_the_input_folder_is_left_out_of_the_walk(tmp_path, capsys):
    """Finding 11: `denoise in -o in/out -r` twice: the second run found in/out/a.png as an input
    and refused ("would overwrite the input"), with or without --overwrite, exit 2."""
    _small_png(tmp_path / "in" / "a.png")
    for extra in ((), ("--overwrite",)):
        code, _, err = _cli(capsys, "denoise", tmp_path / "in", "-o", tmp_path / "in" / "out", "-r", "-q", *extra)
        assert code == 0, err
    assert "it is the output folder" in err
    assert sorted(p.name for p in (tmp_path / "in" / "out").iterdir()) == ["a.png"]
    code, _, err = _cli(capsys, "denoise", tmp_path / "in", "-o", tmp_path / "in" / "out", "-r", "-q")
    assert code == 2 and "exists" in err, err  # the real output is still protected


def test_unreadable_folders_are_skipped_with_a_note_and_exit_1(tmp_path, capsys, monkeypatch):
    """Finding 18: an input folder of mode 0311, or a locked sub-folder with -r, gave a raw
    "[Errno 13] Permission denied", exit 1, and the locked sub-folder aborted the batch. Now the
    folder is named, the rest is denoised, exit 1 (a bad file's status). Listing is refused by
    patching (the tests may run as root, whom mode bits do not stop)."""
    from pathlib import Path

    _small_png(tmp_path / "in" / "a.png")
    _small_png(tmp_path / "in" / "locked" / "b.png")
    real_iterdir = Path.iterdir

    def iterdir(self):
        if self.name in ("locked", "top"):
            raise PermissionError(13, "Permission denied", str(self))
        return real_iterdir(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    code, _, err = _cli(capsys, "denoise", tmp_path / "in", "-o", tmp_path / "out", "-r", "-q")
    assert code == 1, err
    assert (tmp_path / "out" / "a.png").is_file()
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and "cannot list folder" in errors[0] and "locked" in errors[0], err
    (tmp_path / "top").mkdir()
    code, _, err = _cli(capsys, "denoise", tmp_path / "top", "-o", tmp_path / "out2", "-q")
    assert code == 1, err
    _one_line(err, "cannot list folder", "top", "Permission denied")


def _one_line(err, *needles):
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, err)


def test_two_runs_creating_one_output_folder_do_not_collide(tmp_path, capsys, monkeypatch):
    """Finding 12: `denoise A -o new/deep` and `denoise B -o new/deep` at once: one failed with
    "cannot create output folder ...: File exists", exit 2 (1 of 6 pairs). The race is replayed:
    the other run creates the folder between this run's look and its mkdir."""
    from pathlib import Path

    src = _small_png(tmp_path / "in" / "a.png")
    target = tmp_path / "new" / "deep"
    real_is_dir = Path.is_dir
    raced = []

    def is_dir(self):
        if self == target and not raced:  # this run looks: nothing there yet; the other run wins the race
            raced.append(True)
            target.mkdir(parents=True)
            return False
        return real_is_dir(self)

    monkeypatch.setattr(Path, "is_dir", is_dir)
    code, _, err = _cli(capsys, "denoise", tmp_path / "in", "-o", target, "-q", "--noise", "0.05")
    assert raced and code == 0, err
    assert (target / "a.png").is_file() and src.is_file()


@pytest.mark.parametrize("argv,needle", [
    (["denoise", "", "-o", "{tmp}/out"], "argument INPUT: expected a path, got an empty string"),
    (["denoise", "{tmp}/a.png", "-o", ""], "argument -o/--output: expected a path, got an empty string"),
    (["denoise", "{tmp}/a.png", "-o", "{tmp}/b.png", "--mask", ""], "argument --mask: expected a path"),
    (["shade", "", "-o", "{tmp}/s.png"], "argument ENVMAP: expected a path"),
    (["shade", "studio", "-o", "{tmp}/s.png", "--normals", ""], "argument --normals: expected a path"),
    (["denoise", "{tmp}/a.png", "-o", "{tmp}/b.png", "--device", "meta"], "device 'meta' is not supported"),
    (["denoise", "{tmp}/a.png", "-o", "{tmp}/b.png", "--device", "xla"], "device 'xla' is not supported"),
    (["denoise", "{tmp}/a.png", "-o", "{tmp}/b.png", "--max-megapixels", "1e303"], "--max-megapixels: expected a number > 0 and <= 1e+06"),
    (["denoise", "{tmp}/a.png", "-o", "{tmp}/b.png", "--mask", "{tmp}/a.png", "--max-megapixels", "1e303"], "--max-megapixels"),
    (["shade", "studio", "-o", "{tmp}/s.png", "--exposure", "2000"], "finite number of stops in [-100, 100], got '2000'"),
])
def test_bad_paths_devices_and_ranges_are_usage_errors_at_parse_time(tmp_path, capsys, argv, needle):
    """Findings 9, 10, 13, 17: an empty INPUT processed the current folder, `-o ""` wrote into it
    and `--mask ""` was ignored; `--device meta`/`xla` were accepted, then every file failed;
    `--max-megapixels 1e303` failed every file with an OverflowError (a traceback with --mask);
    `shade --exposure 2000` raised an OverflowError after rendering. All are exit 2 at parse time,
    before any file is read or written."""
    _small_png(tmp_path / "a.png")
    before = sorted(p.name for p in tmp_path.iterdir())
    code, out, err = _cli(capsys, *[a.format(tmp=tmp_path) for a in argv])
    assert code == 2, err
    _one_line(err, "torch-ifd: error:", needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


# ------------------------------------------------------------------------------------------------
# the denoiser: dtypes, scales, out=
# ------------------------------------------------------------------------------------------------
def _noisy_camera(side=64, sigma=0.05, seed=0):
    from skimage import data

    step = 512 // side
    clean = torch.from_numpy(data.camera()[::step, ::step].astype(np.float64) / 255)[None, None]
    g = torch.Generator().manual_seed(seed)
    return clean, clean + sigma * torch.randn(clean.shape, generator=g, dtype=torch.float64)


def test_denoise_in_float16_is_finite_and_matches_float32():
    """Finding 3: ifd.denoise(x.half()) gave 4935 of 12288 values NaN/Inf; with sigma=0.05 it was
    finite but up to 0.13 off float32. Half and bfloat16 images are now denoised in float32 and
    cast back: the oracle is the float32 denoiser on the same (rounded) values, rounded alike."""
    g = torch.Generator().manual_seed(0)
    x = (0.5 + 0.1 * torch.randn(1, 3, 64, 64, generator=g)).clamp(0, 1)
    for dtype in (torch.float16, torch.bfloat16):
        low = x.to(dtype)
        for kwargs in ({}, {"sigma": 0.05}):
            out = ifd.denoise(low, **kwargs)
            assert out.dtype == dtype and bool(torch.isfinite(out).all())
            ref = ifd.denoise(low.float(), **kwargs).to(dtype)
            assert torch.equal(out, ref), float((out.float() - ref.float()).abs().max())


def test_denoise_is_scale_equivariant():
    """Finding 4: denoise(noisy * s) / s gave 22.4 dB at s = 1e-6 and 9.4 dB at 1e-8 (33.8 dB at
    unit scale), 22.5 dB at 1e12, took 52 s at 1e17 and raised errors naming internal arguments at
    >= 1e19 (a float TIFF near 1e30 failed in the CLI). Images are now denoised in units of a power
    of two of their robust scale: the result equals the unit-scale one to rounding, in float32 and
    float64, with sigma estimated or given."""
    clean, noisy = _noisy_camera()
    for dtype, scales in ((torch.float64, (1e-8, 1e17, 1e30)), (torch.float32, (1e-6, 1e12, 1e19, 1e30))):
        x = noisy.to(dtype)
        for kwargs in ({}, {"sigma": 0.05}):
            ref = ifd.denoise(x, **kwargs)
            for scale in scales:
                given = {k: v * scale for k, v in kwargs.items()}
                t = time.perf_counter()
                out = ifd.denoise(x * scale, **given)
                assert time.perf_counter() - t < 30
                assert out.dtype == dtype and bool(torch.isfinite(out).all())
                err = float(((out / scale).double() - ref.double()).abs().max() / ref.abs().max())
                assert err < 1e-5, (dtype, scale, kwargs, err)


def test_a_given_noise_model_is_scaled_with_the_image():
    """Finding 4 with noise=NoiseModel: the model is taken in the image's units and scaled with it
    (NoiseModel.scaled); the oracle is the unit-scale call with the unit-scale model."""
    from torch_ifd.noise import estimate_noise

    _, noisy = _noisy_camera()
    model = estimate_noise(noisy)
    ref = ifd.denoise(noisy, noise=model)
    s = 2.0**-30 * 3.0
    out = ifd.denoise(noisy * s, noise=model.scaled(s))
    assert float((out / s - ref).abs().max() / ref.abs().max()) < 1e-9


def test_denoise_out_must_be_writable_before_any_work(monkeypatch):
    """Finding 16: an expanded (stride-0) out= raised a torch RuntimeError after all the work, and an
    out= that requires grad raised "a leaf Variable that requires grad...". Both are ValueErrors
    naming out, raised before the noise is even estimated."""
    import torch_ifd.denoising as denoising

    def no_work(*args, **kwargs):
        raise AssertionError("work started")

    monkeypatch.setattr(denoising, "noise_models", no_work)
    x = _rand(1, 1, 32, 32, dtype=torch.float32)
    with pytest.raises(ValueError, match="^out must not be an expanded view"):
        ifd.denoise(x, out=torch.zeros(1, 1, 1, 32).expand(1, 1, 32, 32))
    with pytest.raises(ValueError, match="^out must not require grad"):
        ifd.denoise(x, out=torch.zeros(1, 1, 32, 32, requires_grad=True))
    with pytest.raises(ValueError, match="^out must have the image's shape"):  # checked before any work on a rescaled image
        ifd.denoise(x * 1e9, out=torch.zeros(1, 1, 32, 31))
    monkeypatch.undo()
    out = torch.zeros(1, 1, 32, 32)
    assert ifd.denoise(x * 1e9, sigma=0.05e9, out=out) is out
    assert torch.allclose(out / 1e9, ifd.denoise(x, sigma=0.05), rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# files: metadata, names, sizes
# ------------------------------------------------------------------------------------------------
_GARBAGE_EXIF = b"Exif\x00\x00" + bytes(range(7, 90))
#: a well-formed EXIF block whose orientation is stored as ASCII text ("x")
_TEXT_ORIENTATION_EXIF = (b"Exif\x00\x00II*\x00" + (8).to_bytes(4, "little") + (1).to_bytes(2, "little")
                          + (0x0112).to_bytes(2, "little") + (2).to_bytes(2, "little") + (2).to_bytes(4, "little")
                          + b"x\x00\x00\x00" + (0).to_bytes(4, "little"))


@pytest.mark.parametrize("name,save", [
    ("dpi.jpg", {"exif": _GARBAGE_EXIF, "dpi": (72, 72)}),
    ("nodpi.jpg", {"exif": _GARBAGE_EXIF}),
    ("garbage.png", {"exif": _GARBAGE_EXIF}),
    ("text_orientation.jpg", {"exif": _TEXT_ORIENTATION_EXIF}),
])
def test_bad_exif_is_dropped_with_a_note_and_never_written(tmp_path, name, save):
    """Finding 5: garbage after 'Exif\\0\\0' made a JPEG with JFIF dpi, or a PNG, unreadable
    ("SyntaxError: not a TIFF file"); an orientation stored as text raised "invalid literal for
    int()"; a JPEG without dpi read, but its output kept the garbage and could not be read back
    (10 of 10). The oracle for the pixels is Pillow's own decoding without the EXIF block."""
    from PIL import Image

    from torch_ifd.io import ImageNotice, read_image_array, write_image_array

    arr = np.random.default_rng(0).integers(0, 256, (24, 32, 3)).astype(np.uint8)
    Image.fromarray(arr).save(tmp_path / name, **save)
    with pytest.warns(ImageNotice, match="dropped an unreadable EXIF block|invalid EXIF orientation 'x'"):
        got, info = read_image_array(tmp_path / name)
    assert info.orientation == 1
    with Image.open(tmp_path / name) as im:
        assert np.array_equal(got, np.asarray(im.convert("RGB")))
    out = write_image_array(tmp_path / f"out_{name}", got, info=info)
    back, back_info = read_image_array(out)  # readable, and with no garbage in it
    assert back.shape == got.shape
    if "garbage" in name or "dpi" in name:
        assert info.exif is None and back_info.exif is None
    with Image.open(out) as im:
        im.getexif()  # parses


def test_an_info_with_garbage_exif_is_not_written(tmp_path):
    """Finding 5, the writing side: an ImageInfo built by hand with garbage EXIF."""
    from torch_ifd.io import ImageInfo, ImageNotice, read_image_array, write_image_array

    info = ImageInfo(bit_depth=8, channels=3, format="jpeg", exif=_GARBAGE_EXIF)
    with pytest.warns(ImageNotice, match="does not parse"):
        out = write_image_array(tmp_path / "o.jpg", np.zeros((8, 8, 3), np.uint8), info=info)
    assert read_image_array(out)[1].exif is None


def test_a_file_name_that_is_not_utf8_is_denoised(tmp_path, capsys):
    """Finding 6: b'bad\\xff.png' failed with "UnicodeEncodeError ... surrogates not allowed": the
    temporary name's length was measured with str.encode. The oracle: the file system's own bytes."""
    import os

    name = os.fsdecode(b"bad\xff.png")
    src = _small_png(tmp_path / "in" / name)
    code, _, err = _cli(capsys, "denoise", tmp_path / "in", "-o", tmp_path / "out", "-q", "--noise", "0.05")
    assert code == 0, err
    assert os.listdir(os.fsencode(tmp_path / "out")) == [b"bad\xff.png"]
    code, _, err = _cli(capsys, "denoise", src, "-o", tmp_path / os.fsdecode(b"o\xfe.png"), "-q", "--noise", "0.05")
    assert code == 0, err
    assert (tmp_path / os.fsdecode(b"o\xfe.png")).is_file()


def test_a_float64_tiff_decodes_within_its_float32_size(tmp_path):
    """Finding 7: an 8192² float64 RGBA zlib TIFF (a 2.1 MiB file) peaked at 3.35 GiB: the float64
    page, then its float32 copy. It is now converted strip by strip: at 1024² the peak is about the
    float32 result (16 MiB), not 48 MiB. The oracle is tifffile's own float64 decoding."""
    import tracemalloc

    import tifffile

    from torch_ifd.io import read_image_array

    rows = np.linspace(0, 1, 1024)
    tifffile.imwrite(tmp_path / "f64.tif", np.broadcast_to(rows[:, None, None], (1024, 1024, 4)).astype(np.float64),
                     compression="zlib", rowsperstrip=64, photometric="rgb", extrasamples=("unassalpha",))
    assert (tmp_path / "f64.tif").stat().st_size < 2**20
    tracemalloc.start()
    try:
        arr, info = read_image_array(tmp_path / "f64.tif")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert info.bit_depth == 32 and arr.dtype == np.float32 and arr.shape == (1024, 1024, 4)
    assert np.array_equal(arr, tifffile.imread(tmp_path / "f64.tif").astype(np.float32))
    assert peak < 24 * 2**20, peak / 2**20


def test_decoded_bytes_not_megapixels_alone_are_bounded(tmp_path):
    """Finding 7: about 13 GiB was reachable under the default 268-MP limit (4 float64 samples a
    pixel). Decoding is now bounded by max_pixels x 8 bytes as well (a 16-bit RGBA image at the
    pixel limit): the same 20x40 pixels pass in 8-bit RGBA (3.2 kB) and fail in float32 RGBA
    (12.8 kB) under max_pixels=1000 (8 kB), before any decoding."""
    import tifffile

    from torch_ifd.io import ImageReadError, read_image_array

    tifffile.imwrite(tmp_path / "u8.tif", np.zeros((20, 40, 4), np.uint8), photometric="rgb", extrasamples=("unassalpha",))
    tifffile.imwrite(tmp_path / "f32.tif", np.zeros((20, 40, 4), np.float32), photometric="rgb", extrasamples=("unassalpha",))
    assert read_image_array(tmp_path / "u8.tif", max_pixels=1000)[0].shape == (20, 40, 4)
    with pytest.raises(ImageReadError, match=r"f32.tif.*decoding needs 12,800 bytes \(40x20 pixels x 4 samples x 4 bytes\), over the limit of 8,000"):
        read_image_array(tmp_path / "f32.tif", max_pixels=1000)
    assert read_image_array(tmp_path / "f32.tif", max_pixels=None)[0].shape == (20, 40, 4)


def test_an_animated_png_is_read_as_its_first_frame_with_a_note(tmp_path):
    """Finding 15: a 3-frame animated PNG became frame 1 with no note (a multi-page TIFF gets one).
    The oracle is Pillow's first frame."""
    from PIL import Image

    from torch_ifd.io import ImageNotice, read_image_array

    frames = [Image.fromarray(np.full((16, 16, 3), v, np.uint8)) for v in (10, 120, 240)]
    frames[0].save(tmp_path / "anim.png", save_all=True, append_images=frames[1:])
    with pytest.warns(ImageNotice, match="anim.png: PNG holds 3 frames; only the first is read"):
        arr, _ = read_image_array(tmp_path / "anim.png")
    assert np.array_equal(arr, np.asarray(frames[0]))


@pytest.mark.parametrize("bits", [8, 16])
def test_a_png_with_a_large_icc_profile_is_read_and_kept(tmp_path, bits):
    """Finding 22: a PNG with an 8 or 40 MiB ICC profile was refused (Pillow's MAX_TEXT_CHUNK, 1 MiB);
    the same profile in TIFF or JPEG was accepted. It is now read (up to 64 MiB) and written back."""
    import os

    from torch_ifd.io import read_image_array, write_image_array

    icc = os.urandom(8 * 2**20)
    arr = np.random.default_rng(0).integers(0, 2**bits, (16, 16, 3)).astype(np.uint8 if bits == 8 else np.uint16)
    write_image_array(tmp_path / "in.png", arr)  # then the profile is added by Pillow, as a camera app would
    from PIL import Image

    if bits == 8:
        Image.fromarray(arr).save(tmp_path / "in.png", icc_profile=icc)
    else:
        from torch_ifd.io import ImageInfo

        write_image_array(tmp_path / "in.png", arr, info=ImageInfo(bit_depth=16, channels=3, format="png", icc_profile=icc))
    got, info = read_image_array(tmp_path / "in.png")
    assert np.array_equal(got, arr) and info.icc_profile == icc
    write_image_array(tmp_path / "out.png", got, info=info)
    assert read_image_array(tmp_path / "out.png")[1].icc_profile == icc


def _tiff_with_a_broken_tag(path):
    """A small RGB TIFF whose BitsPerSample entry (tag 258) has an invalid data type: tifffile logs it
    and reads on."""
    import struct

    import tifffile

    tifffile.imwrite(path, np.zeros((16, 16, 3), np.uint8), photometric="rgb")
    data = bytearray(path.read_bytes())
    ifd = struct.unpack_from("<I", data, 4)[0]
    for k in range(struct.unpack_from("<H", data, ifd)[0]):
        entry = ifd + 2 + 12 * k
        if struct.unpack_from("<H", data, entry)[0] == 258:
            struct.pack_into("<H", data, entry + 2, 255)
    path.write_bytes(bytes(data))
    return path


def test_decoder_warnings_become_one_note_per_file(tmp_path, capsys, caplog):
    """Finding 8: a folder of header-flipped TIFFs, or of JPEGs with bad EXIF tags, printed about 40
    tifffile log lines that did not name the file, each twice (pre-pass and read), one glued to a
    torch-ifd error line; Pillow's UserWarnings came out raw, two lines each. Now each file gets one
    note naming it, and nothing reaches the logging system or stderr unprefixed."""
    import logging
    import struct

    from PIL import Image

    caplog.set_level(logging.DEBUG)
    folder = tmp_path / "in"
    folder.mkdir()
    for i in range(3):
        _tiff_with_a_broken_tag(folder / f"t{i}.tif")
    tiff = (b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1) + struct.pack("<HHII", 0x010F, 2, 1000, 26)
            + struct.pack("<I", 0))  # Make: 1000 bytes beyond the block's end
    Image.fromarray(np.full((16, 16, 3), 100, np.uint8)).save(folder / "j.jpg", exif=b"Exif\x00\x00" + tiff)
    code, _, err = _cli(capsys, "denoise", folder, "-o", tmp_path / "out", "-q", "--noise", "0.05")
    assert code == 0, err
    assert not [r for r in caplog.records if r.name.startswith("tifffile")], caplog.text
    lines = err.splitlines()
    assert all(line.startswith("torch-ifd: ") for line in lines), err
    for name in ("t0.tif", "t1.tif", "t2.tif"):
        damage = [line for line in lines if f"note: {name}: the decoder reported" in line]
        assert len(damage) == 1 and "invalid data type" in damage[0], err
    jpeg = [line for line in lines if "j.jpg" in line]
    assert len(jpeg) == 1 and "Skipping tag 271" in jpeg[0], err


def test_nan_weights_nan_points_and_huge_scales_are_named_before_any_work(gauss_dec, monkeypatch):
    """Finding 16: weights= holding NaN, and sample() at NaN points, returned NaN; a scale >= 1e20
    (a float, a map, prefilter_stack's range, IFDTransform's range) raised an OverflowError or
    "INDICES element is out of DATA bounds" after seconds of work. Each is now a ValueError naming
    the argument, before any blur (gaussian_stack is replaced by a trap)."""
    import torch_ifd.planar.filter as planar_filter
    import torch_ifd.planar.stack as planar_stack

    x = _rand(1, 1, 16, 16)
    layer = ifd.IFDFilter2d(gauss_dec)
    layer.prefilter(x)
    pre = ifd.prefilter_stack(x, gauss_dec)

    def no_work(*args, **kwargs):
        raise AssertionError("work started")

    monkeypatch.setattr(planar_stack, "gaussian_stack", no_work)  # the blur every prefiltering runs
    bad = gauss_dec.weights.clone()
    bad.view(-1)[0] = float("nan")
    with pytest.raises(ValueError, match="^weights must be finite"):
        ifd.ifd_filter2d(x, gauss_dec, weights=bad)
    with pytest.raises(ValueError, match="^weights must be finite"):
        planar_filter.sample_prefiltered(pre, gauss_dec, torch.tensor([[[3.0, 4.0]]], dtype=torch.float64), weights=bad)
    with pytest.raises(ValueError, match="^points must be finite"):
        layer.sample(torch.tensor([[[float("nan"), 4.0]]], dtype=torch.float64))
    for call, name in ((lambda: ifd.ifd_filter2d(x, gauss_dec, scale=1e20), "scale"),
                       (lambda: ifd.ifd_filter2d(x, gauss_dec, scale=torch.full((1, 1, 16, 16), 1e20, dtype=torch.float64)), "scale"),
                       (lambda: ifd.prefilter_stack(x, gauss_dec, (1.0, 1e20)), "scale_range"),
                       (lambda: ifd.IFDTransform(gauss_dec, scale=(1.0, 1e30)), "scale")):
        t = time.perf_counter()
        with pytest.raises(ValueError, match=f"^{name} must be <= 1e\\+15"):
            call()
        assert time.perf_counter() - t < 1.0
    monkeypatch.undo()
    # the bound itself is served: a filter 1e15 times its size averages the whole (edge-padded) image
    out = ifd.ifd_filter2d(x, gauss_dec, scale=1e15)
    assert bool(torch.isfinite(out).all())


# ------------------------------------------------------------------------------------------------
# thread counts (finding 21)
# ------------------------------------------------------------------------------------------------
_THREADS_SCRIPT = textwrap.dedent(
    """
    import sys, torch, numpy as np
    import torch_ifd as ifd
    torch.set_num_threads(int(sys.argv[2]))
    g = torch.Generator().manual_seed(1)
    y, x = torch.meshgrid(torch.linspace(0, 1, 128), torch.linspace(0, 1, 192), indexing="ij")
    clean = torch.stack([0.3 + 0.4 * (x > 0.5), 0.5 + 0.2 * torch.sin(12 * y), 0.2 + 0.5 * x])[None]
    noisy = clean + 0.05 * torch.randn(clean.shape, generator=g)
    out = ifd.denoise(noisy, tile_size=None)
    gray = ifd.denoise(noisy[:, :1], tile_size=None)
    np.save(sys.argv[1], np.concatenate([out.numpy(), gray.numpy()], axis=1))
    print(torch.get_num_threads())
    """
)


def _denoise_in_a_process(tmp_path, numba_threads, torch_threads):
    import os

    path = tmp_path / f"n{numba_threads}_t{torch_threads}.npy"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": str(numba_threads)}
    res = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT, str(path), str(torch_threads)], capture_output=True,
                         text=True, timeout=600, cwd=ROOT, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    return np.load(path), int(res.stdout.split()[-1])


def test_numba_threads_neither_change_the_result_nor_torchs_threads(tmp_path):
    """Finding 21: NUMBA_NUM_THREADS 1 vs 2 changed float32 results by 1 ulp. Measured here: with
    torch at 1 thread, the first numba kernel started numba's OpenMP pool, which reset the OpenMP
    thread count torch shares to NUMBA_NUM_THREADS (torch.get_num_threads() went 1 -> 2, undoing
    --threads and torchrun's per-rank share), and a torch op whose float32 rounding depends on the
    thread count (denoising._double's bilinear F.interpolate) then ran on 2 threads. torch's count is
    now restored (torch_ifd._backends): NUMBA_NUM_THREADS 1 and 2 give the same bits."""
    one, threads_one = _denoise_in_a_process(tmp_path, 1, 1)
    two, threads_two = _denoise_in_a_process(tmp_path, 2, 1)
    assert threads_one == threads_two == 1
    assert np.array_equal(one, two), (int((one != two).sum()), float(np.abs(one - two).max()))


def test_torch_thread_count_does_not_change_the_result(tmp_path):
    """Finding 21, the torch side: denoising._double's bilinear F.interpolate rounded differently on
    1 and 2 torch threads in float32 (one ulp on RGB planes, 180,578 of 294,912 values of a 256x384
    RGB result moved, by up to 3.6e-7). It is now written with elementwise operations
    (torch_ifd._units.bilinear_double): 1 and 2 threads give the same bits, RGB and gray."""
    one, _ = _denoise_in_a_process(tmp_path, 1, 1)
    two, _ = _denoise_in_a_process(tmp_path, 1, 2)
    assert np.array_equal(one, two), (int((one != two).sum()), float(np.abs(one - two).max()))


def test_bilinear_double_is_the_bilinear_upsampling_on_any_thread_count():
    """The oracle: F.interpolate in float64 (align_corners=False, scale 2), cropped."""
    import torch.nn.functional as F

    from torch_ifd._units import bilinear_double

    g = torch.Generator().manual_seed(1)
    saved = torch.get_num_threads()
    try:
        for shape in [(1, 3, 64, 96), (2, 1, 7, 5), (1, 2, 1, 1)]:
            x = torch.rand(*shape, generator=g)
            H, W = 2 * shape[2] - 1, 2 * shape[3]
            ref = F.interpolate(x.double(), scale_factor=2, mode="bilinear", align_corners=False)[..., :H, :W]
            torch.set_num_threads(1)
            a = bilinear_double(x, H, W)
            torch.set_num_threads(2)
            assert torch.equal(a, bilinear_double(x, H, W))
            assert float((a.double() - ref).abs().max()) <= 2 * torch.finfo(torch.float32).eps
            assert torch.allclose(bilinear_double(x.double(), H, W), ref, rtol=0, atol=1e-15)
    finally:
        torch.set_num_threads(saved)
