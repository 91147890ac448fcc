"""IFD filtering machinery (torch_ifd.planar.filter).

The oracle here is independent of any fitting: a decomposition *is* a mixture of displaced
Gaussians, so its exact transformed version is analytic, and the exact per-pixel correlation is
computed by brute force in float64. End-to-end accuracy with fitted analytic filters is in
tests/test_accuracy2d.py.
"""
import math
from dataclasses import dataclass

import numpy as np
import pytest
import skimage.data
import torch

import torch_ifd as ifd
from torch_ifd.planar.filter import filter_prefiltered, prefilter_stack


@dataclass
class Mixture:
    """A hand-made decomposition: sum_i w_i G_{sigma[l_i]}(y - d_i)."""

    weights: torch.Tensor
    offsets: torch.Tensor
    levels: torch.Tensor
    level_sigmas: torch.Tensor


def random_mixture(s=12, family=1, seed=0, spread=10.0, normalise=True):
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(family, s, generator=g, dtype=torch.float64) + 0.2
    if normalise:
        w = w / w.sum(1, keepdim=True)
    off = (torch.rand(s, 2, generator=g, dtype=torch.float64) - 0.5) * spread
    lev = torch.randint(0, 3, (s,), generator=g)
    return Mixture(w[0] if family == 1 else w, off, lev, torch.tensor([3.0, 1.8, 1.1], dtype=torch.float64))


def camera_patch(h=36, w=40, y=220, x=180):
    return torch.from_numpy(skimage.data.camera()[y:y + h, x:x + w].astype(np.float64) / 255)[None, None]


def smooth_maps(h, w):
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    angle = (0.4 + 0.05 * xx - 0.03 * yy)[None, None]
    scale = (1.0 + 0.25 * torch.sin(xx / 7.0) * torch.cos(yy / 9.0))[None, None]
    param = (1.0 + 0.9 * torch.sin(xx / 5.0 + yy / 11.0))[None, None]
    return angle, scale, param


def exact_mixture_filter(img, mix, angle, scale, weights=None, R=22):
    """Brute-force F(x) = sum_y f(y) g_{T_x}(y - x) with the analytic transformed mixture."""
    B, C, H, W = img.shape
    pad = torch.nn.functional.pad(img, (R, R, R, R), mode="reflect")
    patches = torch.nn.functional.unfold(pad[:1, :1], 2 * R + 1)[0].t()  # (HW, K*K)
    ry, rx = torch.meshgrid(torch.arange(-R, R + 1.0, dtype=torch.float64), torch.arange(-R, R + 1.0, dtype=torch.float64), indexing="ij")
    rx, ry = rx.reshape(1, -1), ry.reshape(1, -1)
    a, k = angle.reshape(-1, 1), scale.reshape(-1, 1)
    c, s = torch.cos(a), torch.sin(a)
    w = mix.weights if weights is None else weights  # (s,) or (HW, s)
    g = torch.zeros_like(patches)
    for i in range(mix.offsets.shape[0]):
        o = mix.offsets[i]
        sg = mix.level_sigmas[mix.levels[i]] * k
        ox, oy = k * (c * o[0] - s * o[1]), k * (s * o[0] + c * o[1])
        wi = w[i] if w.dim() == 1 else w[:, i:i + 1]
        g = g + wi * torch.exp(-((rx - ox) ** 2 + (ry - oy) ** 2) / (2 * sg * sg)) / (2 * math.pi * sg * sg)
    return (patches * g).sum(1).reshape(H, W)


def psnr(a, b, crop=6, peak=1.0):
    e = (a - b)[..., crop:-crop, crop:-crop]
    return 20 * math.log10(peak / float(e.pow(2).mean().sqrt()))


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_per_pixel_angle_and_scale_match_brute_force(backend):
    img = camera_patch()
    mix = random_mixture()
    angle, scale, _ = smooth_maps(*img.shape[-2:])
    out = ifd.ifd_filter2d(img, mix, angle, scale, backend=backend)
    ref = exact_mixture_filter(img, mix, angle, scale)
    assert psnr(out[0, 0], ref) > 60.0


def test_constant_transform_matches_brute_force():
    img = camera_patch()
    mix = random_mixture(seed=3)
    H, W = img.shape[-2:]
    out = ifd.ifd_filter2d(img, mix, angle=-1.1, scale=1.4)
    ref = exact_mixture_filter(img, mix, torch.full((1, 1, H, W), -1.1, dtype=torch.float64), torch.full((1, 1, H, W), 1.4, dtype=torch.float64))
    assert psnr(out[0, 0], ref) > 60.0


