"""Tests of torch_ifd.shrinkage: the kernel against the torch path, and both rules against a per-patch
oracle written with scipy's DCT."""
import numpy as np
import pytest
import scipy.fft
import torch

from torch_ifd.shrinkage import dct_matrix, dct_shrink


def _inputs(seed=0, N=2, H=29, W=41, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(N, 1, H, W, generator=g, dtype=torch.float64)
    guide = y + 0.1 * torch.randn(y.shape, generator=g, dtype=torch.float64)
    psd = torch.rand(N, 8, 8, generator=g, dtype=torch.float64) + 0.5
    level = 0.01 * (torch.rand(y.shape, generator=g, dtype=torch.float64) + 0.5)
    return [t.to(dtype) for t in (y, guide, psd, level)]


def test_dct_matrix_is_scipys_orthonormal_dct():
    ref = scipy.fft.dct(np.eye(8), norm="ortho", axis=0)
    assert np.allclose(dct_matrix(8).numpy(), ref, atol=1e-15)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("step", [1, 2, 3, 5])
@pytest.mark.parametrize("wiener", [False, True])
def test_kernel_equals_the_torch_path(dtype, step, wiener):
    y, guide, psd, level = _inputs(step, dtype=torch.float64)
    guide = guide if wiener else None
    ref = dct_shrink(y, guide, psd=psd, level=level, step=step, divergence=True, backend="torch")
    got = dct_shrink(y.to(dtype), None if guide is None else guide.to(dtype), psd=psd.to(dtype), level=level.to(dtype),
                     step=step, divergence=True, backend="numba")
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for a, b in zip(got, ref):
        assert a.dtype == dtype and a.shape == b.shape
        if not wiener and dtype == torch.float32:
            # a coefficient on the threshold may fall either side in float32: compare where it did not
            close = (a.double() - b).abs() < tol
            assert float(close.double().mean()) > 0.99
        else:
            assert float((a.double() - b).abs().max()) < tol


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("wiener", [False, True])
def test_serial_build_equals_the_parallel_kernel_bit_for_bit(dtype, wiener):
    # forked DataLoader workers run the serial build (torch_ifd._backends.use_serial_numba)
    from torch_ifd._dct_shrink import shrink_accumulate

    g = np.random.default_rng(3)
    y, guide = g.random((2, 47, 63)).astype(dtype), g.random((2, 47, 63)).astype(dtype)
    psd, level = (g.random((2, 8, 8)) + 0.5).astype(dtype), (0.05 * g.random((2, 20, 28))).astype(dtype)
    d = dct_matrix(8).numpy()
    runs = [shrink_accumulate(y, guide, psd, level, d, 2, threshold=2.7, wiener=wiener, centre=True, parallel=p)
            for p in (True, False)]
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def _oracle(y, guide, psd, level, threshold):
    # step 8 on a reflect-padded plane: every pixel lies in exactly one patch, so the result is each
    # patch shrunk on its own (scipy's DCT, the rules of the module docstring)
    H, W = y.shape
    p = np.pad(y, 7, mode="reflect")
    q = None if guide is None else np.pad(guide, 7, mode="reflect")
    lv = np.pad(level, 7, mode="reflect")
    eh, ew = (-(p.shape[0] - 8)) % 8, (-(p.shape[1] - 8)) % 8
    p, lv = np.pad(p, ((0, eh), (0, ew)), mode="edge"), np.pad(lv, ((0, eh), (0, ew)), mode="edge")
    q = None if q is None else np.pad(q, ((0, eh), (0, ew)), mode="edge")
    out = np.zeros_like(p)
    for r in range(0, p.shape[0] - 7, 8):
        for c in range(0, p.shape[1] - 7, 8):
            coef = scipy.fft.dctn(p[r:r + 8, c:c + 8], norm="ortho")
            var = psd * lv[r:r + 8, c:c + 8].mean()
            if q is None:
                gain = (coef**2 > threshold**2 * var).astype(float)
            else:
                qc = scipy.fft.dctn(q[r:r + 8, c:c + 8], norm="ortho")
                gain = qc**2 / (qc**2 + var)
            gain[0, 0] = 1.0
            out[r:r + 8, c:c + 8] = scipy.fft.idctn(gain * coef, norm="ortho")
    return out[7:7 + H, 7:7 + W]


@pytest.mark.parametrize("wiener", [False, True])
def test_both_rules_against_a_per_patch_oracle(wiener):
    y, guide, psd, level = _inputs(7, N=1, H=32, W=40)
    got, _ = dct_shrink(y, guide if wiener else None, psd=psd, level=level, step=8, threshold=2.7, backend="torch")
    ref = _oracle(y[0, 0].numpy(), guide[0, 0].numpy() if wiener else None, psd[0].numpy(), level[0, 0].numpy(), 2.7)
    assert np.allclose(got[0, 0].numpy(), ref, atol=1e-12)


@pytest.mark.parametrize("step", [1, 2, 3])
def test_wiener_divergence_equals_the_autograd_jacobian_diagonal(step):
    # at a fixed guide the Wiener rule is linear in y: the diagonal of its exact Jacobian is the oracle
    y, guide, psd, level = _inputs(step, N=1, H=20, W=20)
    jac = torch.autograd.functional.jacobian(lambda z: dct_shrink(z, guide, psd=psd, level=level, step=step)[0], y)
    diag = jac.reshape(400, 400).diagonal().reshape(20, 20)
    _, div = dct_shrink(y, guide, psd=psd, level=level, step=step, divergence=True)
    inner = (slice(7, 13), slice(7, 13))  # reflections into the border padding are neglected there
    assert torch.allclose(div[0, 0][inner], diag[inner], atol=1e-12)


def test_constant_planes_and_vanishing_noise():
    c = torch.full((1, 1, 24, 24), 0.123, dtype=torch.float64)
    flat, level = torch.ones(1, 8, 8, dtype=torch.float64), torch.full_like(c, 0.04)
    for guide in (None, c):
        out, _ = dct_shrink(c, guide, psd=flat, level=level)
        assert torch.allclose(out, c, atol=1e-14)
    y, _, psd, _ = _inputs(3, N=1)
    out, _ = dct_shrink(y, y, psd=psd, level=torch.full_like(y, 1e-18), step=1)
    assert torch.allclose(out, y, atol=1e-8)


def test_bad_arguments():
    y, guide, psd, level = _inputs(0)
    with pytest.raises(ValueError, match=r"noisy must have shape \(N, 1, H, W\)"):
        dct_shrink(y[:, 0], psd=psd, level=level)
    with pytest.raises(ValueError, match="psd must have shape"):
        dct_shrink(y, psd=psd[:1], level=level)
    with pytest.raises(ValueError, match="level must have"):
        dct_shrink(y, psd=psd, level=level[..., :5])
    with pytest.raises(ValueError, match="guide must have"):
        dct_shrink(y, guide[..., :5], psd=psd, level=level)
    with pytest.raises(ValueError, match="gradient"):
        dct_shrink(y.requires_grad_(), psd=psd, level=level, backend="numba")
