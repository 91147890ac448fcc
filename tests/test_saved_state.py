"""Saved state: state_dict round trips, whole-module torch.save, deepcopy, versioned decomposition
files, and prefiltered modules in DataLoader workers.

Oracles: the module that was saved (a restored module must give bit-identical outputs); the
previous on-disk format written out explicitly, field by field, as torch_ifd 0.1 wrote it.
"""
import copy
import io

import numpy as np
import pytest
import torch

import torch_ifd as ifd
from torch_ifd.planar import Decomposition2d
from torch_ifd.planar.decompose import SAVE_FORMAT, SAVE_VERSION
from torch_ifd.sphere import GGX, SphericalIFD


@pytest.fixture(scope="module")
def dec():
    return ifd.decompose2d(ifd.anisotropic_gaussian(4.0, 1.5), terms=8)


@pytest.fixture(scope="module")
def fam():
    return ifd.decompose2d_family([ifd.anisotropic_gaussian(4.0, 1.5), ifd.anisotropic_gaussian(4.0, 3.0)], terms=8)


def roundtrip(obj, **load_kw):
    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    return torch.load(buf, **load_kw)


def image_and_maps(seed=0, C=2, H=20, W=24):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(1, C, H, W, generator=g), torch.rand(1, 1, H, W, generator=g) * 3,
            1 + torch.rand(1, 1, H, W, generator=g))


# ------------------------------------------------------------------ IFDFilter2d
@pytest.mark.parametrize("learnable", [False, True])
def test_filter_state_dict_roundtrip_keeps_trained_weights(dec, fam, learnable):
    img, angle, scale = image_and_maps()
    for d, param in ((dec, None), (fam, torch.full((1, 1, 20, 24), 0.4))):
        layer = ifd.IFDFilter2d(d, learnable_weights=learnable)
        with torch.no_grad():  # "trained": weights that differ from the decomposition's
            layer.weights.mul_(torch.linspace(0.5, 1.5, layer.weights.shape[-1], dtype=layer.weights.dtype))
        state = roundtrip(layer.state_dict(), weights_only=True)
        assert set(state) == {"weights", "offsets", "levels", "level_sigmas"}
        fresh = ifd.IFDFilter2d(d, learnable_weights=learnable)
        fresh.load_state_dict(state)
        assert isinstance(fresh.weights, torch.nn.Parameter) == learnable
        assert torch.equal(fresh(img, angle, scale, param), layer(img, angle, scale, param))


def test_filter_whole_module_save_and_deepcopy(dec):
    img, angle, scale = image_and_maps()
    layer = ifd.IFDFilter2d(dec, learnable_weights=True)
    layer.prefilter(img, (1.0, 2.0))
    want = layer.filter(angle, scale)  # the numba path caches its channels-last view
    for other in (roundtrip(layer, weights_only=False), copy.deepcopy(layer)):
        assert torch.equal(other.filter(angle, scale), want)
        assert torch.equal(other(img, angle, scale), layer(img, angle, scale))
        # one stack: the buffer and the container share it
        assert other.prefiltered_stack.untyped_storage().data_ptr() == other.prefiltered.stack.untyped_storage().data_ptr()
    twin = copy.deepcopy(layer)
    with torch.no_grad():
        twin.weights.zero_()
    assert torch.equal(layer.filter(angle, scale), want)  # the copy is independent


# ------------------------------------------------------------------ other modules
def test_spherical_ifd_state_dict_save_and_deepcopy():
    env = torch.rand(3, 16, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) + 0.1
    gb = ifd.sphere.sphere_gbuffer(6)
    args = dict(order=3, lights=4, view_samples=4, param_samples=3)
    shader = SphericalIFD(GGX(0.4), **args).prefilter(env)
    want = shader(gb["normal"], gb["view"], mask=gb["mask"])
    fresh = SphericalIFD(GGX(0.4), **args)
    fresh.load_state_dict(roundtrip(shader.state_dict(), weights_only=True))  # tables rebuild from the BRDF
    assert torch.equal(fresh.prefilter(env)(gb["normal"], gb["view"], mask=gb["mask"]), want)
    for other in (roundtrip(shader, weights_only=False), copy.deepcopy(shader)):
        assert torch.equal(other(gb["normal"], gb["view"], mask=gb["mask"]), want)


@pytest.mark.parametrize("make", [lambda: ifd.Denoiser(sigma=0.05, tile_size=None),
                                  lambda: ifd.AnisotropicSmoothing(scale=torch.full((1, 1, 24, 24), 1.5), strength=0.5)])
def test_denoiser_and_smoother_save_and_deepcopy(make):
    img = torch.rand(1, 1, 24, 24, generator=torch.Generator().manual_seed(2))
    module = make()
    want = module(img)
    fresh = make()
    fresh.load_state_dict(roundtrip(module.state_dict(), weights_only=True))
    for other in (fresh, roundtrip(module, weights_only=False), copy.deepcopy(module)):
        assert torch.equal(other(img), want)