def test_family_param_map_matches_brute_force():
    img = camera_patch()
    fam = random_mixture(family=3, seed=5)
    angle, scale, param = smooth_maps(*img.shape[-2:])
    out = ifd.ifd_filter2d(img, fam, angle, scale, param=param)
    p = param.reshape(-1)
    p0 = p.floor().clamp(0, 2).long()
    p1 = (p0 + 1).clamp(max=2)
    t = (p - p0).unsqueeze(1)
    wpix = (1 - t) * fam.weights[p0] + t * fam.weights[p1]
    ref = exact_mixture_filter(img, fam, angle, scale, weights=wpix)
    assert psnr(out[0, 0], ref) > 60.0


@pytest.mark.parametrize("channels", [1, 2, 3, 5])  # 1, 2: the block kernel; 3, 5: the point kernel (5: its
# channels in two groups, of three and two)
@pytest.mark.parametrize("interpolation", ["linear", "quadratic"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_numba_and_torch_paths_agree(dtype, interpolation, channels):
    img = torch.rand(2, channels, 21, 26, dtype=dtype)
    fam = random_mixture(family=2, seed=1, spread=30.0)
    angle, scale, param = (m.to(dtype) for m in smooth_maps(21, 26))
    param = param.clamp(0, 1)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for kw in (dict(angle=angle, scale=scale, param=param), dict(angle=angle, scale=1.3, param=0.25), dict(angle=0.7, scale=0.8, param=0.6)):
        a = ifd.ifd_filter2d(img, fam, backend="torch", interpolation=interpolation, **kw)
        b = ifd.ifd_filter2d(img, fam, backend="numba", interpolation=interpolation, **kw)
        assert (a - b).abs().max() < tol


def _grid_sample_lookups(stack, ax, ay, zs, param, ox, oy, tz, weights):
    """Oracle for the block kernel: every term of every pixel read with torch's 3D ``grid_sample``
    (reflection padding, align_corners) in float64, weighted by the member-mixed term weights."""
    B, J, H, W, C = stack.shape
    vol = torch.from_numpy(stack).double().permute(0, 4, 1, 2, 3)  # (B, C, J, H, W)
    _, h, w = ax.shape
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    a, s_, z, p = (torch.from_numpy(np.broadcast_to(m, (B, h, w)).copy()).double() for m in (ax, ay, zs, param))
    P = weights.shape[0]
    p0 = p.floor().clamp(0, P - 1)
    t = (p - p0).clamp(0, 1)
    p0 = p0.long()
    p1 = (p0 + 1).clamp(max=P - 1)
    wt = torch.from_numpy(weights).double()
    out = torch.zeros(B, C, h, w, dtype=torch.float64)
    for i in range(len(ox)):
        px = xx + a * float(ox[i]) - s_ * float(oy[i])
        py = yy + s_ * float(ox[i]) + a * float(oy[i])
        pz = (float(tz[i]) + z).clamp(0, J - 1)
        norm = [(px * 2 / (W - 1) - 1) if W > 1 else px * 0, (py * 2 / (H - 1) - 1) if H > 1 else py * 0,
                (pz * 2 / (J - 1) - 1) if J > 1 else pz * 0]
        grid = torch.stack(norm, -1)[:, None]  # (B, 1, h, w, 3)
        vals = torch.nn.functional.grid_sample(vol, grid, mode="bilinear", padding_mode="reflection",
                                               align_corners=True)[:, :, 0]
        wpix = (1 - t) * wt[p0, i] + t * wt[p1, i]
        out += vals * wpix[:, None]
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(2, 3, 37, 45, 3), (1, 4, 20, 33, 4), (1, 1, 18, 1, 2), (1, 2, 1, 17, 1),
                                   (1, 3, 40, 40, 5)])
