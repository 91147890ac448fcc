"""torch.compile keeps the fused kernels (torch_ifd._ops, torch_ifd.planar._ops, ...).

Under ``torch.compile(fullgraph=True)`` the numba kernels run as custom ops. The oracles: the eager
torch path (``grid_sample``, an independent implementation of the same sums) for the values, and
finite differences (``torch.autograd.gradcheck``, float64) for the gradients, whose formulas
recompute the torch path. ``torch.library.opcheck`` checks each op's fake implementation and
autograd registration against its real one. Sizes are tiny: compiling dominates the run time.
"""
import warnings

import pytest
import torch
import torch._dynamo
from torch._dynamo.utils import counters

import torch_ifd as ifd
from torch_ifd.planar import _ops as planar_ops

#: the gradient checks trace with dynamo and AOTAutograd (what the ops' autograd formulas meet)
#: but skip inductor's code generation, which the value checks cover and which costs minutes here
GRAD_BACKEND = "aot_eager"


def compiled_without_breaks(fn, *args):
    """``fn(*args)`` compiled with fullgraph=True; asserts no graph break and no warning."""
    torch._dynamo.reset()
    counters.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = torch.compile(fn, fullgraph=True)(*args)
    assert not counters["graph_break"], dict(counters["graph_break"])
    # torch's own deprecation notices (inductor internals) are not ours to fix
    shown = [w for w in caught if not issubclass(w.category, DeprecationWarning)]
    assert not shown, [str(w.message) for w in shown]
    return out


@pytest.fixture(scope="module")
def small_dec():
    return ifd.decompose2d(ifd.anisotropic_gaussian(3.0, 1.5), terms=6)


def test_ifd_filter2d_fullgraph_matches_eager(small_dec, one_thread):
    torch.manual_seed(0)
    x = torch.rand(2, 3, 20, 24)
    angle = torch.rand(2, 1, 20, 24) * 3
    layer = ifd.IFDFilter2d(small_dec)

    def both_paths(x, angle):  # per-pixel angle (gather op) and a constant transform (shift op)
        return layer(x, angle=angle), layer(x, angle=0.7, scale=1.3)

    got = compiled_without_breaks(both_paths, x, angle)
    torch_layer = ifd.IFDFilter2d(small_dec, backend="torch")
    want = (torch_layer(x, angle=angle), torch_layer(x, angle=0.7, scale=1.3))
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.dtype == w.dtype
        assert float((g - w).abs().max()) < 1e-6


def test_ifd_filter2d_compiled_gradients_match_finite_differences(small_dec, one_thread):
    torch.manual_seed(1)
    x = torch.rand(1, 2, 9, 10, dtype=torch.float64, requires_grad=True)
    angle = (torch.rand(1, 1, 9, 10, dtype=torch.float64) * 3).requires_grad_()
    layer = ifd.IFDFilter2d(small_dec, learnable_weights=True).double()

    def filtered(x, angle, weights):
        return ifd.ifd_filter2d(x, layer._dec(), angle, weights=weights) + ifd.ifd_filter2d(
            x, layer._dec(), 0.4, 1.2, weights=weights)

    torch._dynamo.reset()
    compiled = torch.compile(filtered, fullgraph=True, backend=GRAD_BACKEND)
    weights = layer.weights.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(compiled, (x, angle, weights), eps=1e-6, atol=1e-6)


def test_planar_ops_pass_opcheck(small_dec):
    torch.manual_seed(2)
    x = torch.rand(1, 2, 7, 8, dtype=torch.float64)
    pre = ifd.planar.filter.prefilter_stack(x, small_dec, (1.0, 1.5))
    s = small_dec.offsets.shape[0]
    N = 7 * 8
    cx = torch.arange(8.0, dtype=torch.float64).repeat(7)
    cy = torch.arange(7.0, dtype=torch.float64).repeat_interleave(8)
    frames = torch.stack([cx, cy, torch.rand(N, dtype=torch.float64), torch.rand(N, dtype=torch.float64),
                          torch.rand(N, dtype=torch.float64), torch.zeros(N, dtype=torch.float64)])[:, None]
    tables = torch.rand(3, s, dtype=torch.float64)
    tables[:2] = small_dec.offsets.t()
    weights = small_dec.weights.reshape(-1).double().clone().requires_grad_()
    stack = pre.stack.detach().requires_grad_()
    torch.library.opcheck(planar_ops.gather, (stack, frames.requires_grad_(), tables, weights, None, None),
                          dict(quadratic=False, tile_h=7, tile_w=8))
    torch.library.opcheck(planar_ops.shift, (stack, tables, weights[None].detach().requires_grad_(), None, None),
                          dict(angle=0.3, scale=1.2, per_octave=pre.per_octave, scale_ref=pre.scale_ref,
                               quadratic=False))