# ------------------------------------------------------------------ decomposition files
def test_decomposition_files_carry_a_version(dec, tmp_path):
    dec.save(tmp_path / "d.pt")
    raw = torch.load(tmp_path / "d.pt", weights_only=True)
    assert raw["format"] == SAVE_FORMAT and raw["version"] == SAVE_VERSION == 2
    assert raw["torch_ifd_version"] == ifd.__version__


def test_decomposition_reads_version_1_files(fam, tmp_path):
    # the layout torch_ifd 0.1 wrote: the version inside the format tag, no other metadata
    v1 = {"format": "torch_ifd.Decomposition2d/1", "weights": fam.weights, "offsets": fam.offsets,
          "levels": fam.levels, "level_sigmas": fam.level_sigmas, "kernel_error": fam.kernel_error,
          "target": fam.target, "is_family": True}
    torch.save(v1, tmp_path / "v1.pt")
    back = Decomposition2d.load(tmp_path / "v1.pt")
    for name in ("weights", "offsets", "levels", "level_sigmas", "target"):
        assert torch.equal(getattr(back, name), getattr(fam, name))
    assert back.is_family and torch.equal(torch.as_tensor(back.kernel_error), torch.as_tensor(fam.kernel_error))


def test_packaged_decompositions_still_load():
    files = sorted(ifd.decomposition_cache.PACKAGED_DECOMPOSITIONS.glob("*.pt"))
    assert files
    for path in files:
        assert Decomposition2d.load(path).num_terms > 0


def test_decomposition_newer_or_incomplete_files_refused(dec, tmp_path):
    state = dec.state_dict()
    torch.save(dict(state, version=SAVE_VERSION + 1), tmp_path / "new.pt")
    with pytest.raises(ValueError, match="newer"):
        Decomposition2d.load(tmp_path / "new.pt")
    torch.save({k: v for k, v in state.items() if k != "offsets"}, tmp_path / "part.pt")
    with pytest.raises(ValueError, match="offsets"):
        Decomposition2d.load(tmp_path / "part.pt")


@pytest.mark.parametrize("keep", [0.0, 0.3, 0.9])
def test_truncated_decomposition_file_raises_a_clear_error(dec, tmp_path, keep):
    # before: a raw torch RuntimeError ("PytorchStreamReader failed reading zip archive")
    dec.save(tmp_path / "d.pt")
    data = (tmp_path / "d.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[:int(len(data) * keep)])
    with pytest.raises(ValueError, match=r"cut\.pt.*truncated"):
        Decomposition2d.load(tmp_path / "cut.pt")
    with pytest.raises(FileNotFoundError):
        Decomposition2d.load(tmp_path / "missing.pt")


# ------------------------------------------------------------------ DataLoader workers
def stack_copies(layer) -> int:
    """Distinct memory blocks holding a stack-sized array, among the layer's tensors and numpy arrays."""
    pre = layer.prefiltered
    size = pre.nbytes
    ptrs = set()
    for value in (layer.prefiltered_stack, pre.stack, pre._channels_last):
        if isinstance(value, torch.Tensor) and value.numel() * value.element_size() >= size:
            ptrs.add(value.data_ptr())
        elif isinstance(value, np.ndarray) and value.nbytes >= size:
            ptrs.add(value.__array_interface__["data"][0])
    return len(ptrs)


class PrefilteredDataset(torch.utils.data.Dataset):
    """Filters one prefiltered image with a different angle per item (a typical augmentation)."""

    def __init__(self, layer):
        self.layer = layer

    def __len__(self):
        return 3

    def __getitem__(self, i):
        out = self.layer.filter(angle=torch.full((1, 1, 20, 24), 0.5 * i), scale=1.5)
        return out[0], stack_copies(self.layer)


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_prefiltered_module_in_a_dataloader_worker_holds_one_stack(dec, context):
    img, _, _ = image_and_maps(C=3)
    layer = ifd.IFDFilter2d(dec)
    layer.prefilter(img, (1.0, 2.0))
    want = [layer.filter(angle=torch.full((1, 1, 20, 24), 0.5 * i), scale=1.5)[0] for i in range(3)]
    assert stack_copies(layer) == 1  # before: the numba path cached a second, channels-last copy
    loader = torch.utils.data.DataLoader(PrefilteredDataset(layer), batch_size=None, num_workers=1,
                                         multiprocessing_context=context)
    got = list(loader)
    assert [copies for _, copies in got] == [1, 1, 1]
    for (out, _), ref in zip(got, want):  # (workers run one thread: fastmath vector remainders move the last bit)
        torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-7)