def test_block_kernel_matches_grid_sample_inside_across_one_and_many_reflections(dtype, shape):
    # offsets of 0.3 px (no reflection), ~20 px (a fold at the border) and ~200 px (many periods of
    # the reflection): the block kernel picks its reading mode per term and tile from the range of
    # the tile's positions, so each mode must agree with an independent trilinear read
    from torch_ifd.planar._lookup_numba import gather_image

    B, J, H, W, C = shape
    rng = np.random.default_rng(sum(shape))
    stack = rng.random(shape).astype(dtype)
    h, w = H, W
    ax = (0.8 + 0.4 * rng.random((B, h, w))).astype(dtype)
    ay = (0.5 * rng.standard_normal((1, h, w))).astype(dtype)
    zs = (1.5 * rng.standard_normal((B, 1, w))).astype(dtype)
    param = (2.0 * rng.random((B, h, 1))).astype(dtype)
    ox = np.concatenate([rng.uniform(-0.3, 0.3, 3), rng.uniform(-20, 20, 3), rng.uniform(-200, 200, 2)]).astype(dtype)
    oy = np.concatenate([rng.uniform(-0.3, 0.3, 3), rng.uniform(-20, 20, 3), rng.uniform(-200, 200, 2)]).astype(dtype)
    tz = rng.uniform(-0.5, J, ox.size).astype(dtype)
    weights = rng.standard_normal((3, ox.size)).astype(dtype)
    out = gather_image(stack, (0, 0), (h, w), ax, ay, zs, param, term_ox=ox, term_oy=oy, term_z=tz,
                       weights=weights, tile=8)
    ref = _grid_sample_lookups(stack, ax, ay, zs, param, ox, oy, tz, weights)
    tol = 2e-5 if dtype == np.float32 else 1e-12  # float32 positions ~200 px carry ~1e-5 px of rounding
    assert np.abs(out - ref.numpy()).max() / np.abs(weights).sum() < tol


def test_block_kernel_reads_its_band_and_tile_of_the_stack():
    # bands of rows (LOOKUP_BAND_PIXELS) and tiles (max_memory) start away from the stack's origin:
    # the block kernel must read its own pixels, checked against the torch path
    from torch_ifd.planar import filter as planar_filter

    img = torch.rand(1, 2, 90, 70, dtype=torch.float64)
    fam = random_mixture(family=2, seed=3, spread=12.0)
    angle, scale, param = (m.double() for m in smooth_maps(90, 70))
    kw = dict(angle=angle, scale=1.1, param=param.clamp(0, 1))
    ref = ifd.ifd_filter2d(img, fam, backend="torch", **kw)
    saved = planar_filter.LOOKUP_BAND_PIXELS
    try:
        planar_filter.LOOKUP_BAND_PIXELS = 16 * 70  # 16-row bands
        banded = ifd.ifd_filter2d(img, fam, backend="numba", **kw)
    finally:
        planar_filter.LOOKUP_BAND_PIXELS = saved
    assert (banded - ref).abs().max() < 1e-12


def test_constant_maps_equal_constant_floats():
    """The whole-image shift path and the gather path compute the same sum."""
    img = torch.rand(1, 2, 30, 27, dtype=torch.float64)
    mix = random_mixture(seed=2, spread=20.0)
    for backend in ("torch", "numba"):
        a = ifd.ifd_filter2d(img, mix, angle=0.9, scale=1.2, backend=backend)
        b = ifd.ifd_filter2d(img, mix, angle=torch.full((1, 1, 30, 27), 0.9, dtype=torch.float64),
                             scale=torch.full((1, 1, 30, 27), 1.2, dtype=torch.float64), backend=backend)
        assert (a - b).abs().max() < 1e-12
    # constant scale off the scale-space grid (slices interpolated) through prefilter/filter
    layer = ifd.IFDFilter2d(mix)
    layer.prefilter(img, scale_range=(0.5, 2.0))
    a = layer.filter(angle=0.3, scale=1.37)
    b = layer.filter(angle=torch.full((1, 1, 30, 27), 0.3, dtype=torch.float64), scale=torch.full((1, 1, 30, 27), 1.37, dtype=torch.float64))
    assert (a - b).abs().max() < 1e-12


