"""Bounded memory in the filter layer (torch_ifd.planar.filter, .prefilter): tiles, long reaches, batches.

Oracles: the untiled pass (tiles must reproduce it); the reflected-periodic mean for filters far
wider than the image (a unit-integral filter of huge reach averages the image's reflection about its
edge pixel centres, i.e. the mean with the edge rows and columns weighted 1/2); a sample filtered on
its own (batched results must not depend on the other samples).

The memory cases run in a subprocess whose data segment is capped (RLIMIT_DATA): an allocation of
gigabytes fails there at once instead of eating the machine's memory.
"""
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import torch_ifd as ifd
import torch_ifd.planar.filter as filt
from torch_ifd.planar._plan import pass_bytes, tile_plan
from torch_ifd.planar.stack import stack_sigmas
from torch_ifd.planar.prefilter import stack_alignment, stack_reach

ROOT = Path(__file__).resolve().parents[1]
DATA_LIMIT = 1536 * 2**20  # address space for data: torch and numba need about 0.7 GiB of it


@pytest.fixture(scope="module")
def dec():
    return ifd.decompose2d(ifd.anisotropic_gaussian(4.0, 1.5), terms=16)


def maps(B, H, W, seed=0, lo=0.5, hi=3.5):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, 1, H, W, generator=g) * 6.0 - 3.0, lo + (hi - lo) * torch.rand(B, 1, H, W, generator=g))


def count_passes(monkeypatch):
    calls = []
    real = filt.prefilter_stack

    def counting(image, *args, **kwargs):
        calls.append(tuple(image.shape[-2:]))
        return real(image, *args, **kwargs)

    monkeypatch.setattr(filt, "prefilter_stack", counting)
    return calls


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_tiled_equals_one_pass(dec, backend, monkeypatch):
    img = torch.rand(2, 2, 150, 187, generator=torch.Generator().manual_seed(1))
    angle, scale = maps(2, 150, 187, hi=1.5)
    scale = scale[:1]  # batch-1 map: one scale space for the batch
    whole = ifd.ifd_filter2d(img, dec, angle, scale, backend=backend)
    calls = count_passes(monkeypatch)
    tiled = ifd.ifd_filter2d(img, dec, angle, scale, backend=backend, max_memory=2**20)
    assert len(calls) > 4 and all(h < 150 or w < 187 for h, w in calls), calls
    assert float((tiled - whole).abs().max()) <= 1e-5 * float(whole.abs().max())


def test_tiled_quadratic_lookups_equal_one_pass(dec, monkeypatch):
    # quadratic lookups read the curvature planes, one texel further out: the halo still covers them
    img = torch.rand(1, 2, 150, 187, generator=torch.Generator().manual_seed(4))
    angle, scale = maps(1, 150, 187, hi=1.5)
    whole = ifd.ifd_filter2d(img, dec, angle, scale, interpolation="quadratic")
    calls = count_passes(monkeypatch)
    tiled = ifd.ifd_filter2d(img, dec, angle, scale, max_memory=2**20, interpolation="quadratic")
    assert len(calls) > 4, calls
    assert float((tiled - whole).abs().max()) <= 1e-5 * float(whole.abs().max())
    # the plan counts the curvature planes: a quadratic pass tiles where a linear one just fits
    H, W = 150, 187
    sigmas = stack_sigmas(dec.level_sigmas, 0.5, 1.5, 3)[0]
    need = pass_bytes(H, W, 2, len(sigmas), int(5.0 * max(sigmas)) + 1, 4)
    assert tile_plan(img, dec, (0.5, 1.5), 3, need) is None
    assert tile_plan(img, dec, (0.5, 1.5), 3, need, quadratic=True) is not None


def test_tiled_equals_one_pass_constant_transform_and_module(dec):
    img = torch.rand(1, 3, 120, 130, generator=torch.Generator().manual_seed(2))
    layer = ifd.IFDFilter2d(dec, max_memory=2**19)
    for angle, scale in ((0.4, 1.0), (-1.1, 2.5)):
        whole = ifd.ifd_filter2d(img, dec, angle, scale)
        assert float((layer(img, angle, scale) - whole).abs().max()) <= 1e-5 * float(whole.abs().max())