def test_dct_shrink_fullgraph_matches_eager_and_gradients(one_thread):
    from torch_ifd import _shrink_ops
    from torch_ifd.shrinkage import dct_shrink

    torch.manual_seed(3)
    y = torch.rand(2, 1, 14, 15, dtype=torch.float64)
    guide = torch.rand(2, 1, 14, 15, dtype=torch.float64)
    psd, level = torch.ones(2, 8, 8, dtype=torch.float64), torch.full_like(y, 0.01)

    def wiener(y, guide):
        out, div = dct_shrink(y, guide, psd=psd, level=level, divergence=True)
        return out, div

    got = compiled_without_breaks(wiener, y, guide)
    want = dct_shrink(y, guide, psd=psd, level=level, divergence=True, backend="torch")
    for g, w in zip(got, want):
        assert float((g - w).abs().max()) < 1e-10
    compiled = torch.compile(lambda y, guide: wiener(y, guide)[0], fullgraph=True, backend=GRAD_BACKEND)
    assert torch.autograd.gradcheck(compiled, (y.requires_grad_(), guide.requires_grad_()), eps=1e-6, atol=1e-6)
    plane = torch.rand(1, 1, 11, 12, dtype=torch.float64, requires_grad=True)
    torch.library.opcheck(_shrink_ops.dct_shrink, (plane, None, psd[:1], torch.full_like(plane, 0.01)),
                          dict(step=4, threshold=2.7, divergence=False))


def test_spherical_ifd_fullgraph_matches_eager_and_gradients(one_thread):
    from torch_ifd.sphere import GGX, SphericalIFD, sphere_gbuffer

    torch.manual_seed(4)
    env = torch.rand(3, 16, 32, dtype=torch.float64) + 0.1
    shader = SphericalIFD(GGX(0.4), order=3, lights=2, view_samples=8).prefilter(env)
    gb = sphere_gbuffer(8, dtype=torch.float64)
    got = compiled_without_breaks(shader, gb["normal"], gb["view"])
    torch_shader = SphericalIFD(GGX(0.4), order=3, lights=2, view_samples=8, backend="torch").prefilter(env)
    want = torch_shader(gb["normal"], gb["view"])
    assert float((got - want).abs().max()) < 1e-6
    # a gradient is needed: the traced torch path
    view = gb["view"][..., 2:6, 2:6].contiguous().requires_grad_()
    normal = gb["normal"][..., 2:6, 2:6].contiguous()
    compiled = torch.compile(lambda view: shader(normal, view), fullgraph=True, backend=GRAD_BACKEND)
    assert torch.autograd.gradcheck(compiled, (view,), eps=1e-6, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# the denoiser (torch_ifd._denoise_ops: units, noise models and coarse spectra as custom ops)
# ------------------------------------------------------------------------------------------------
def noisy_ramp(batch: int, channels: int, side: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    clean = torch.linspace(0.1, 0.9, side, dtype=dtype).expand(batch, channels, side, side)
    return (clean + 0.05 * torch.randn(batch, channels, side, side, generator=g, dtype=dtype)).contiguous()


def test_denoise_fullgraph_matches_eager(one_thread):
    # 136 px: enough blocks for an estimated model (a smaller image falls back to white noise, with a notice)
    x = noisy_ramp(1, 3, 136, seed=5)
    got = compiled_without_breaks(ifd.denoise, x)
    model = ifd.denoising.noise_models(x)[0]
    assert model.method == "estimated" and model.intensity.numel() > 1  # the intensity-dependent level
    want = ifd.denoise(x)
    assert got.shape == want.shape and got.dtype == want.dtype
    assert float((got - want).abs().max()) < 1e-6


def _denoise_variants():
    from torch_ifd.noise import NoiseModel

    camera = NoiseModel.poisson_gaussian(0.01, 0.0004)
    eight_bit = (noisy_ramp(1, 3, 72, 11).clamp(0, 1) * 255).round().to(torch.uint8)
    return {
        "uint8": (lambda x: ifd.denoise(x), (noisy_ramp(1, 3, 72, 6).clamp(0, 1) * 255).round().to(torch.uint8)),
        "units x1000, white": (lambda x: ifd.denoise(x, noise="white"), noisy_ramp(1, 3, 72, 7) * 1000),
        "camera model, float16": (lambda x: ifd.denoise(x, noise=camera), noisy_ramp(1, 3, 72, 8).half()),
        "sigma per image, gray": (lambda x: ifd.denoise(x, sigma=torch.tensor([0.05, 0.02])), noisy_ramp(2, 1, 72, 9)),
        "tiles, uint8 out": (lambda x: ifd.denoise(x, tile_size=64, out=torch.empty(x.shape, dtype=torch.uint8)),
                             noisy_ramp(1, 3, 72, 10)[..., :64, :]),
        "noiseless model": (lambda x: ifd.denoise(x, sigma=0.0), noisy_ramp(1, 3, 72, 11)),
        "noiseless model, uint8": (lambda x: ifd.denoise(x, sigma=0.0), eight_bit),
        "strength 0, uint8 into uint16": (
            lambda x: ifd.denoise(x, strength=0.0, out=torch.empty(x.shape, dtype=torch.uint16)), eight_bit),
        "Denoiser module": (ifd.Denoiser(strength=1.5), noisy_ramp(1, 3, 160, 12, torch.float64)),
    }


@pytest.mark.parametrize("case", list(_denoise_variants()))
def test_denoise_compiled_variants_match_eager(case, one_thread):
    # every branch of the traced route (units, dtypes, given models, tiles, out, the pass-through);
    # aot_eager runs the traced graph op by op, so the result has the eager bits
    fn, x = _denoise_variants()[case]
    torch._dynamo.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ifd.noise.NoiseNotice)  # 72 px images fall back to white noise
        got = torch.compile(fn, fullgraph=True, backend=GRAD_BACKEND)(x)
        want = fn(x)
    assert got.dtype == want.dtype and torch.equal(got, want)


def test_denoise_compiled_for_a_second_size_matches_eager(one_thread):
    # the second size recompiles with symbolic shapes (dynamo's automatic dynamic shapes): the ops'
    # fake implementations and the traced route take them
    compiled = torch.compile(ifd.denoise, fullgraph=True, backend=GRAD_BACKEND)
    torch._dynamo.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ifd.noise.NoiseNotice)
        for side in (72, 88):
            x = noisy_ramp(1, 3, side, seed=side)
            assert torch.equal(compiled(x), ifd.denoise(x))


