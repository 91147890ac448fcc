"""Tests of the Gaussian dictionary, decompose2d, decompose2d_family and Decomposition2d.

Oracles: brute-force float64 sums of closed-form Gaussians, scipy correlation in the image domain
(for a constant transform the IFD output is the image correlated with the rasterised fit).
"""
import math

import numpy as np
import pytest
import torch
from scipy.signal import fftconvolve

from torch_ifd.planar.decompose import Decomposition2d, decompose2d, decompose2d_family
from torch_ifd.planar.dictionary import GaussianDictionary, choose_level_sigmas, detail_scale
from torch_ifd.planar.kernels import anisotropic_gaussian, gaussian_derivative


def _gauss(x, y, ox, oy, s):
    return np.exp(-((x - ox) ** 2 + (y - oy) ** 2) / (2 * s * s)) / (2 * math.pi * s * s)


def _grid(H, W):
    y, x = np.meshgrid(np.arange(H) - H // 2, np.arange(W) - W // 2, indexing="ij")
    return x.astype(float), y.astype(float)


def _image():
    # a deterministic natural-looking test image (no external data): smoothed noise plus edges
    rng = np.random.default_rng(0)
    img = fftconvolve(rng.standard_normal((160, 160)), np.ones((5, 5)) / 25, mode="same")
    img = (img - img.min()) / (img.max() - img.min())
    img[40:90, 30:100] += 0.5
    return img / img.max()


def _psnr(fit, g, derivative=False):
    K = max(fit.shape[0], g.shape[0])
    pad = lambda a: np.pad(a, ((K - a.shape[0]) // 2, (K - a.shape[1]) // 2))  # noqa: E731
    fit, g = pad(fit), pad(g)
    img = np.pad(_image(), K // 2, mode="reflect")
    a = fftconvolve(img, fit[::-1, ::-1], mode="valid")
    b = fftconvolve(img, g[::-1, ::-1], mode="valid")
    peak = (b.max() - b.min()) if derivative else 1.0
    return 10 * np.log10(peak**2 / np.mean((a - b) ** 2))


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# ------------------------------------------------------------------------- dictionary
def test_dictionary_operator_matches_brute_force_and_is_adjoint():
    D = GaussianDictionary((21, 25), [3.0, 1.5], (6.0, 4.0), spacing=1.0)
    n = D.num_atoms
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(n, generator=gen, dtype=torch.float64)
    img = D.apply(x).numpy()
    X, Y = _grid(21, 25)
    ref = np.zeros_like(X)
    sig = np.array([3.0, 1.5])[D.levels.numpy()]
    for w, (ox, oy), s in zip(x.numpy(), D.offsets.numpy(), sig):
        ref += w * _gauss(X, Y, ox, oy, s)
    np.testing.assert_allclose(img, ref, rtol=1e-12, atol=1e-14)
    r = torch.randn(21, 25, generator=gen, dtype=torch.float64)
    lhs = float((D.apply(x) * r).sum())
    rhs = float((x * D.adjoint(r)).sum())
    assert abs(lhs - rhs) <= 1e-12 * abs(lhs)
    # dense columns, norms and sums agree with the operator
    cols = D.columns(torch.arange(n))
    torch.testing.assert_close(cols @ x, D.apply(x).flatten())
    torch.testing.assert_close(D.column_norms(), cols.norm(dim=0))
    torch.testing.assert_close(D.column_sums(), cols.sum(dim=0))
    # grid spacing = sigma and symmetric about the centre (the origin is an atom)
    fine = D.offsets[D.levels == 1]
    assert torch.any((fine == 0).all(dim=1))
    assert set(np.round(np.unique(fine[:, 0].numpy()), 6)) == set(np.round(np.arange(-4, 5) * 1.5, 6))


def test_matrix_free_sparsa_on_dictionary_matches_sklearn_lasso(one_thread):
    from sklearn.linear_model import Lasso

    from torch_ifd.sparse import sparsa

    D = GaussianDictionary((15, 19), [2.0, 1.0], (5.0, 3.0), spacing=1.5)
    g = anisotropic_gaussian(3.0, 1.2, size=15)
    y = torch.nn.functional.pad(g, (2, 2, 0, 0))
    lam = 0.05 * float(D.adjoint(y).abs().max())
    res = sparsa(D.apply, D.adjoint, y, lam, tol=1e-10, max_iter=50000)
    A = D.columns(torch.arange(D.num_atoms)).numpy()
    m = A.shape[0]  # sklearn's 1/(2 m) scaling: alpha = lam / m
    sk = Lasso(alpha=lam / m, fit_intercept=False, tol=1e-12, max_iter=500000).fit(A, y.flatten().numpy())
    np.testing.assert_allclose(res.x.numpy(), sk.coef_, atol=1e-6 * np.abs(sk.coef_).max())
    assert np.count_nonzero(sk.coef_) < D.num_atoms  # the check is about a sparse solution


def test_dictionary_prune_keeps_atoms_near_energy():
    D = GaussianDictionary((41, 41), [2.0], (20.0, 20.0))
    g = torch.zeros(41, 41, dtype=torch.float64)
    g[20, 10:31] = 1.0  # a horizontal line
    D.prune(g, 1e-3)
    assert 0 < D.num_atoms < 21 * 21
    assert float(D.offsets[:, 1].abs().max()) <= 8.0  # nothing far above or below the line


def test_level_choice_anchored_at_detail():
    g = anisotropic_gaussian(12.0, 3.0)
    assert abs(detail_scale(g) - 3.0) < 0.02  # finest detail of a Gaussian is its smaller sigma
    sig = choose_level_sigmas(g)
    assert abs(min(sig) - detail_scale(g)) < 1e-12
    assert all(abs(a / b - 2.0) < 1e-12 for a, b in zip(sig[:-1], sig[1:]))  # halving, coarse to fine
    assert choose_level_sigmas(g, levels=2) == sorted(choose_level_sigmas(g, levels=2), reverse=True)
    assert len(choose_level_sigmas(g, levels=2)) == 2
    assert choose_level_sigmas(g, levels=[1.0, 4.0]) == [4.0, 1.0]
    assert min(choose_level_sigmas(anisotropic_gaussian(4.0, 0.5))) == 0.8  # min_sigma floor


# ------------------------------------------------------------------------- decompose2d
def test_exact_mixture_is_recovered():
    X, Y = _grid(31, 31)
    g = 0.5 * _gauss(X, Y, 0, 0, 2.0) + 0.3 * _gauss(X, Y, 4, 0, 2.0) - 0.2 * _gauss(X, Y, 0, -6, 2.0)
    # moments=0 (the sum only): with the default moments=2 the fit also makes up for the prefilter's
    # truncation at 5 sigma (its variance is 3.4e-6 short of sigma^2) and the 31 px crop, which moves
    # it 1.8e-6 away from the exact mixture (4 terms)
    dec = decompose2d(torch.from_numpy(g), terms=8, levels=[2.0], moments=0)
    assert dec.num_terms <= 8 and dec.kernel_error < 1e-6
    np.testing.assert_allclose(dec.rasterize(31).numpy(), g, atol=1e-7 * np.abs(g).max())


def test_anisotropic_gaussian_fit_image_psnr_sum_and_weights():
    g = anisotropic_gaussian(8.0, 2.0)
    dec = decompose2d(g, terms=32)
    assert dec.num_terms <= 32 and not dec.is_family and dec.num_members == 1
    assert dec.weights.shape == (dec.num_terms,) and dec.offsets.shape == (dec.num_terms, 2)
    assert dec.levels.dtype == torch.int64 and int(dec.levels.max()) < len(dec.level_sigmas)
    assert _psnr(dec.rasterize().numpy(), g.numpy()) > 55.0
    # a normalised filter keeps constants: weights sum to the kernel's sum (atoms are unit-integral)
    assert abs(float(dec.weights.sum()) - 1.0) < 1e-6
    assert float(dec.weights.abs().max()) < 1.0  # sparse, no cancelling giants
    assert dec.kernel_error < 1e-2
    # kernel_error is what it claims: ||fit - g|| / ||g|| (fit on a grid large enough for both)
    fit = dec.rasterize(size=dec.rasterize().shape[0])
    big = torch.nn.functional.pad(g, [(fit.shape[0] - g.shape[0]) // 2] * 4)
    assert abs(float((fit - big).norm() / big.norm()) - dec.kernel_error) < 1e-6
    assert dec.reach >= float(dec.offsets.norm(dim=1).max())


def test_thin_filter_more_terms_better():
    g = anisotropic_gaussian(16.0, 1.5)
    p = [_psnr(decompose2d(g, terms=T).rasterize().numpy(), g.numpy()) for T in (16, 48)]
    assert p[1] > p[0] + 10 and p[1] > 50.0


def test_second_derivative_fit():
    g = gaussian_derivative(3.0, 2.0, order="yy")
    dec = decompose2d(g, terms=48)
    psnr = _psnr(dec.rasterize().numpy(), g.numpy(), derivative=True)
    assert psnr > 50.0
    # the coarser anchor chosen for signed kernels beats anchoring at the spectral detail sigma/sqrt(5)
    fine = decompose2d(g, terms=48, levels=[2 * detail_scale(g), detail_scale(g)])
    assert dec.kernel_error < fine.kernel_error
    assert psnr > _psnr(fine.rasterize().numpy(), g.numpy(), derivative=True)
    assert abs(float(dec.weights.sum()) - float(g.sum())) < 1e-12  # constant images go to ~0


def test_tol_stops_early():
    g = anisotropic_gaussian(6.0, 2.0)
    dec = decompose2d(g, terms=64, tol=1e-2)
    assert dec.kernel_error <= 1e-2 and dec.num_terms < 64


def test_levels_and_min_sigma_are_honoured():
    g = anisotropic_gaussian(5.0, 1.0)
    one = decompose2d(g, terms=24, levels=1, min_sigma=1.2)
    assert one.level_sigmas.tolist() == [1.2]
    given = decompose2d(g, terms=24, levels=[2.0, 1.0])
    assert set(given.level_sigmas.tolist()) <= {2.0, 1.0}
    stack = torch.stack([g, anisotropic_gaussian(2.0, 2.0, size=g.shape[0])])
    assert min(choose_level_sigmas(stack)) == min(choose_level_sigmas(g))  # the finest member decides


def test_rasterize_transform_matches_closed_form():
    dec = Decomposition2d(torch.tensor([0.7, 0.3], dtype=torch.float64),
                          torch.tensor([[3.0, 0.0], [0.0, -2.0]], dtype=torch.float64),
                          torch.tensor([0, 1]), torch.tensor([2.0, 1.0], dtype=torch.float64))
    X, Y = _grid(41, 41)
    a, k = 0.6, 1.5
    c, s = math.cos(a), math.sin(a)
    # offset (x, y) -> k R(a) (x, y); sigma -> k sigma
    ref = 0.7 * _gauss(X, Y, k * 3 * c, k * 3 * s, 3.0) + 0.3 * _gauss(X, Y, k * 2 * s, -k * 2 * c, 1.5)
    np.testing.assert_allclose(dec.rasterize(41, angle=a, scale=k).numpy(), ref, rtol=1e-12, atol=1e-15)
    # a scaled filter keeps its integral
    assert abs(float(dec.rasterize(91, scale=3.0).sum()) - 1.0) < 1e-9
    assert dec.rasterize().shape[0] == 2 * math.ceil(dec.reach) + 1
    assert abs(dec.reach - (3.0 + 4 * 2.0)) < 1e-12


def test_save_load_to_roundtrip(tmp_path):
    dec = decompose2d(anisotropic_gaussian(3.0, 1.5), terms=12)
    path = tmp_path / "dec.pt"
    dec.save(path)
    back = Decomposition2d.load(path)
    for name in ("weights", "offsets", "levels", "level_sigmas", "target"):
        torch.testing.assert_close(getattr(back, name), getattr(dec, name))
    assert back.kernel_error == dec.kernel_error and back.num_terms == dec.num_terms
    f32 = dec.to(torch.float32)
    assert f32.weights.dtype == torch.float32 and f32.levels.dtype == torch.int64
    assert dec.weights.dtype == torch.float64  # to() copies
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="Decomposition2d"):
        Decomposition2d.load(tmp_path / "other.pt")


# ------------------------------------------------------------------------- families
def test_family_shared_support_and_interpolation():
    aspects = [1.0, 2.0, 4.0]
    kern = [anisotropic_gaussian(3.0 * a**0.5, 3.0 / a**0.5, size=41) for a in aspects]
    fam = decompose2d_family(kern, terms=48)
    assert fam.is_family and fam.num_members == 3 and fam.weights.shape == (3, fam.num_terms)
    assert fam.num_terms <= 48 and fam.kernel_error.shape == (3,)
    assert fam.target.shape == (3, 41, 41)
    for p in range(3):
        assert _psnr(fam.rasterize(member=p).numpy(), kern[p].numpy()) > 50.0
        assert abs(float(fam.weights[p].sum()) - 1.0) < 1e-6
        m = fam.member(p)
        assert not m.is_family
        torch.testing.assert_close(m.rasterize(41), fam.rasterize(41, member=p))
    # weights interpolate linearly, and the halfway filter is close to the in-between Gaussian
    half = fam.rasterize(41, member=0.5)
    torch.testing.assert_close(half, 0.5 * (fam.rasterize(41, member=0) + fam.rasterize(41, member=1)))
    a = math.sqrt(2.0)
    mid = anisotropic_gaussian(3.0 * a**0.5, 3.0 / a**0.5, size=41)
    assert _psnr(half.numpy(), mid.numpy()) > 40.0
    assert fam.rasterize(41).shape == (3, 41, 41)


# ------------------------------------------------------------------------- bad input
def test_bad_input():
    g = anisotropic_gaussian(2.0)
    with pytest.raises(ValueError, match="terms"):
        decompose2d(g, terms=0)
    with pytest.raises(TypeError, match="terms"):
        decompose2d(g, terms=3.5)
    with pytest.raises(ValueError, match="tol"):
        decompose2d(g, tol=-1.0)
    with pytest.raises(ValueError, match="odd"):
        decompose2d(torch.ones(4, 4, dtype=torch.float64))
    with pytest.raises(TypeError, match="kernel"):
        decompose2d(torch.ones(3, 3, dtype=torch.int32))
    with pytest.raises(ValueError, match="finite"):
        decompose2d(torch.full((3, 3), float("inf")))
    with pytest.raises(TypeError, match="levels"):
        decompose2d(g, levels="many")
    with pytest.raises(ValueError, match="levels"):
        decompose2d(g, levels=[1.0, -2.0])
    with pytest.raises(ValueError, match="at least one"):
        decompose2d_family([])
    with pytest.raises(ValueError, match=r"\(P, K, K\)"):
        decompose2d_family(g)
    with pytest.raises(TypeError, match="list"):
        decompose2d_family("g")
    with pytest.raises(ValueError, match=r"kernels\[1\]"):
        decompose2d_family([g, torch.ones(2, 2)])
    dec = decompose2d(g, terms=4)
    with pytest.raises(ValueError, match="scale"):
        dec.rasterize(scale=0.0)
    with pytest.raises(ValueError, match="size"):
        dec.rasterize(size=8)
    with pytest.raises(ValueError, match="member"):
        dec.rasterize(member=1)
    with pytest.raises(ValueError, match="family"):
        dec.member(0)


# ------------------------------------------------------------------------- exact low-order moments
# Order of the moment vectors below: 1, x, y, xx, xy, yy (sum_y g(y) y^a, y = pixel offset, x along W).
_POWERS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))


def _target_moments(g, angle=0.0, scale=1.0):
    """Discrete moments of the kernel rotated by ``angle`` and scaled by ``scale``, by brute force:
    sum over its pixels of g(y) (k R y)^a (the transformed filter's moments, not re-sampled)."""
    g = g.numpy()
    K = g.shape[0]
    x, y = _grid(K, K)
    c, s = math.cos(angle), math.sin(angle)
    u, v = scale * (c * x - s * y), scale * (s * x + c * y)
    return np.array([(g * u**a * v**b).sum() for a, b in _POWERS])


def _applied_moments(dec, angle=0.0, scale=1.0, bilinear=True):
    """Moments of the filter the pipeline applies, texel by texel: each term is the prefilter's sampled
    unit-sum Gaussian (prefilter.gaussian_kernel1d) read bilinearly at k R o_i, i.e. convolved with the
    four bilinear taps; separable, so its 2D moments are products of 1D sums over explicit taps.
    ``bilinear=False``: the taps read at k R o_i exactly (positions shifted, no interpolation)."""
    from torch_ifd.planar.prefilter import gaussian_kernel1d

    c, s = math.cos(angle), math.sin(angle)
    total = np.zeros(6)
    for w, o, sig in zip(dec.weights.numpy(), dec.offsets.numpy(), dec.term_sigmas.numpy()):
        h = gaussian_kernel1d(scale * float(sig)).numpy()
        taps = np.arange(len(h)) - len(h) // 2
        axes = []
        for p in (scale * (c * o[0] - s * o[1]), scale * (s * o[0] + c * o[1])):
            p0, f = math.floor(p), p - math.floor(p)
            pos = np.concatenate([p0 + taps, p0 + 1 + taps]).astype(float)
            wt = np.concatenate([(1 - f) * h, f * h])
            if not bilinear:
                pos, wt = p + taps.astype(float), h
            axes.append([(wt * pos**n).sum() for n in range(3)])
        total += w * np.array([axes[0][a] * axes[1][b] for a, b in _POWERS])
    return total


@pytest.mark.parametrize("make,terms", [
    (lambda: gaussian_derivative(2.0, order="xx"), 48),
    (lambda: gaussian_derivative(2.5, 1.5, order="xy"), 40),
    (lambda: anisotropic_gaussian(4.0, 1.5), 32),
])
def test_moments_of_applied_filter_equal_the_targets(make, terms):
    g = make()
    dec = decompose2d(g, terms=terms)  # moments=2 at the canonical frame by default
    assert dec.num_terms <= terms
    scale = np.array([1, 1, 1, 1, 1, 1.0]) * max(1.0, float(np.abs(_target_moments(g)).max()))
    for angle in (0.0, math.pi / 2, math.pi):  # constrained at 0; quarter turns permute the lookups
        np.testing.assert_allclose(_applied_moments(dec, angle) / scale, _target_moments(g, angle) / scale, atol=1e-10)
    # orders 0 and 1 hold at every transform (bilinear interpolation is exact for linear functions)
    np.testing.assert_allclose(_applied_moments(dec, 0.7, 1.3)[:3], _target_moments(g, 0.7, 1.3)[:3], atol=1e-10)
    # without the constraint the second moments are off (so the test above is not vacuous)
    plain = decompose2d(g, terms=terms, moments=0)
    assert np.abs(_applied_moments(plain)[3:] - _target_moments(g)[3:]).max() > 1e-5 * scale[0]
    np.testing.assert_allclose(_applied_moments(plain)[0], _target_moments(g)[0], atol=1e-12)
    # transforms None: the moments without the lookups' share, at any angle (scale 1: the
    # sampled Gaussians' variance scales with k only to ~1e-6)
    free = decompose2d(g, terms=terms, moment_transforms=None)
    assert free.num_terms <= terms
    for angle, k in ((0.0, 1.0), (0.7, 1.0)):
        np.testing.assert_allclose(_applied_moments(free, angle, k, bilinear=False) / scale,
                                   _target_moments(g, angle, k) / scale, atol=1e-9)


def test_moment_constraints_at_several_transforms():
    g = gaussian_derivative(2.0, order="xy")
    transforms = ((0.0, 1.0), (0.4, 1.0), (0.0, 1.5))
    dec = decompose2d(g, terms=48, moment_transforms=transforms)
    for angle, scale in transforms:
        np.testing.assert_allclose(_applied_moments(dec, angle, scale), _target_moments(g, angle, scale), atol=1e-10)


def _regression_kernel(h=2.0, K=21):
    """Equivalent kernel of second-order local polynomial regression with a Gaussian window (Takeda et al.
    2007): e_1^T (B^T W B)^{-1} B^T W; reproduces quadratics exactly (discrete moments 1, 0, ..., 0)."""
    x, y = _grid(K, K)
    w = np.exp(-(x**2 + y**2) / (2 * h * h)).ravel()
    B = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1).reshape(-1, 6)
    coef = np.linalg.solve(B.T @ (w[:, None] * B), np.eye(6)[0])
    return torch.from_numpy((w * (B @ coef)).reshape(K, K))


def _quadratic(H, W, seed):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal(6)
    x, y = _grid(H, W)
    f = 0.5 * a[0] * x**2 + a[1] * x * y + 0.5 * a[2] * y**2 + a[3] * x + a[4] * y + a[5]
    fx, fy = a[0] * x + a[1] * y + a[3], a[1] * x + a[2] * y + a[4]
    return f, fx, fy, a[:3]


@pytest.mark.parametrize("name", ["x", "xx", "xy", "regression"])
def test_fitted_kernels_are_exact_on_random_quadratics(name):
    from torch_ifd.planar.filter import ifd_filter2d

    g = _regression_kernel() if name == "regression" else gaussian_derivative(2.0, order=name)
    dec = decompose2d(g, terms=32)
    assert dec.num_terms <= 32
    # interior: lookups (+1 bilinear) and prefilter taps (5 sigma) stay inside the image
    r = int(math.ceil(float((dec.offsets.norm(dim=1) + 5.0 * dec.term_sigmas).max()))) + 2
    H = W = 2 * r + 16
    inner = (slice(r, H - r), slice(r, W - r))
    for seed, angle in ((0, 0.0), (1, math.pi / 2)):
        f, fx, fy, (axx, axy, ayy) = _quadratic(H, W, seed)
        out = ifd_filter2d(torch.from_numpy(f)[None, None], dec, angle)[0, 0].numpy()[inner]
        c, s = math.cos(angle), math.sin(angle)
        # ideal operators (correlation): -d/du, d2/du2, d2/dudv along the rotated axes u, v; identity
        ideal = {"x": -(c * fx + s * fy), "xx": axx * c * c + 2 * axy * c * s + ayy * s * s,
                 "xy": (ayy - axx) * c * s + axy * (c * c - s * s), "regression": f}[name]
        ideal = np.broadcast_to(ideal, f.shape)[inner]
        size = np.abs(fx[inner]).max() if name == "x" else math.sqrt(axx**2 + axy**2 + ayy**2)
        assert np.abs(out - ideal).max() / size < 1e-3, (angle, np.abs(out - ideal).max() / size)
        # and to rounding the value the kernel's own discrete moments give (its sampling and truncation)
        m = _target_moments(g, angle)
        closed = m[0] * f + m[1] * fx + m[2] * fy + 0.5 * (axx * m[3] + 2 * axy * m[4] + ayy * m[5])
        assert np.abs(out - closed[inner]).max() / size < 1e-9


@pytest.mark.parametrize("name", ["xx", "xy", "regression"])
def test_fits_for_quadratic_lookups_are_exact_on_random_quadratics_at_per_pixel_angle_and_scale(name):
    # oracle: the closed form of the kernel's own discrete moments, rotated and scaled per pixel
    # (_target_moments: the transformed filter's moments, brute force over its pixels), applied to
    # the quadratic. Bilinear lookups missed this by 1.5e-2 (xx) and 0.7 (regression) of the curvature.
    from torch_ifd.planar.filter import ifd_filter2d

    g = _regression_kernel() if name == "regression" else gaussian_derivative(2.0, order=name)
    dec = decompose2d(g, terms=48, interpolation="quadratic")
    assert dec.num_terms <= 48
    kmax = 1.25
    r = int(math.ceil(kmax * float((dec.offsets.norm(dim=1) + 5.0 * dec.term_sigmas).max()))) + 2
    H = W = 2 * r + 10
    inner = (slice(r, H - r), slice(r, W - r))
    x, y = _grid(H, W)
    for seed in range(2):
        f, fx, fy, (axx, axy, ayy) = _quadratic(H, W, seed)
        angle = 0.3 + seed + 0.05 * x - 0.03 * y
        scale = 1.0 + 0.25 * np.sin(x / 7.0) * np.cos(y / 5.0)
        out = ifd_filter2d(torch.from_numpy(f)[None, None], dec, torch.from_numpy(angle)[None, None],
                           torch.from_numpy(scale)[None, None], interpolation="quadratic")[0, 0].numpy()[inner]
        m = _target_moments(g)
        c, s, k = np.cos(angle[inner]), np.sin(angle[inner]), scale[inner]
        # moments of the filter rotated by R and scaled by k: k R m1 and k^2 R M2 R^T
        m1x, m1y = k * (c * m[1] - s * m[2]), k * (s * m[1] + c * m[2])
        mxx = k * k * (c * c * m[3] - 2 * c * s * m[4] + s * s * m[5])
        mxy = k * k * (c * s * (m[3] - m[5]) + (c * c - s * s) * m[4])
        myy = k * k * (s * s * m[3] + 2 * c * s * m[4] + c * c * m[5])
        closed = (m[0] * f[inner] + m1x * fx[inner] + m1y * fy[inner]
                  + 0.5 * (axx * mxx + 2 * axy * mxy + ayy * myy))
        size = math.sqrt(axx**2 + axy**2 + ayy**2)
        assert np.abs(out - closed).max() / size < 1e-6, (seed, np.abs(out - closed).max() / size)
        if name == "regression":  # and the regression reproduces the quadratic itself
            assert np.abs(out - f[inner]).max() / size < 1e-3


def test_quadratic_fits_hold_the_moments_of_exact_lookups():
    g = gaussian_derivative(2.0, order="xx")
    dec = decompose2d(g, terms=32, interpolation="quadratic")
    same = decompose2d(g, terms=32, moment_transforms=None)  # the rows of lookups at exact positions
    assert torch.equal(dec.weights, same.weights)
    scale = float(np.abs(_target_moments(g)).max())
    for angle in (0.0, 0.7, 2.1):
        np.testing.assert_allclose(_applied_moments(dec, angle, bilinear=False) / scale,
                                   _target_moments(g, angle) / scale, atol=1e-9)
    with pytest.raises(ValueError, match="moment_transforms"):
        decompose2d(g, terms=8, interpolation="quadratic", moment_transforms=((0.4, 1.0),))
    with pytest.raises(ValueError, match="interpolation"):
        decompose2d(g, terms=8, interpolation="cubic")


def test_linear_images_are_exact_at_per_pixel_angle_and_scale():
    # orders 0 and 1 are transform invariant: bilinear lookups are exact on linear functions
    from torch_ifd.planar.filter import ifd_filter2d

    g = gaussian_derivative(2.0, 1.5, order="x")
    dec = decompose2d(g, terms=24)
    r = int(math.ceil(1.3 * float((dec.offsets.norm(dim=1) + 5.0 * dec.term_sigmas).max()))) + 2
    H = W = 2 * r + 12
    x, y = _grid(H, W)
    f = torch.from_numpy(0.7 * x - 1.3 * y + 2.0)[None, None]
    angle = torch.from_numpy(0.4 + 0.05 * x - 0.03 * y)[None, None]
    scale = torch.from_numpy(1.0 + 0.25 * np.sin(x / 5.0))[None, None]
    out = ifd_filter2d(f, dec, angle, scale)[0, 0].numpy()[r:-r, r:-r]
    m = _target_moments(g)
    th, k = angle[0, 0].numpy()[r:-r, r:-r], scale[0, 0].numpy()[r:-r, r:-r]
    # moments of the rotated, scaled filter: m0, k R (m_x, m_y)
    mx = k * (np.cos(th) * m[1] - np.sin(th) * m[2])
    my = k * (np.sin(th) * m[1] + np.cos(th) * m[2])
    expected = m[0] * f[0, 0].numpy()[r:-r, r:-r] + 0.7 * mx - 1.3 * my
    np.testing.assert_allclose(out, expected, atol=1e-9)


def test_bad_moment_arguments():
    g = anisotropic_gaussian(2.0)
    with pytest.raises(ValueError, match="moments"):
        decompose2d(g, terms=4, moments=3)
    with pytest.raises(ValueError, match="moments"):
        decompose2d(g, terms=4, moments=True)
    with pytest.raises(ValueError, match="moment_transforms"):
        decompose2d(g, terms=4, moment_transforms=[(0.0, -1.0)])
    with pytest.raises(ValueError, match="moment_transforms"):
        decompose2d(g, terms=4, moment_transforms=[])
    with pytest.raises(TypeError, match="moment_transforms"):
        decompose2d(g, terms=4, moment_transforms="canonical")
    with pytest.raises(TypeError, match="preserve_sum"):
        decompose2d(g, terms=4, preserve_sum=1)
