"""Property-based tests (hypothesis) of the public API against hostile input.

Contract: every input gives either a correct result (right shape and dtype, finite where the input
is finite, invariants below) or a ``ValueError``/``TypeError`` whose message names the offending
argument. Anything else (another exception, a hang, NaN out of finite input) fails.

Invariants on random valid input: a normalised filter keeps a constant image constant; filtering
is linear; rotating the image by quarter turns together with the angle commutes; the numba and
torch backends agree; angles far outside [-pi, pi] act modulo 2 pi.

The suite runs a modest, fixed set of cases (``derandomize=True``: CI is reproducible). Set
``IFD_FUZZ_EXAMPLES=N`` to run ``N`` random cases per test instead, e.g.
``IFD_FUZZ_EXAMPLES=2000 python -m pytest tests/test_fuzz.py --hypothesis-show-statistics``.
Inputs that failed once are kept in tests/test_fuzz_findings.py.
"""
import math
import os
import struct
import time
import zlib

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, event, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import torch_ifd as ifd  # noqa: E402
from torch_ifd.io import ImageReadError, read_image, write_image  # noqa: E402
from torch_ifd.sphere import read_envmap, read_merl, write_envmap, write_merl  # noqa: E402

_CAMPAIGN = int(os.environ.get("IFD_FUZZ_EXAMPLES", "0"))


def fuzz(examples: int):
    """Hypothesis settings: ``examples`` fixed cases, or ``IFD_FUZZ_EXAMPLES`` random ones."""
    return settings(
        max_examples=_CAMPAIGN or examples,
        deadline=None,
        derandomize=not _CAMPAIGN,
        database=None,
        print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much,
                               HealthCheck.function_scoped_fixture],
    )


def contract(call, *names):
    """``call()``'s result, or ``None`` when it raised ValueError/TypeError naming one of ``names``."""
    try:
        out = call()
    except (ValueError, TypeError) as e:
        message = str(e)
        assert any(n in message for n in names), f"the error names none of {names}: {type(e).__name__}: {message}"
        event(f"{type(e).__name__}: {' '.join(message.split()[:6])}")  # --hypothesis-show-statistics
        return None
    event("result")
    return out


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Tiny inputs: intra-op threads only add overhead (ruinous on a loaded machine); restored after."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


@pytest.fixture(scope="module")
def gauss():
    """A normalised anisotropic Gaussian (moment-constrained fit: its applied weights sum to 1)."""
    return ifd.decompose2d(ifd.anisotropic_gaussian(2.0, 1.0), terms=10)


@pytest.fixture(scope="module")
def family():
    return ifd.decompose2d_family([ifd.anisotropic_gaussian(2.0, 2.0 / a, size=13) for a in (1.0, 2.0, 3.0)], terms=8)


# ------------------------------------------------------------------------------------------------
# strategies
# ------------------------------------------------------------------------------------------------
FLOATING = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
DTYPES = FLOATING + (torch.int32, torch.uint8, torch.bool, torch.complex64)


