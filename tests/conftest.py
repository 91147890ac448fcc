"""Shared fixtures: one intra-op thread, the numba kernels compiled once, a private decomposition cache."""
import pytest
import torch


@pytest.fixture
def one_thread():
    """Tiny products: intra-op threads only add overhead (a lot on a loaded machine); restored after."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(saved)


@pytest.fixture(scope="session", autouse=True)
def decomposition_cache(tmp_path_factory):
    """Fits made by the tests go to a temporary folder, never to the user's ~/.cache (packaged files still load)."""
    mp = pytest.MonkeyPatch()
    folder = tmp_path_factory.mktemp("torch_ifd_cache")
    mp.setenv("TORCH_IFD_CACHE", str(folder))
    yield folder
    mp.undo()


@pytest.fixture(scope="session", autouse=True)
def numba_kernels(decomposition_cache):
    """Compile (or load from numba's cache) every fused kernel once per test process, on tiny inputs."""
    import torch_ifd as ifd
    from torch_ifd.sphere import GGX, SphericalIFD

    dec = ifd.decompose2d(ifd.anisotropic_gaussian(3.0, 1.5), terms=4)
    for dtype in (torch.float32, torch.float64):
        x = torch.rand(1, 1, 8, 8, dtype=dtype)
        layer = ifd.IFDFilter2d(dec, backend="numba")
        layer(x, angle=torch.rand(1, 1, 8, 8, dtype=dtype))  # gather kernel
        layer(x, angle=0.3)  # shift kernel
    shader = SphericalIFD(GGX(0.4), order=2, lights=2, view_samples=4, backend="numba")
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1)
    shader.prefilter(torch.rand(3, 8, 16, dtype=torch.float64) + 0.1)(n, n)  # shading and light kernels