def test_rotation_sign_convention():
    """One narrow atom at +3 px along the filter's x axis; angle = +90 deg turns +x toward +y (down),
    so the output at x reads the image 3 px *below* x (correlation convention)."""
    mix = Mixture(torch.ones(1, dtype=torch.float64), torch.tensor([[3.0, 0.0]], dtype=torch.float64),
                  torch.zeros(1, dtype=torch.long), torch.tensor([1e-6], dtype=torch.float64))
    img = torch.rand(1, 1, 16, 16, dtype=torch.float64)
    out0 = ifd.ifd_filter2d(img, mix, angle=0.0)
    out90 = ifd.ifd_filter2d(img, mix, angle=math.pi / 2)
    out90_map = ifd.ifd_filter2d(img, mix, angle=torch.full((1, 1, 16, 16), math.pi / 2, dtype=torch.float64))
    assert torch.allclose(out0[..., :, :-3], img[..., :, 3:], atol=1e-9)
    assert torch.allclose(out90[..., :-3, :], img[..., 3:, :], atol=1e-9)
    assert torch.allclose(out90_map[..., :-3, :], img[..., 3:, :], atol=1e-9)
    # scale 2 doubles the displacement
    out_s2 = ifd.ifd_filter2d(img, mix, angle=0.0, scale=2.0)
    assert torch.allclose(out_s2[..., :, :-6], img[..., :, 6:], atol=1e-6)


def test_constant_image_stays_constant_for_normalised_filters():
    mix = random_mixture(seed=4, spread=40.0)
    img = torch.full((1, 3, 25, 31), 0.42, dtype=torch.float64)
    angle, scale, _ = smooth_maps(25, 31)
    for out in (ifd.ifd_filter2d(img, mix, angle, scale), ifd.ifd_filter2d(img, mix, 0.3, 2.0)):
        assert torch.allclose(out, torch.full_like(out, 0.42), atol=1e-12)


def test_sample_equals_dense_filter_at_pixel_centres():
    img = torch.rand(2, 3, 19, 23, dtype=torch.float64)
    fam = random_mixture(family=2, seed=6)
    layer = ifd.IFDFilter2d(fam)
    layer.prefilter(img, scale_range=(0.8, 1.5))
    angle, scale, param = smooth_maps(19, 23)
    param = param.clamp(0, 1)
    scale = scale.clamp(0.8, 1.5)
    dense = layer.filter(angle=angle.expand(2, -1, -1, -1), scale=scale, param=param)
    ys, xs = torch.tensor([0, 5, 18, 7]), torch.tensor([0, 9, 22, 13])
    pts = torch.stack([xs, ys], -1).to(torch.float64).unsqueeze(0).expand(2, -1, -1)
    a = angle[0, 0, ys, xs].expand(2, -1)
    vals = layer.sample(pts, angle=a, scale=scale[0, 0, ys, xs].unsqueeze(0), param=param[0, 0, ys, xs].unsqueeze(0))
    assert vals.shape == (2, 3, 4)
    assert torch.allclose(vals, dense[:, :, ys, xs], atol=1e-12)
    vals_t = ifd.sample_prefiltered(layer.prefiltered, fam, pts, a, 1.0, 0.5, backend="torch")
    vals_n = ifd.sample_prefiltered(layer.prefiltered, fam, pts, a, 1.0, 0.5, backend="numba")
    assert torch.allclose(vals_t, vals_n, atol=1e-12)


@pytest.mark.parametrize("interpolation", ["linear", "quadratic"])
def test_gradients_image_angle_scale_weights(interpolation):
    mix = random_mixture(s=4, seed=7, spread=6.0)
    img = torch.rand(1, 1, 7, 8, dtype=torch.float64, requires_grad=True)
    angle, scale, _ = smooth_maps(7, 8)
    angle = angle.clone().requires_grad_(True)
    scale = scale.clone().requires_grad_(True)
    w = mix.weights.clone().requires_grad_(True)

    def fn(x, a, s, ww):
        # a fixed scale range: ifd_filter2d would place the scale-space grid at the map's own
        # min/max, which finite differences of the extreme pixels move
        return filter_prefiltered(prefilter_stack(x, mix, (0.6, 1.5)), mix, a, s, weights=ww, interpolation=interpolation)

    assert torch.autograd.gradcheck(fn, (img, angle, scale, w), fast_mode=True)
    # constant transform (shift path) is differentiable w.r.t. image and weights too
    assert torch.autograd.gradcheck(lambda x, ww: ifd.ifd_filter2d(x, mix, 0.4, 1.1, weights=ww, interpolation=interpolation),
                                    (img, w), fast_mode=True)


