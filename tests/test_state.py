"""Module state follows .to(): after ``module.to(device)`` no tensor of a module, of its
precomputed containers or of their attributes is left on another device (torch_ifd._state).

The meta device holds no data and stands in for a GPU; the test also runs on CUDA when present.
"""
import dataclasses

import numpy as np
import pytest
import torch

import torch_ifd as ifd
from torch_ifd.sphere import GGX, SphericalIFD

NAMES = ["IFDFilter2d", "IFDFilter2d learnable", "IFDFilter2d prefiltered", "IFDFilter2d family", "SphericalIFD",
         "SphericalIFD prefiltered", "SphericalIFD MERL", "AnisotropicSmoothing", "AnisotropicSmoothing scale map"]
DEVICES = ["meta"] + (["cuda"] if torch.cuda.is_available() else [])


def tensors_of(obj, path="module", seen=None):
    """Every tensor reachable from ``obj`` through attributes, containers and submodules, by path."""
    seen = set() if seen is None else seen
    if id(obj) in seen or obj is None or isinstance(obj, (str, bytes, int, float, bool, np.ndarray, torch.dtype, type)):
        return []
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        return [(path, obj)]
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple, set)):
        items = enumerate(obj)
    elif dataclasses.is_dataclass(obj):
        items = ((f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj))
    elif hasattr(obj, "__dict__"):
        items = vars(obj).items()
    else:
        return []
    return [hit for k, v in items for hit in tensors_of(v, f"{path}.{k}", seen)]


def left_behind(module, device):
    module.to(device)
    return [p for p, t in tensors_of(module) if t.device.type != torch.device(device).type]


@pytest.fixture(scope="module")
def decs():
    return (ifd.decompose2d(ifd.anisotropic_gaussian(4.0, 1.5), terms=8),
            ifd.decompose2d_family([ifd.anisotropic_gaussian(4.0, 1.5), ifd.anisotropic_gaussian(4.0, 3.0)], terms=8))


def build(name, decs):
    dec, fam = decs
    if name.startswith("IFDFilter2d"):
        m = ifd.IFDFilter2d(fam if "family" in name else dec, learnable_weights="learnable" in name)
        if "prefiltered" in name:
            m.prefilter(torch.rand(1, 2, 16, 16), (1.0, 2.0))
        return m
    if name == "SphericalIFD MERL":  # a BRDF that holds data (the measured table) moves too
        from torch_ifd.sphere.merl import MERL, merl_table_from_brdf

        return SphericalIFD(MERL(merl_table_from_brdf(GGX(0.5), (8, 8, 16))[0], lobe_width=0.5), order=3, lights=4,
                            view_samples=4)
    if name.startswith("SphericalIFD"):
        m = SphericalIFD(GGX(0.4), order=3, lights=4, view_samples=4, param_samples=3)
        if "prefiltered" in name:
            m.prefilter(torch.rand(3, 16, 32, dtype=torch.float64) + 0.1)
            m.tables(with_param=True)  # the parameter table too
        return m
    return ifd.AnisotropicSmoothing(scale=torch.ones(1, 1, 8, 8) if "map" in name else 1.0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", NAMES)
def test_no_tensor_left_behind(decs, name, device):
    m = build(name, decs)
    if name != "AnisotropicSmoothing":  # (a float scale: no tensor at all)
        assert tensors_of(m), "the walk must see the module's tensors"
    assert left_behind(m, device) == []


def test_float64_tables_kept_under_half_and_moved_state_still_shades():
    env = torch.rand(3, 16, 32, dtype=torch.float64) + 0.1
    shader = SphericalIFD(GGX(0.4), order=3, lights=4, view_samples=4).prefilter(env)
    gb = ifd.sphere.sphere_gbuffer(6)
    want = shader(gb["normal"].float(), gb["view"].float(), mask=gb["mask"])
    shader.half()
    assert shader.weights.dtype == torch.float64 and shader.environment.atlas.dtype == torch.float64
    got = shader(gb["normal"].half(), gb["view"].half(), mask=gb["mask"])  # before: "Unsupported dtype Half"
    assert got.dtype == torch.float16
    assert float((got.float() - want).abs().max()) < 2e-2 * float(want.abs().max())
    assert torch.allclose(shader.float()(gb["normal"].float(), gb["view"].float(), mask=gb["mask"]), want)


def test_exact_filter2d_allocates_on_the_input_device():
    # before: out and the window offsets were CPU tensors whatever the input's device
    img = torch.rand(1, 2, 6, 7, device="meta")
    out = ifd.exact_filter2d(img, ifd.anisotropic_gaussian_fn(1.5, 1.0), 3, angle=0.3)
    assert out.device.type == "meta" and out.shape == (1, 2, 6, 7)