def test_denoise_compiled_fallback_warns_like_eager(one_thread):
    x = noisy_ramp(1, 3, 40, seed=13)
    torch._dynamo.reset()
    with pytest.warns(ifd.noise.NoiseNotice, match="too small to estimate a noise model") as caught:
        torch.compile(ifd.denoise, fullgraph=True, backend=GRAD_BACKEND)(x)
    with pytest.warns(ifd.noise.NoiseNotice) as eager:
        ifd.denoise(x)
    assert str(caught[-1].message) == str(eager[0].message)


def test_denoise_compiled_gradients(one_thread):
    # the noise model is fixed (estimated from the detached image), as in eager: with a given model
    # the compiled denoiser's gradient is that of finite differences, and with an estimated one it is eager's
    from torch_ifd.noise import NoiseModel

    camera = NoiseModel.poisson_gaussian(0.01, 0.0004)  # a level that depends on the estimate's intensity
    x = noisy_ramp(1, 3, 8, seed=14, dtype=torch.float64).requires_grad_()
    torch._dynamo.reset()
    compiled = torch.compile(lambda x: ifd.denoise(x, noise=camera), fullgraph=True, backend=GRAD_BACKEND)
    assert torch.autograd.gradcheck(compiled, (x,), eps=1e-6, atol=1e-6, fast_mode=True)
    y = noisy_ramp(1, 3, 24, seed=15, dtype=torch.float64).requires_grad_()
    weights = torch.randn(y.shape, generator=torch.Generator().manual_seed(16), dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ifd.noise.NoiseNotice)
        want, = torch.autograd.grad((ifd.denoise(y) * weights).sum(), y)
        compiled = torch.compile(ifd.denoise, fullgraph=True, backend=GRAD_BACKEND)
        got, = torch.autograd.grad((compiled(y) * weights).sum(), y)
    assert float((got - want).abs().max()) < 1e-10


def test_denoise_ops_pass_opcheck():
    from torch_ifd import _denoise_ops

    x = noisy_ramp(2, 3, 136, seed=17, dtype=torch.float64)
    torch.library.opcheck(_denoise_ops.unit_factors, (x * 100,))
    torch.library.opcheck(_denoise_ops.estimated_noise, (x,), dict(white=False))
    torch.library.opcheck(_denoise_ops.estimated_noise, (x,), dict(white=True))
    psd = torch.rand(4, 8, 8, dtype=torch.float64) + 0.5
    torch.library.opcheck(_denoise_ops.downsampled_spectra, (psd,), dict(scales=3))


def test_denoise_steered_pilot_runs_eagerly_under_compile(one_thread):
    x = noisy_ramp(1, 3, 40, seed=18)

    def steered(x):
        return ifd.denoise(x, sigma=0.05, pilot="ifd")

    torch._dynamo.reset()
    assert torch.equal(torch.compile(steered, backend=GRAD_BACKEND)(x), steered(x))  # a graph break, eager inside
    torch._dynamo.reset()
    with pytest.raises(torch._dynamo.exc.Unsupported, match=r"pilot='ifd'\) does not compile"):
        torch.compile(steered, fullgraph=True, backend=GRAD_BACKEND)(x)