def test_learnable_weights_learn_a_filter():
    mix = random_mixture(s=8, seed=8)
    target = random_mixture(s=8, seed=8)
    target.weights = torch.linspace(0.2, 1.8, 8, dtype=torch.float64) / 8
    img = torch.rand(1, 1, 16, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    angle, _, _ = smooth_maps(16, 16)
    want = ifd.ifd_filter2d(img, target, angle)
    layer = ifd.IFDFilter2d(mix, learnable_weights=True).double()
    assert isinstance(layer.weights, torch.nn.Parameter)
    opt = torch.optim.LBFGS(layer.parameters(), lr=0.5, max_iter=25)
    first = float((layer(img, angle=angle) - want).pow(2).mean().detach())

    def closure():
        opt.zero_grad()
        loss = (layer(img, angle=angle) - want).pow(2).mean()
        loss.backward()
        return loss

    opt.step(closure)
    last = float((layer(img, angle=angle) - want).pow(2).mean().detach())
    assert last < 5e-2 * first


def test_edge_cases_tiny_noncontiguous_batch():
    mix = random_mixture(seed=9, spread=40.0)  # reach far beyond the image
    tiny = torch.rand(1, 1, 3, 4, dtype=torch.float64)
    for out in (ifd.ifd_filter2d(tiny, mix, 0.3), ifd.ifd_filter2d(tiny, mix, torch.zeros(1, 1, 3, 4, dtype=torch.float64))):
        assert out.shape == tiny.shape and torch.isfinite(out).all()
    one_px = torch.rand(1, 1, 1, 1, dtype=torch.float64)
    assert torch.allclose(ifd.ifd_filter2d(one_px, mix, 0.2), one_px)
    base = torch.rand(2, 3, 20, 18)
    nc = base.transpose(2, 3)  # non-contiguous (2, 3, 18, 20)
    assert not nc.is_contiguous()
    assert torch.allclose(ifd.ifd_filter2d(nc, mix, 0.5), ifd.ifd_filter2d(nc.contiguous(), mix, 0.5))
    # batch elements are filtered independently; a batch-1 map broadcasts
    angle, scale, _ = (m.float() for m in smooth_maps(18, 20))
    both = ifd.ifd_filter2d(nc, mix, angle, scale)
    single = ifd.ifd_filter2d(nc[1:], mix, angle, scale)
    assert torch.allclose(both[1:], single, atol=1e-6)


def test_module_prefilter_then_filter_many_times():
    mix = random_mixture(seed=10)
    img = torch.rand(1, 3, 22, 22)
    layer = ifd.IFDFilter2d(mix)
    with pytest.raises(RuntimeError, match="prefilter"):
        layer.filter(angle=0.1)
    layer.prefilter(img)
    for a in (0.0, 0.5, 2.0):
        assert torch.allclose(layer.filter(angle=a), layer(img, angle=a), atol=1e-6)
    assert "terms=12" in repr(layer)
    # the stack is a buffer: it follows the module's dtype/device
    assert layer.prefiltered_stack is layer.prefiltered.stack
    layer.double()
    assert layer.prefiltered.stack.dtype == torch.float64
    assert torch.allclose(layer.filter(angle=0.5), layer(img.double(), angle=0.5), atol=1e-6)


def test_bad_inputs_are_named():
    mix = random_mixture()
    fam = random_mixture(family=2)
    img = torch.rand(1, 1, 10, 12)
    with pytest.raises(ValueError, match="image"):
        ifd.ifd_filter2d(torch.rand(10, 12), mix)
    with pytest.raises(TypeError, match="image"):
        ifd.ifd_filter2d(torch.ones(1, 1, 10, 12, dtype=torch.uint8), mix)
    with pytest.raises(ValueError, match="angle"):
        ifd.ifd_filter2d(img, mix, angle=torch.zeros(1, 1, 9, 12))
    with pytest.raises(ValueError, match="scale"):
        ifd.ifd_filter2d(img, mix, scale=torch.zeros(1, 1, 10, 12))
    with pytest.raises(ValueError, match="scale"):
        ifd.ifd_filter2d(img, mix, scale=-1.0)
    with pytest.raises(ValueError, match="angle"):
        ifd.ifd_filter2d(img, mix, angle=torch.full((1, 1, 10, 12), float("nan")))
    with pytest.raises(ValueError, match="param"):
        ifd.ifd_filter2d(img, mix, param=0.5)
    with pytest.raises(ValueError, match="param"):
        ifd.ifd_filter2d(img, fam, param=1.5)
    with pytest.raises(ValueError, match="device"):
        ifd.ifd_filter2d(img, mix, angle=torch.zeros(1, 1, 10, 12, device="meta"))
    with pytest.raises(ValueError, match="backend"):
        ifd.ifd_filter2d(img, mix, backend="cuda")
    with pytest.raises(TypeError, match="decomposition"):
        ifd.ifd_filter2d(img, torch.ones(3, 3))
    layer = ifd.IFDFilter2d(mix)
    layer.prefilter(img, scale_range=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"scale must lie in the range"):
        layer.filter(scale=3.0)
    with pytest.raises(ValueError, match="points"):
        layer.sample(torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="scale_range"):
        layer.prefilter(img, scale_range=(2.0, 1.0))
    with pytest.raises(ValueError, match="numba"):
        ifd.ifd_filter2d(img.requires_grad_(True), mix, backend="numba")


# ---------------------------------------------------------------------------------------------
# found by fuzzing the layer as a PyTorch user would (each failed before its fix)
# ---------------------------------------------------------------------------------------------
def test_weights_override_is_validated():
    mix = random_mixture(s=8)
    img, ang = camera_patch(12, 14), torch.rand(1, 1, 12, 14, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"weights must have the shape of decomposition.weights \(8,\).*\(3,\)"):
        ifd.ifd_filter2d(img, mix, angle=ang, weights=torch.ones(3, dtype=torch.float64))  # before: 2e18 / NaN
    with pytest.raises(TypeError, match="weights must be a torch.Tensor"):
        ifd.ifd_filter2d(img, mix, angle=ang, weights=[1.0] * 8)  # before: AttributeError
    with pytest.raises(TypeError, match="weights must have a floating dtype"):
        ifd.ifd_filter2d(img, mix, angle=ang, weights=torch.ones(8, dtype=torch.int64))


def test_zero_dim_parameter_angle_and_scale_get_gradients():
    mix = random_mixture(s=8)
    img = camera_patch(12, 14)
    angle = torch.nn.Parameter(torch.tensor(0.3, dtype=torch.float64))
    scale = torch.nn.Parameter(torch.tensor(1.2, dtype=torch.float64))
    ifd.ifd_filter2d(img, mix, angle=angle, scale=scale).sum().backward()
    assert angle.grad is not None and scale.grad is not None  # before: turned into floats, no gradient
    eps = 1e-6
    f = lambda a, s: float(ifd.ifd_filter2d(img, mix, angle=a, scale=s).sum())  # noqa: E731
    # the scale space is anchored at the (detached) scale, so compare at a fixed stack (see the gradcheck test)
    assert abs(float(angle.grad) - (f(0.3 + eps, 1.2) - f(0.3 - eps, 1.2)) / (2 * eps)) < 1e-5 * (1 + abs(float(angle.grad)))
    pre = prefilter_stack(img, mix, (1.0, 1.5))
    g = lambda s: float(filter_prefiltered(pre, mix, 0.3, s).sum())  # noqa: E731
    s_ = torch.tensor(1.2, dtype=torch.float64, requires_grad=True)
    filter_prefiltered(pre, mix, 0.3, s_).sum().backward()
    assert abs(float(s_.grad) - (g(1.2 + eps) - g(1.2 - eps)) / (2 * eps)) < 1e-5 * (1 + abs(float(s_.grad)))


def test_gradcheck_wrt_scale_map_holds_with_the_scale_space_anchor_fixed():
    # the scale space is anchored at min(scale) without a gradient path (documented in ifd_filter2d):
    # the gradient is that of the filter on a fixed stack, so gradcheck holds at every pixel,
    # the one holding min(scale) included, once the stack is fixed
    mix = random_mixture(s=6)
    img = camera_patch(7, 8)
    g = torch.Generator().manual_seed(3)
    scale = (0.8 + torch.rand(1, 1, 7, 8, generator=g, dtype=torch.float64)).requires_grad_(True)
    pre = prefilter_stack(img, mix, (0.7, 1.9))
    assert torch.autograd.gradcheck(lambda s: filter_prefiltered(pre, mix, 0.3, s, backend="torch"), (scale,),
                                    eps=1e-6, atol=1e-6)
    # and ifd_filter2d's gradient is exactly that one (its own stack spans [min, max] of the map)
    s1 = scale.detach().clone().requires_grad_(True)
    ifd.ifd_filter2d(img, mix, 0.3, s1).sum().backward()
    s2 = scale.detach().clone().requires_grad_(True)
    pre2 = prefilter_stack(img, mix, (float(scale.detach().min()), float(scale.detach().max())))
    filter_prefiltered(pre2, mix, 0.3, s2).sum().backward()
    assert torch.equal(s1.grad, s2.grad)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_and_bfloat16_modules_compute_in_float32(dtype):
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(5.0, 2.0), terms=12)
    img = camera_patch(20, 22).float()
    ang = torch.rand(1, 1, 20, 22)
    want = ifd.IFDFilter2d(dec)(img, angle=ang)
    layer = ifd.IFDFilter2d(dec).to(dtype)
    assert layer.offsets.dtype == torch.float64 and layer.weights.dtype == torch.float64  # tables kept, cast at use
    got = layer(img.to(dtype), angle=ang.to(dtype))  # before: "Unsupported dtype Half" from deep inside
    assert got.dtype == dtype
    tol = 4e-3 if dtype == torch.float16 else 3e-2  # the rounding of the inputs and the output
    assert float((got.float() - want).abs().max()) < tol
    layer.prefilter(img.to(dtype), (1.0, 1.0))
    assert layer.filter(angle=0.5).dtype == dtype