@st.composite
def images(draw, max_side=12, dtypes=DTYPES, allow_empty=True):
    """(B, C, H, W) tensors: 60% valid (floating, finite, non-empty; contiguous, strided view or
    channels-last; values ordinary, tiny or huge), 40% hostile (an empty dimension, an integer,
    bool or complex dtype, a NaN/Inf pixel, a list or a numpy array)."""
    hostile = draw(st.sampled_from([None, None, None, "empty", "dtype", "nonfinite", "list", "numpy", "meta"]))
    hostile = hostile if hostile != "empty" or allow_empty else None
    B, C = draw(st.integers(1, 2)), draw(st.sampled_from([1, 3]))
    H, W = draw(st.integers(1, max_side)), draw(st.integers(1, max_side))
    if draw(st.integers(0, 4)) == 0:  # extreme aspect
        H, W = draw(st.sampled_from([(1, 3 * max_side), (3 * max_side, 1), (1, 1)]))
    if hostile == "empty":
        B, C, H, W = draw(st.sampled_from([(0, C, H, W), (B, 0, H, W), (B, C, 0, W), (B, C, H, 0)]))
    floating = [d for d in dtypes if d.is_floating_point]
    dtype = draw(st.sampled_from([d for d in dtypes if not d.is_floating_point] or floating) if hostile == "dtype"
                 else st.sampled_from(floating + [d for d in (torch.float32, torch.float64) if d in floating] * 2))
    seed = draw(st.integers(0, 2**16))
    x = torch.rand(B, C, H, W, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    if dtype in (torch.float32, torch.float64):
        x = x * draw(st.sampled_from([1.0, 1.0, 1.0, 1e-30, 1e4, 1e30]))
    if hostile == "nonfinite" and x.numel():
        x.view(-1)[draw(st.integers(0, x.numel() - 1))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    x = x.to(dtype) if dtype.is_floating_point or dtype.is_complex else (x * 10).to(dtype)
    layout = draw(st.sampled_from(["contiguous", "strided", "channels_last"]))
    if layout == "strided":
        x = torch.cat([x, x], dim=-1)[..., ::2]  # same values, a non-contiguous view
    elif layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    if hostile == "list":
        return x.tolist()
    if hostile == "numpy" and dtype != torch.bfloat16:
        return x.numpy()
    if hostile == "meta":  # a tensor without data (shape inference)
        return x.to("meta")
    return x


def valid(x) -> bool:
    """Whether an input of ``images()`` is a finite, non-empty floating tensor with data."""
    return (isinstance(x, torch.Tensor) and x.is_floating_point() and x.dim() == 4 and x.numel() > 0
            and x.device.type != "meta" and bool(torch.isfinite(x).all()))


def on_meta(x) -> bool:
    return isinstance(x, torch.Tensor) and x.device.type == "meta"


angles = st.one_of(st.floats(-10.0, 10.0), st.floats(-1e6, 1e6), st.sampled_from([math.nan, math.inf, 1e300, -7.5]))
scales = st.one_of(st.floats(0.05, 8.0), st.floats(0.05, 8.0), st.sampled_from([0.0, -1.0, 1e-300, 1e-6, 30.0, math.nan,
                                                                                 math.inf]))


def maybe_map(draw, value, x, positive=False, kind=None):
    """A float, a matching (B, 1, H, W) map around ``value``, or a hostile stand-in."""
    kind = kind or draw(st.sampled_from(["float"] * 3 + ["map"] * 3 + ["numpy", "wrong_shape", "int_tensor", "list"]))
    if not isinstance(x, torch.Tensor) or x.dim() != 4:
        return value
    B, _, H, W = x.shape
    dt = x.dtype if x.is_floating_point() else torch.float64
    if kind == "float":
        return value
    if kind == "map":
        seed = draw(st.integers(0, 2**16))
        noise = torch.rand(B, 1, H, W, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        v = 0.0 if not math.isfinite(value) else value
        m = (v * (0.5 + noise)) if positive else (v + 3.0 * noise)
        return m.to(dt)
    if kind == "numpy":
        return np.float64(value)
    if kind == "wrong_shape":
        return torch.ones(B, 2, H, W + 1, dtype=dt)
    if kind == "int_tensor":
        return torch.ones(B, 1, H, W, dtype=torch.int64)
    return [value]


# ------------------------------------------------------------------------------------------------
# contract: the filter layer
# ------------------------------------------------------------------------------------------------
@fuzz(60)
@given(data=st.data())
def test_ifd_filter2d_contract(gauss, data):
    x = data.draw(images())
    angle = maybe_map(data.draw, data.draw(angles), x)
    scale = maybe_map(data.draw, data.draw(scales), x, positive=True)
    backend = data.draw(st.sampled_from(["auto", "torch", "numba"]))
    out = contract(lambda: ifd.ifd_filter2d(x, gauss, angle=angle, scale=scale, backend=backend),
                   "image", "angle", "scale", "backend")
    if out is None:
        return
    assert valid(x) or (isinstance(x, torch.Tensor) and x.dtype in (torch.float16, torch.bfloat16)), "accepted bad input"
    assert out.shape == x.shape and out.dtype == x.dtype
    if x.dtype in (torch.float32, torch.float64):
        assert torch.isfinite(out).all(), "NaN/Inf out of a finite image"


@fuzz(40)
@given(data=st.data())
def test_module_prefilter_filter_sample_contract(family, data):
    x = data.draw(images(max_side=9))
    layer = ifd.IFDFilter2d(family, backend=data.draw(st.sampled_from(["auto", "torch"])))
    lo = data.draw(st.sampled_from([0.5, 1.0, 1e-3, -1.0]))
    pre = contract(lambda: layer.prefilter(x, (lo, 2.0) if data.draw(st.booleans()) else lo), "image", "scale_range")
    if pre is None:
        return
    B = x.shape[0]
    n = data.draw(st.integers(0, 6))
    points = torch.rand(B, n, 2, dtype=torch.float64) * 20 - 5 if data.draw(st.booleans()) else [[0.0, 0.0]]
    per_point = data.draw(st.sampled_from(["float", "map", "bad"]))
    if per_point == "map" and isinstance(points, torch.Tensor):
        param = torch.rand(B, n, dtype=torch.float64) * 2
        scale = torch.rand(B, n, dtype=torch.float64) + 1.0
    elif per_point == "bad":
        param, scale = 5.0, torch.ones(3, dtype=torch.float64)
    else:
        param, scale = data.draw(st.floats(-1.0, 3.0)), 1.0
    out = contract(lambda: layer.sample(points, angle=data.draw(angles), scale=scale, param=param),
                   "points", "angle", "scale", "param")
    if out is not None:
        assert out.shape == (B, x.shape[1], n)
        if x.dtype in (torch.float32, torch.float64):
            assert torch.isfinite(out).all()


@fuzz(15)
@given(data=st.data())
def test_decompose2d_contract(data):
    kind = data.draw(st.sampled_from(["tensor"] * 8 + ["numpy", "list", "3d", "int", "complex", "even"]))
    ky, kx = data.draw(st.sampled_from([1, 3, 5, 7])), data.draw(st.sampled_from([1, 3, 5, 9]))
    seed = data.draw(st.integers(0, 2**16))
    k = torch.randn(ky, kx, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    k = k.abs() if data.draw(st.booleans()) else k
    k = k * 10.0 ** data.draw(st.integers(-300, 300))
    if data.draw(st.integers(0, 9)) == 0:
        k.view(-1)[0] = data.draw(st.sampled_from([math.nan, math.inf, 0.0]))
    if data.draw(st.integers(0, 9)) == 0:
        k = torch.zeros_like(k)
    kernel = {"tensor": k, "numpy": k.numpy(), "list": k.tolist(), "3d": k[None], "int": k.long(),
              "complex": k.to(torch.complex128), "even": torch.ones(4, 3)}[kind]
    terms = data.draw(st.sampled_from([1, 4, 4, 4, np.int64(6), 0, -3, 2.5, True, "8"]))
    prune = data.draw(st.sampled_from([1e-3] * 4 + [0.0, 0.5, 1.0, -1.0, math.nan]))
    ridge = data.draw(st.sampled_from([1e-10] * 4 + [0.0, math.nan, -1.0, 1e10]))
    dec = contract(lambda: ifd.decompose2d(kernel, terms=terms, prune=prune, ridge=ridge),
                   "kernel", "terms", "prune", "ridge")
    if dec is None:
        return
    assert 1 <= dec.num_terms <= int(terms)
    # (the error may exceed 1: the moments are matched exactly, a constraint a zero fit does not meet)
    assert torch.isfinite(dec.weights).all() and math.isfinite(dec.kernel_error)


# ------------------------------------------------------------------------------------------------
# contract: kernels, derivatives, smoothing
# ------------------------------------------------------------------------------------------------
sigmas = st.one_of(st.floats(0.3, 12.0), st.floats(0.3, 12.0), st.floats(1e-300, 0.3),
                   st.sampled_from([5e-324, 0.0, -1.0, math.nan, math.inf, 1e9, 1e300]))
sizes = st.sampled_from([None] * 6 + [1, 5, 9, 4, 0, -3, 10**9 + 1, 2.0, np.int64(7)])
kernel_dtypes = st.sampled_from([torch.float64] * 3 + [torch.float32] * 2 + [torch.float16, torch.int64, "float32", None])


@fuzz(60)
@given(which=st.sampled_from(["gauss", "deriv", "disk", "box", "line"]), a=sigmas, b=st.one_of(st.none(), sigmas),
       size=sizes, dtype=kernel_dtypes, angle=angles, order=st.sampled_from(["x", "y", "xx", "xy", "yy", "z", 2]))
def test_kernel_constructors_contract(which, a, b, size, dtype, angle, order):
    t = time.perf_counter()
    make = {
        "gauss": lambda: ifd.anisotropic_gaussian(a, b, size=size, dtype=dtype, angle=angle),
        "deriv": lambda: ifd.gaussian_derivative(a, b, order=order, size=size, dtype=dtype, angle=angle),
        "disk": lambda: ifd.disk(a, size=size, dtype=dtype),
        "box": lambda: ifd.box(a, b, size=size, dtype=dtype),
        "line": lambda: ifd.motion_line(a, angle=angle, thickness=b if b is not None else 1.0, size=size, dtype=dtype),
    }[which]
    k = contract(make, "sigma", "radius", "width", "height", "length", "thickness", "size", "dtype", "angle", "order",
                 "kernel", "disk", "box", "motion_line")
    assert time.perf_counter() - t < 20.0
    if k is None:
        return
    assert k.dim() == 2 and k.shape[0] % 2 == 1 and k.shape[1] % 2 == 1 and k.dtype == dtype
    assert torch.isfinite(k).all()
    if which != "deriv":
        assert abs(float(k.double().sum()) - 1.0) < 1e-2  # unit sum (up to half precision)


@fuzz(50)
@given(data=st.data())
def test_hessian_and_structure_tensor_contract(data):
    x = data.draw(images(max_side=10))
    sigma = data.draw(sigmas)
    border = data.draw(st.sampled_from(["reflect", "reflect", "replicate", "constant", "circular", "mirror"]))
    which = data.draw(st.sampled_from(["hessian", "structure", "ifd"]))
    call = {
        "hessian": lambda: ifd.hessian(x, sigma=sigma, border_type=border),
        "structure": lambda: ifd.structure_tensor(x, sigma=sigma, rho=1.0, border_type=border),
        "ifd": lambda: ifd.ifd_hessian(x, sigma=maybe_map(data.draw, sigma, x, positive=True)),
    }[which]
    out = contract(call, "image", "sigma", "border_type", "truncate")
    if out is None or on_meta(x):
        return
    assert isinstance(x, torch.Tensor) and out.shape[-2:] == x.shape[-2:] and out.shape[2] == 3
    if valid(x) and x.dtype == torch.float64 and float(x.abs().max()) < 1e100:
        assert torch.isfinite(out).all()


@fuzz(30)
@given(data=st.data())
def test_anisotropic_smooth_contract(data):
    x = data.draw(images(max_side=14, dtypes=(torch.float32, torch.float64, torch.int32, torch.complex64)))
    noise = data.draw(st.sampled_from([None, None, 0.05, 0.2, 0.0, -1.0, math.nan, torch.tensor([math.nan]),
                                       torch.tensor([0.1])]))
    scale = data.draw(st.sampled_from([1.0, 1.0, 0.5, 3.0, 0.0, math.inf]))
    strength = data.draw(st.sampled_from([1.0, 1.0, 0.0, 4.0, -1.0]))
    out = contract(lambda: ifd.anisotropic_smooth(x, scale=scale, strength=strength, noise_sigma=noise),
                   "image", "noise_sigma", "scale", "strength")
    if out is None:
        return
    assert valid(x) and out.shape == x.shape and out.dtype == x.dtype and torch.isfinite(out).all()


# ------------------------------------------------------------------------------------------------
# the denoiser across dtypes and value scales (issue 21, findings 3 and 4)
# ------------------------------------------------------------------------------------------------
_ULP = {torch.float16: 2.0**-10, torch.bfloat16: 2.0**-7, torch.float32: 2.0**-23, torch.float64: 2.0**-52}


@fuzz(8)
@given(dtype=st.sampled_from([torch.float16, torch.bfloat16, torch.float32, torch.float64]),
       exponent=st.floats(-8.0, 8.0), channels=st.sampled_from([1, 3]), given_sigma=st.booleans(),
       seed=st.integers(0, 2**16))
def test_denoise_across_dtypes_and_scales(dtype, exponent, channels, given_sigma, seed):
    """``denoise(v)`` for a 32x32 image stored in ``dtype`` at scale ``s = 10**exponent``: finite, and
    ``denoise(v) / s`` equal to the float64 denoiser on the unit-scale values ``v / s`` (the oracle)
    to 1e-4 relative, or to one rounding of ``dtype``; or a clear error naming the image (e.g. a
    float16 image scaled past 65504 is infinite)."""
    s = 10.0**exponent
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(0, 1, 32, dtype=torch.float64), torch.linspace(0, 1, 32, dtype=torch.float64),
                          indexing="ij")
    clean = (0.3 + 0.4 * (x > 0.5) + 0.1 * torch.sin(9 * y)).expand(1, channels, 32, 32)
    v = ((clean + 0.05 * torch.randn(clean.shape, generator=g, dtype=torch.float64)) * s).to(dtype)
    sigma = 0.05 * s if given_sigma else None
    out = contract(lambda: ifd.denoise(v, sigma=sigma, tile_size=None), "image", "sigma")
    if out is None:
        assert not bool(torch.isfinite(v).all()) or (sigma is not None and sigma > 0 and not math.isfinite(sigma))
        return
    assert out.dtype == dtype and out.shape == v.shape and bool(torch.isfinite(out).all())
    unit = v.to(torch.float64) / s
    ref = ifd.denoise(unit, sigma=None if sigma is None else 0.05, tile_size=None)
    top = float(ref.abs().max())
    err = float((out.to(torch.float64) / s - ref).abs().max())
    assert err <= max(1e-4, 2 * _ULP[dtype]) * top, (err / top, dtype, s)


# ------------------------------------------------------------------------------------------------
# invariants on random valid input
# ------------------------------------------------------------------------------------------------
@st.composite
def valid_case(draw, max_side=10):
    B, C = draw(st.integers(1, 2)), draw(st.integers(1, 2))
    H, W = draw(st.integers(1, max_side)), draw(st.integers(1, max_side))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    x = torch.rand(B, C, H, W, generator=g, dtype=torch.float64)
    angle = (torch.rand(B, 1, H, W, generator=g, dtype=torch.float64) - 0.5) * draw(st.sampled_from([1.0, 10.0, 2e3]))
    scale = 0.4 + torch.rand(B, 1, H, W, generator=g, dtype=torch.float64) * draw(st.sampled_from([0.0, 1.0, 3.0]))
    if draw(st.booleans()):
        angle, scale = float(angle.view(-1)[0]), float(scale.view(-1)[0])
    return x, angle, scale


@fuzz(20)
@given(case=valid_case(), value=st.floats(-1e6, 1e6), backend=st.sampled_from(["torch", "numba"]))
def test_a_normalised_filter_keeps_a_constant_image_constant(gauss, case, value, backend):
    x, angle, scale = case
    const = torch.full_like(x, value)
    out = ifd.ifd_filter2d(const, gauss, angle=angle, scale=scale, backend=backend)
    assert (out - value).abs().max() <= 1e-9 * max(1.0, abs(value))


@fuzz(20)
@given(case=valid_case(), a=st.floats(-1e3, 1e3), b=st.floats(-1e3, 1e3), backend=st.sampled_from(["torch", "numba"]))
def test_filtering_is_linear(gauss, case, a, b, backend):
    x, angle, scale = case
    y = torch.rand(x.shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    f = lambda img: ifd.ifd_filter2d(img, gauss, angle=angle, scale=scale, backend=backend)  # noqa: E731
    lhs, rhs = f(a * x + b * y), a * f(x) + b * f(y)
    assert (lhs - rhs).abs().max() <= 1e-11 * (abs(a) + abs(b) + 1.0)


@fuzz(20)
@given(case=valid_case(), turns=st.integers(1, 3), backend=st.sampled_from(["torch", "numba"]))
def test_quarter_turns_of_image_and_angle_commute(gauss, case, turns, backend):
    """rot90 maps pixel (x, y) to (y, W - 1 - x): a rotation by -pi/2 in the library's frame (x toward
    y), so the rotated image is filtered at angle - turns * pi/2."""
    x, angle, scale = case

    def rot(t):
        return torch.rot90(t, turns, dims=(-2, -1)) if isinstance(t, torch.Tensor) else t

    out = ifd.ifd_filter2d(x, gauss, angle=angle, scale=scale, backend=backend)
    turned = ifd.ifd_filter2d(rot(x), gauss, angle=rot(angle) - turns * math.pi / 2, scale=rot(scale), backend=backend)
    assert (turned - rot(out)).abs().max() < 1e-9


@fuzz(20)
@given(case=valid_case(), param=st.floats(0.0, 2.0))
def test_numba_and_torch_backends_agree(family, case, param):
    x, angle, scale = case
    a = ifd.ifd_filter2d(x, family, angle=angle, scale=scale, param=param, backend="numba")
    b = ifd.ifd_filter2d(x, family, angle=angle, scale=scale, param=param, backend="torch")
    assert (a - b).abs().max() < 1e-10


@fuzz(20)
@given(case=valid_case(), turns=st.integers(-10**5, 10**5))
def test_angles_act_modulo_two_pi(gauss, case, turns):
    x, angle, scale = case
    a = ifd.ifd_filter2d(x, gauss, angle=angle, scale=scale)
    b = ifd.ifd_filter2d(x, gauss, angle=angle + 2 * math.pi * turns, scale=scale)
    assert (a - b).abs().max() < 1e-9 * (1 + abs(turns)) + 1e-10


# ------------------------------------------------------------------------------------------------
# files: truncated, corrupted, empty, wrong-format and forged headers fail fast and clearly
# ------------------------------------------------------------------------------------------------
def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _forged_files(folder):
    """Files whose headers declare 200 000 x 100 000 pixels (tens of GiB) in a few hundred bytes."""
    W, H = 200000, 100000
    png = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0)) + \
        _png_chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + _png_chunk(b"IEND", b"")
    (folder / "forged.png").write_bytes(png)
    (folder / "forged.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y %d +X %d\n" % (H, W) + b"\x02\x02" * 40)
    write_envmap(folder / "small.exr", torch.rand(3, 4, 8))
    raw = bytearray((folder / "small.exr").read_bytes())
    for name in (b"dataWindow\x00box2i\x00", b"displayWindow\x00box2i\x00"):
        i = raw.index(name) + len(name) + 4
        raw[i:i + 16] = struct.pack("<4i", 0, 0, W - 1, H - 1)
    (folder / "forged.exr").write_bytes(bytes(raw))
    (folder / "forged.binary").write_bytes(struct.pack("<3i", 4096, 4096, 4096) + b"\x00" * 64)
    return ["forged.png", "forged.hdr", "forged.exr", "forged.binary"]


def _load(path):
    name = path.name
    if name.endswith(".binary"):
        return read_merl(path)
    if name.endswith((".exr", ".hdr")):
        return read_envmap(path)
    return read_image(path)[0]


def test_forged_headers_are_refused_without_allocating(tmp_path):
    import resource

    for name in _forged_files(tmp_path):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        with pytest.raises(ValueError, match="limit|declares|invalid dimensions|malformed"):
            _load(tmp_path / name)
        assert time.perf_counter() - t < 5.0
        grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        assert grown < 200, f"{name}: peak RSS grew by {grown:.0f} MiB"


@pytest.fixture(scope="module")
def good_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz_files")
    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 3, 9, 11, generator=g)
    for name, bits in (("a.png", 8), ("b.png", 16), ("c.jpg", 8), ("d.tif", 16)):
        write_image(folder / name, img, bit_depth=bits)
    env = torch.rand(3, 8, 16, generator=g) * 10
    write_envmap(folder / "e.exr", env)
    write_envmap(folder / "f.hdr", env)
    write_merl(folder / "g.binary", torch.rand(3, 2, 2, 4, generator=g, dtype=torch.float64))
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@fuzz(60)
@given(data=st.data())
def test_damaged_files_give_clear_errors_quickly(tmp_path_factory, good_files, data):
    name = data.draw(st.sampled_from(sorted(good_files)))
    raw = bytearray(good_files[name])
    damage = data.draw(st.sampled_from(["truncate", "flip", "empty", "junk", "swap_format"]))
    if damage == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif damage == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] ^= 1 << data.draw(st.integers(0, 7))
    elif damage == "empty":
        raw = bytearray()
    elif damage == "junk":
        raw = bytearray(data.draw(st.binary(min_size=1, max_size=200)))
    else:  # another format's bytes under this name
        raw = bytearray(good_files[data.draw(st.sampled_from(sorted(good_files)))])
    path = tmp_path_factory.mktemp("damaged") / name
    path.write_bytes(bytes(raw))
    t = time.perf_counter()
    try:
        out = _load(path)
    except ValueError as e:  # ImageReadError is a ValueError
        assert str(path) in str(e) or path.name in str(e), f"the error does not name the file: {e}"
        out = None
    assert time.perf_counter() - t < 10.0
    if out is not None:  # a flip inside compressed data may decode (JPEG has no checksum): a sane image
        assert out.dim() in (3, 4) and torch.isfinite(out).all()
        if not name.endswith((".exr", ".hdr", ".binary")):
            assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
