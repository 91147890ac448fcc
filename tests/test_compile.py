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