def test_state_dict_identifies_the_decomposition():
    a = ifd.IFDFilter2d(ifd.decompose2d(ifd.anisotropic_gaussian(5.0, 2.0), terms=12), learnable_weights=True)
    b = ifd.IFDFilter2d(ifd.decompose2d(ifd.anisotropic_gaussian(5.0, 1.0), terms=12), learnable_weights=True)
    assert a.weights.shape == b.weights.shape
    state = a.state_dict()
    assert {"weights", "offsets", "levels", "level_sigmas"} <= set(state)
    with pytest.raises(ValueError, match="another decomposition"):
        b.load_state_dict(state)  # before: loaded, and the output was 15% off
    c = ifd.IFDFilter2d(a.decomposition, learnable_weights=True)
    with torch.no_grad():
        a.weights.mul_(1.5)
    c.load_state_dict(a.state_dict())
    assert torch.equal(c.weights, a.weights)


# ------------------------------------------------------------------------------------------------
# quadratic lookups (interpolation="quadratic")
# ------------------------------------------------------------------------------------------------
def _one_atom(sigma=1.3):
    """One unit atom at the origin: a lookup of it at p reads the prefiltered slice at p."""
    return Mixture(torch.ones(1, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64),
                   torch.zeros(1, dtype=torch.int64), torch.tensor([sigma], dtype=torch.float64))