def test_tiled_wide_slices_align_with_decimated_grids(monkeypatch):
    # level sigma 5.9 at scale up to 5: slices up to sigma 30 are computed on grids decimated by 2 and 4
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(3.0, 3.0), terms=4)
    img = torch.rand(1, 1, 200, 720, generator=torch.Generator().manual_seed(3))
    angle, scale = maps(1, 200, 720, lo=2.0, hi=5.0)
    sigmas = stack_sigmas(dec.level_sigmas, float(scale.min()), float(scale.max()), 3)[0]
    assert stack_alignment(sigmas) >= 4 and stack_reach(sigmas) > 5 * max(sigmas)
    whole = ifd.ifd_filter2d(img, dec, angle, scale)
    calls = count_passes(monkeypatch)
    tiled = ifd.ifd_filter2d(img, dec, angle, scale, max_memory=2**20)
    assert len(calls) >= 3  # crops start at columns that are multiples of the decimation factor
    assert float((tiled - whole).abs().max()) <= 1e-5 * float(whole.abs().max())


def test_tiled_gradient_equals_one_pass(dec):
    img = torch.rand(1, 1, 100, 90, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    angle, scale = (m.double() for m in maps(1, 100, 90, hi=1.0))
    grads = []
    for max_memory in (None, 2**18):
        x = img.clone().requires_grad_()
        a = angle.clone().requires_grad_()
        out = ifd.ifd_filter2d(x, dec, a, scale, max_memory=max_memory)
        (out * torch.linspace(0, 1, out.numel(), dtype=torch.float64).view_as(out)).sum().backward()
        grads.append((out.detach(), x.grad, a.grad))
    for one, tiled in zip(*grads):
        assert torch.allclose(one, tiled, rtol=0, atol=1e-12)


def test_large_images_tile_by_default(dec, monkeypatch):
    monkeypatch.setattr(filt, "DEFAULT_MAX_MEMORY", 2**20)
    calls = count_passes(monkeypatch)
    img = torch.rand(1, 1, 160, 160)
    ifd.ifd_filter2d(img, dec, 0.3, torch.full((1, 1, 160, 160), 1.5))
    assert len(calls) > 1
    calls.clear()
    ifd.ifd_filter2d(img[..., :40, :40], dec, 0.3, 1.5)  # small: one pass
    assert calls == [(40, 40)]


def test_max_memory_is_validated(dec):
    with pytest.raises(ValueError, match="max_memory"):
        ifd.ifd_filter2d(torch.rand(1, 1, 8, 8), dec, max_memory=0)
    with pytest.raises(ValueError, match="max_memory"):
        ifd.IFDFilter2d(dec, max_memory=-5)


def test_half_maps_are_cast_per_tile(dec):
    img = torch.rand(1, 1, 90, 90, generator=torch.Generator().manual_seed(5))
    angle, scale = maps(1, 90, 90, hi=1.0)
    want = ifd.ifd_filter2d(img, dec, angle.half().float(), scale.half().float())
    got = ifd.ifd_filter2d(img, dec, angle.half(), scale.half(), max_memory=2**19)
    assert got.dtype == torch.float32
    assert float((got - want).abs().max()) <= 1e-5


# ------------------------------------------------------------------ out= and in place
@pytest.mark.parametrize("channels", [1, 3])
def test_in_place_tiled_equals_one_pass(dec, channels, monkeypatch):
    # halos wider than the tiles: a band's halo reaches rows of two bands above it
    img = torch.rand(1, channels, 150, 187, generator=torch.Generator().manual_seed(7))
    angle, scale = maps(1, 150, 187, hi=2.5)
    whole = ifd.ifd_filter2d(img, dec, angle, scale)
    tile, halo = tile_plan(img, dec, (float(scale.min()), float(scale.max())), 3, 2**20)
    assert halo > tile
    calls = count_passes(monkeypatch)
    x = img.clone()
    got = ifd.ifd_filter2d(x, dec, angle, scale, max_memory=2**20, out=x)
    assert got is x and len(calls) > 4
    assert float((x - whole).abs().max()) <= 1e-5 * float(whole.abs().max())


def test_in_place_batches_and_modules(dec):
    img = torch.rand(2, 2, 96, 110, generator=torch.Generator().manual_seed(8))
    angle, scale = maps(2, 96, 110)
    scale[1] = scale[1] * 2.0  # per-sample scale spaces: each sample filtered into its own slice of out
    whole = ifd.ifd_filter2d(img, dec, angle, scale)
    x = img.clone()
    ifd.IFDFilter2d(dec, max_memory=2**19)(x, angle, scale, out=x)
    assert float((x - whole).abs().max()) <= 1e-5 * float(whole.abs().max())
    x = img.clone()  # untiled, in place
    ifd.ifd_filter2d(x, dec, angle, scale, out=x)
    assert float((x - whole).abs().max()) <= 1e-6 * float(whole.abs().max())


def test_out_of_any_strides(dec):
    img = torch.rand(1, 3, 90, 100, generator=torch.Generator().manual_seed(9))
    angle, scale = maps(1, 90, 100, hi=1.5)
    whole = ifd.ifd_filter2d(img, dec, angle, scale)
    for max_memory in (None, 2**19):
        out = torch.full((1, 90, 100, 3), float("nan")).permute(0, 3, 1, 2)  # channels-last view
        assert ifd.ifd_filter2d(img, dec, angle, scale, max_memory=max_memory, out=out) is out
        assert float((out - whole).abs().max()) <= 1e-5 * float(whole.abs().max())


def test_out_is_validated(dec):
    img = torch.rand(1, 1, 40, 40)
    angle, scale = maps(1, 40, 40)
    with pytest.raises(TypeError, match="out must be a torch.Tensor"):
        ifd.ifd_filter2d(img, dec, angle, scale, out=img.numpy())
    for bad in (torch.empty(1, 1, 40, 41), torch.empty(1, 1, 40, 40, dtype=torch.float64)):
        with pytest.raises(ValueError, match=r"out must have the image's shape \(1, 1, 40, 40\), dtype torch.float32"):
            ifd.ifd_filter2d(img, dec, angle, scale, out=bad)
    wide = torch.rand(1, 1, 40, 41)
    with pytest.raises(ValueError, match="out shares memory with image but is not image itself"):
        ifd.ifd_filter2d(wide[..., :40], dec, angle, scale, out=wide[..., 1:])
    with pytest.raises(ValueError, match="out must not share memory with angle"):
        ifd.ifd_filter2d(img, dec, angle, scale, out=angle)
    x = img.clone().requires_grad_()
    with pytest.raises(ValueError, match="out= does not support automatic differentiation"):
        ifd.ifd_filter2d(x, dec, angle, scale, out=torch.empty_like(img))
    with torch.no_grad():  # inference in place is what out= is for
        y = img.clone()
        ifd.ifd_filter2d(y, dec, angle, scale, out=y)


# ------------------------------------------------------------------ batches
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_sample_result_does_not_depend_on_the_batch(dec, backend):
    # before: one scale space spanned both samples' scales, and sample 0 moved by 4e-5 relative
    img = torch.rand(2, 1, 40, 44, generator=torch.Generator().manual_seed(6))
    angle, scale = maps(2, 40, 44)
    scale[1] = scale[1] * 4.0  # sample 1 spans scales 2..14
    both = ifd.ifd_filter2d(img, dec, angle, scale, backend=backend)
    for b in range(2):
        alone = ifd.ifd_filter2d(img[b:b + 1], dec, angle[b:b + 1], scale[b:b + 1], backend=backend)
        assert torch.equal(both[b:b + 1], alone)


# ------------------------------------------------------------------ long reaches on small images
def run_capped(code: str) -> str:
    """Run ``code`` in a fresh interpreter whose data segment is capped at DATA_LIMIT; return its stdout."""
    prelude = f"import resource; resource.setrlimit(resource.RLIMIT_DATA, ({DATA_LIMIT}, {DATA_LIMIT}))\n"
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", prelude + textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=300, env=env, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


REFLECTED_MEAN = """
import torch, torch_ifd as ifd
def reflected_mean(img):  # mean of the reflection about the edge pixel centres, per (B, C)
    wy = torch.ones(img.shape[-2], dtype=torch.float64); wy[[0, -1]] = 0.5
    wx = torch.ones(img.shape[-1], dtype=torch.float64); wx[[0, -1]] = 0.5
    w = wy[:, None] * wx[None, :]
    return (img.double() * w).sum((-2, -1)) / w.sum()
dec = ifd.decompose2d(ifd.anisotropic_gaussian(4.0, 1.5), terms=16)
img = torch.rand(1, 2, 16, 16, generator=torch.Generator().manual_seed(0))
"""


def test_scale_map_up_to_1e6_on_a_small_image():
    # before: _upsample interpolated each wide slice to its whole ((hc - 1) f + 1)^2 grid: 3.2 GB
    out = run_capped(REFLECTED_MEAN + """
scale = torch.ones(1, 1, 16, 16); scale[..., 8:, :] = 1e6
out = ifd.ifd_filter2d(img, dec, 0.3, scale)
far = out[..., 8:, :].double()
print(float((far - reflected_mean(img)[..., None, None]).abs().max()), bool(torch.isfinite(out).all()))
""")
    err, finite = out.split()
    assert finite == "True" and float(err) < 2e-3


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_constant_scale_1e3_on_a_small_image(backend):
    # before (torch backend): the slices were reflect-padded by the whole reach, 8.8 GB
    out = run_capped(REFLECTED_MEAN + f"""
out = ifd.ifd_filter2d(img, dec, 0.3, 1e3, backend={backend!r})
print(float((out.double() - reflected_mean(img)[..., None, None]).abs().max()))
""")
    assert float(out) < 2e-3
