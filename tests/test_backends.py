"""The backend layer (torch_ifd._backends), tried as a PyTorch user would: DataLoader workers, thread
counts, torch.compile, forward-mode AD and forced backends. Each test failed before the layer existed.

The oracles are the torch path (autograd, any device) and central finite differences in float64.
"""
import os
import subprocess
import sys
import textwrap

import numba
import pytest
import torch
import torch.autograd.forward_ad as fwAD

import torch_ifd as ifd
from torch_ifd.sphere import GGX, SphericalIFD, sphere_gbuffer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(script: str, timeout: float = 240) -> str:
    """Run ``script`` in a fresh interpreter (threading layers and dynamo state are per process)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("NUMBA_THREADING_LAYER", None)
    res = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True,
                         timeout=timeout, env=env, cwd=ROOT)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return res.stdout


def _gbuffer(size):
    gb = sphere_gbuffer(size)
    return gb["normal"], gb["view"], gb["mask"]


@pytest.fixture(scope="module")
def dec():
    return ifd.decompose2d(ifd.anisotropic_gaussian(6.0, 2.0), terms=16)


@pytest.mark.parametrize("parent_used_layer", [False, True])
def test_dataloader_two_workers_after_torch_openmp(parent_used_layer):
    # before: the workers hung (cold parent) or died with "fork() called from a process already
    # using GNU OpenMP" (warm parent); the DataLoader timeout turns both into an error here
    out = _run(f"""
        import torch, torch_ifd as ifd
        torch.manual_seed(0)
        layer = ifd.IFDFilter2d(ifd.decompose2d(ifd.anisotropic_gaussian(6.0, 2.0), terms=16))
        smoother = ifd.AnisotropicSmoothing(strength=1.0)
        shader = ifd.SphericalIFD(ifd.sphere.GGX(0.4), order=3, lights=2, view_samples=4).prefilter(torch.rand(3, 8, 16) + 0.1)
        gb = ifd.sphere.sphere_gbuffer(8, dtype=torch.float32)
        class DS(torch.utils.data.Dataset):
            def __len__(s): return 4
            def __getitem__(s, i):
                g = torch.Generator().manual_seed(i)
                x = torch.rand(1, 3, 32, 32, generator=g)
                a = torch.rand(1, 1, 32, 32, generator=g)
                return layer(x, angle=a)[0], smoother(x)[0], shader(gb["normal"], gb["view"], mask=gb["mask"])[0] * (1 + i)
        torch.nn.functional.conv2d(torch.rand(1, 3, 64, 64), torch.rand(3, 3, 5, 5)).sum()  # torch's OpenMP pool
        if {parent_used_layer}:
            DS()[0]
        got = list(torch.utils.data.DataLoader(DS(), batch_size=2, num_workers=2, timeout=60))
        want = [DS()[i] for i in range(4)]
        err = max(float((got[i // 2][k][i % 2] - want[i][k]).abs().max()) for i in range(4) for k in range(3))
        print("ERR", err)
    """)
    assert float(out.split("ERR")[1]) < 1e-5


def test_torch_set_num_threads_governs_numba(dec):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        ifd.IFDFilter2d(dec)(torch.rand(1, 1, 16, 16), angle=torch.rand(1, 1, 16, 16))
        assert numba.get_num_threads() == 1
        n = min(2, numba.config.NUMBA_NUM_THREADS)
        torch.set_num_threads(n)
        ifd.IFDFilter2d(dec)(torch.rand(1, 1, 16, 16), angle=torch.rand(1, 1, 16, 16))
        assert numba.get_num_threads() == n
    finally:
        torch.set_num_threads(before)


def test_torch_compile_cold_call_equals_eager():
    # before: AssertionError "exception table entry start instruction has no offset" on the first
    # call of a fresh process (dynamo traced into numba's dispatcher)
    out = _run("""
        import torch, torch_ifd as ifd
        from torch_ifd.sphere import GGX, SphericalIFD, sphere_gbuffer
        torch.manual_seed(0)
        layer = ifd.IFDFilter2d(ifd.decompose2d(ifd.anisotropic_gaussian(6.0, 2.0), terms=16))
        x, a = torch.rand(1, 3, 24, 24), torch.rand(1, 1, 24, 24)
        got = torch.compile(layer, backend="eager")(x, angle=a)
        err = float((got - layer(x, angle=a)).abs().max())
        shader = SphericalIFD(GGX(0.4), order=4, lights=4, view_samples=8, azimuth_samples=4)
        shader.prefilter(torch.rand(3, 16, 32) + 0.1)
        gb = sphere_gbuffer(16)
        n, v, m = gb["normal"], gb["view"], gb["mask"]
        got = torch.compile(shader, backend="eager")(n, v, mask=m)
        err = max(err, float((got - shader(n, v, mask=m)).abs().max()))
        print("ERR", err)
    """)
    assert float(out.split("ERR")[1]) < 1e-5


def test_forward_mode_ad_routes_to_torch(dec):
    # before: dual tensors do not require_grad, so auto picked numba and the tangent came back None
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 2, 20, 20, generator=g, dtype=torch.float64)
    tx = torch.randn(x.shape, generator=g, dtype=torch.float64)
    layer = ifd.IFDFilter2d(dec)
    with fwAD.dual_level():
        out = fwAD.unpack_dual(layer(fwAD.make_dual(x, tx), angle=0.4, scale=1.3))  # shift path: slices, axpys
    assert out.tangent is not None
    eps = 1e-6
    fd = (layer(x + eps * tx, angle=0.4, scale=1.3) - layer(x - eps * tx, angle=0.4, scale=1.3)) / (2 * eps)
    assert torch.allclose(out.tangent, fd, atol=1e-7)
    # per-pixel maps take grid_sample, whose forward derivative PyTorch does not implement: an error, not None
    a = torch.rand(1, 1, 20, 20, generator=g, dtype=torch.float64)
    with fwAD.dual_level(), pytest.raises(NotImplementedError, match="forward AD"):
        layer(fwAD.make_dual(x, tx), angle=a)
    with fwAD.dual_level(), pytest.raises(ValueError, match="tangent"):
        ifd.IFDFilter2d(dec, backend="numba")(fwAD.make_dual(x, tx), angle=a)


def test_forward_mode_ad_through_spherical_roughness_map():
    shader = SphericalIFD(GGX(0.4), order=4, lights=4, view_samples=8, azimuth_samples=4, param_samples=4,
                          param_range=(0.2, 0.6)).prefilter(torch.rand(3, 16, 32, dtype=torch.float64) + 0.1)
    n, v, m = _gbuffer(8)
    alpha = torch.full((1, 1, 8, 8), 0.4, dtype=torch.float64)
    with fwAD.dual_level(), pytest.raises(NotImplementedError, match="forward AD"):  # before: tangent None
        shader(n, v, params={"alpha": fwAD.make_dual(alpha, torch.rand_like(alpha))}, mask=m)


def test_forced_numba_raises_where_it_cannot_run():
    shader = SphericalIFD(GGX(0.4), order=3, lights=0, lookup="sh", backend="numba", view_samples=8)
    shader.prefilter(torch.rand(3, 16, 32) + 0.1)
    n, v, m = _gbuffer(8)
    with pytest.raises(ValueError, match="backend='numba' cannot run.*lookup='sh'"):
        shader(n, v, mask=m)  # before: silently ran the torch path
    with pytest.raises(ValueError, match="backend must be one of"):
        SphericalIFD(GGX(0.4), order=3, lights=0, backend="cuda")