def _quadratic_image(H, W, seed):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal(6)
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    f = lambda x, y: 0.5 * a[0] * x**2 + a[1] * x * y + 0.5 * a[2] * y**2 + a[3] * x + a[4] * y + a[5]  # noqa: E731
    return f(xx - W / 2, yy - H / 2)[None, None], f, a


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_quadratic_lookup_of_a_quadratic_slice_is_exact_at_any_point(backend):
    # oracle: the polynomial itself. The slice is f blurred by the prefilter's unit-sum, zero-mean sampled
    # Gaussian of variance v per axis, i.e. f + (a_xx + a_yy) v / 2; a lookup at p must return that at p
    from torch_ifd.planar.moments import bilinear_variance, sampled_gaussian_variance

    atom = _one_atom()
    v = float(sampled_gaussian_variance(atom.level_sigmas)[0])
    img, f, a = _quadratic_image(40, 44, seed=2)
    pre = prefilter_stack(img, atom)
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(1, 200, 2, generator=g, dtype=torch.float64) * torch.tensor([44 - 24.0, 40 - 24.0]) + 12.0
    x, y = pts[0, :, 0], pts[0, :, 1]
    slice_value = f(x - 22, y - 20) + 0.5 * (a[0] + a[2]) * v
    quad = ifd.sample_prefiltered(pre, atom, pts, backend=backend, interpolation="quadratic")[0, 0]
    assert float((quad - slice_value).abs().max()) < 1e-9 * float(slice_value.abs().max())
    # the linear lookup is unchanged: bilinear reads x^2 as x^2 + frac(x)(1 - frac(x))
    lin = ifd.sample_prefiltered(pre, atom, pts, backend=backend)[0, 0]
    expected = slice_value + 0.5 * (a[0] * bilinear_variance(x) + a[2] * bilinear_variance(y))
    assert float((lin - expected).abs().max()) < 1e-9 * float(slice_value.abs().max())


def test_curvature_planes_are_half_second_differences_with_reflection():
    from torch_ifd.planar.filter import curvature_planes

    s = torch.rand(2, 3, 2, 5, 6, dtype=torch.float64)
    q = curvature_planes(s)
    assert q.shape == (2, 6, 2, 5, 6)
    pad = np.pad(s.numpy(), [(0, 0)] * 3 + [(1, 1), (1, 1)], mode="reflect")  # numpy's reflect: about the edge centres
    qx = 0.5 * (pad[..., 1:-1, :-2] + pad[..., 1:-1, 2:]) - s.numpy()
    qy = 0.5 * (pad[..., :-2, 1:-1] + pad[..., 2:, 1:-1]) - s.numpy()
    np.testing.assert_allclose(q[:, :3].numpy(), qx, atol=1e-15)
    np.testing.assert_allclose(q[:, 3:].numpy(), qy, atol=1e-15)
    # a single column has no x curvature (the lookups never leave it)
    assert torch.equal(curvature_planes(s[..., :1])[:, :3], torch.zeros(2, 3, 2, 5, 1, dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_quadratic_shift_and_gather_paths_agree(dtype):
    img = torch.rand(2, 3, 21, 26, dtype=dtype)
    fam = random_mixture(family=2, seed=1, spread=30.0)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    # the shift path (constant transform) and the gather path (constant maps) compute the same sum
    H, W = img.shape[-2:]
    const = dict(angle=torch.full((1, 1, H, W), 0.7, dtype=dtype), scale=torch.full((1, 1, H, W), 0.8, dtype=dtype),
                 param=torch.full((1, 1, H, W), 0.6, dtype=dtype))
    for backend in ("torch", "numba"):
        a = ifd.ifd_filter2d(img, fam, 0.7, 0.8, 0.6, backend=backend, interpolation="quadratic")
        b = ifd.ifd_filter2d(img, fam, backend=backend, interpolation="quadratic", **const)
        assert (a - b).abs().max() < tol
    # on a scale space (a prefilter for a range of scales) too: there the slices are mixed by variance
    pre = prefilter_stack(img, fam, (0.7, 1.4))
    for backend in ("torch", "numba"):
        a = filter_prefiltered(pre, fam, 0.7, 0.9, 0.6, backend=backend, interpolation="quadratic")
        b = filter_prefiltered(pre, fam, backend=backend, interpolation="quadratic",
                               **dict(const, scale=torch.full((1, 1, H, W), 0.9, dtype=dtype)))
        assert (a - b).abs().max() < tol


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_quadratic_lookups_match_brute_force_and_beat_bilinear(backend):
    img = camera_patch()
    mix = random_mixture()
    angle, scale, _ = smooth_maps(*img.shape[-2:])
    ref = exact_mixture_filter(img, mix, angle, scale)
    quad = psnr(ifd.ifd_filter2d(img, mix, angle, scale, backend=backend, interpolation="quadratic")[0, 0], ref)
    lin = psnr(ifd.ifd_filter2d(img, mix, angle, scale, backend=backend)[0, 0], ref)
    assert quad > 60.0 and quad > lin, (quad, lin)


def test_quadratic_module_and_bad_interpolation():
    img = camera_patch(20, 22)
    mix = random_mixture(seed=2)
    angle, scale, _ = smooth_maps(20, 22)
    layer = ifd.IFDFilter2d(mix, interpolation="quadratic")
    want = ifd.ifd_filter2d(img, mix, angle, scale, interpolation="quadratic")
    assert torch.allclose(layer(img, angle, scale), want, atol=1e-12)
    layer.prefilter(img, (float(scale.min()), float(scale.max())))
    assert torch.allclose(layer.filter(angle, scale), want, atol=1e-12)
    assert "quadratic" in repr(layer)
    for bad in ("cubic", None, 2):
        with pytest.raises(ValueError, match="interpolation"):
            ifd.ifd_filter2d(img, mix, interpolation=bad)
        with pytest.raises(ValueError, match="interpolation"):
            ifd.IFDFilter2d(mix, interpolation=bad)
    with pytest.raises(ValueError, match="interpolation"):
        ifd.sample_prefiltered(layer.prefiltered, mix, torch.zeros(1, 3, 2, dtype=torch.float64), interpolation="cubic")
