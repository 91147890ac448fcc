"""Tests for torch_ifd.transforms: equal to the functions they wrap, pickle, and work in DataLoader workers."""
import math
import pickle

import pytest
import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info

import torch_ifd as ifd
from torch_ifd.planar import sample_prefiltered
from torch_ifd.transforms import DenoiseTransform, IFDTransform, PrefilteredLookup


@pytest.fixture(scope="module")
def dec():
    return ifd.decompose2d(ifd.anisotropic_gaussian(4.0, 1.5), terms=12)


def _image(C=3, H=32, W=40, seed=0):
    return torch.rand(C, H, W, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------------------------------------
# IFDTransform
# ------------------------------------------------------------------------------------------------


def test_ifd_transform_equals_the_function_for_one_image_and_a_batch(dec, one_thread):
    t = IFDTransform(dec, angle=0.7, scale=1.5)
    x = _image()
    expected = ifd.ifd_filter2d(x[None], dec, 0.7, 1.5)
    assert torch.equal(t(x), expected[0])
    batch = torch.stack([x, _image(seed=1)])
    assert torch.equal(t(batch), ifd.ifd_filter2d(batch, dec, 0.7, 1.5))


def test_ifd_transform_draws_in_its_ranges_and_reports_them(dec, one_thread):
    t = IFDTransform(dec, angle=(-1.0, 2.0), scale=(0.5, 4.0), return_params=True)
    torch.manual_seed(3)
    draws = [t.draw() for _ in range(400)]
    angles = torch.tensor([d["angle"] for d in draws])
    logs = torch.tensor([math.log2(d["scale"]) for d in draws])
    assert float(angles.min()) >= -1.0 and float(angles.max()) <= 2.0 and float(angles.std()) > 0.5
    assert float(logs.min()) >= -1.0 and float(logs.max()) <= 2.0
    assert abs(float(logs.mean()) - 0.5) < 0.15  # log-uniform: as many octaves below as above the middle
    assert all(d["param"] is None for d in draws)
    x = _image(C=1)
    torch.manual_seed(5)
    out, values = t(x)
    assert torch.equal(out, ifd.ifd_filter2d(x[None], dec, values["angle"], values["scale"])[0])
    torch.manual_seed(5)
    again, same = t(x)
    assert same == values and torch.equal(again, out)  # reproducible from torch.manual_seed


def test_ifd_transform_family_profile_and_gradient(one_thread):
    fam = ifd.decompose2d_family([ifd.anisotropic_gaussian(3.0, s) for s in (1.0, 3.0)], terms=8)
    t = IFDTransform(fam, angle=0.3, param=(0.0, 1.0), return_params=True)
    x = _image(C=1, H=24, W=24).requires_grad_()
    out, values = t(x)
    assert 0.0 <= values["param"] <= 1.0
    torch.testing.assert_close(out, ifd.ifd_filter2d(x[None], fam, 0.3, 1.0, values["param"])[0])
    out.sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())


@pytest.mark.parametrize("kwargs, error, needle", [
    (dict(angle=(0.0, 1.0, 2.0)), ValueError, "angle must be a number or a \\(low, high\\) pair"),
    (dict(scale=0.0), ValueError, "scale"),
    (dict(scale=(0.0, 2.0)), ValueError, "scale\\[0\\]"),
    (dict(scale=(2.0, 1.0)), ValueError, "scale\\[1\\]"),
    (dict(angle="x"), TypeError, "angle"),
    (dict(backend="cuda"), ValueError, "backend"),
])
def test_ifd_transform_rejects_bad_arguments(dec, kwargs, error, needle):
    with pytest.raises(error, match=needle):
        IFDTransform(dec, **kwargs)


def test_transforms_reject_images_of_the_wrong_rank(dec):
    for t in (IFDTransform(dec), DenoiseTransform(sigma=0.1)):
        with pytest.raises(ValueError, match=r"image must have shape \(C, H, W\) or \(B, C, H, W\)"):
            t(torch.rand(16, 16))


# ------------------------------------------------------------------------------------------------
# DenoiseTransform
# ------------------------------------------------------------------------------------------------


def test_denoise_transform_equals_denoise(one_thread):
    x = (_image(H=48, W=48) * 0.2 + 0.4)
    t = DenoiseTransform(sigma=0.05, strength=1.5)
    assert torch.equal(t(x), ifd.denoise(x[None], sigma=0.05, strength=1.5)[0])
    batch = torch.stack([x, x.flip(-1)])
    assert torch.equal(t(batch), ifd.denoise(batch, sigma=0.05, strength=1.5))
    assert "strength=1.5" in repr(t)
    with pytest.raises(ValueError, match="strength"):
        DenoiseTransform(strength=9.0)


# ------------------------------------------------------------------------------------------------
# PrefilteredLookup
# ------------------------------------------------------------------------------------------------


def test_prefiltered_lookup_equals_the_filtered_image_at_pixel_centres(dec, one_thread):
    x = _image()
    lookup = PrefilteredLookup(dec, x, scale_range=(1.0, 2.0))
    ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(40.0), indexing="ij")
    points = torch.stack([xs.flatten(), ys.flatten()], dim=1)
    for scale in (1.0, 2.0):
        values = lookup(points, angle=0.4, scale=scale)
        image = ifd.ifd_filter2d(x[None], dec, 0.4, scale)  # whole-image filtering, another code path
        torch.testing.assert_close(values, image.reshape(3, -1), rtol=1e-4, atol=1e-5)
    # per-point angle and scale, off the pixel grid: the lookups of sample_prefiltered
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(50, 2, generator=g) * torch.tensor([39.0, 31.0])
    ang, sc = torch.rand(50, generator=g) * 6 - 3, 1 + torch.rand(50, generator=g)
    pre = ifd.planar.prefilter_stack(x[None], dec, (1.0, 2.0))
    assert torch.equal(lookup(pts, ang, sc), sample_prefiltered(pre, dec, pts[None], ang[None], sc[None])[0])


def test_prefiltered_lookup_errors(dec):
    with pytest.raises(ValueError, match="image must be one image"):
        PrefilteredLookup(dec, torch.rand(2, 1, 16, 16))
    lookup = PrefilteredLookup(dec, torch.rand(1, 16, 16), scale_range=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"points must be a tensor of shape \(P, 2\)"):
        lookup(torch.rand(1, 5, 2))
    with pytest.raises(ValueError, match="scale"):
        lookup(torch.rand(5, 2), scale=8.0)  # outside the prefiltered range


def test_pickles_carry_the_stack_once_and_give_the_same_results(dec, one_thread):
    x = _image()
    lookup = PrefilteredLookup(dec, x, scale_range=(1.0, 2.0)).prepare()  # channels-last copy built
    data = pickle.dumps(lookup)
    assert len(data) < lookup.nbytes * 1.02 + 65536  # the stack, not the stack plus its copy
    pts = torch.rand(20, 2) * 30
    assert torch.equal(pickle.loads(data)(pts, 0.2, 1.3), lookup(pts, 0.2, 1.3))
    for t in (IFDTransform(dec, angle=0.5), DenoiseTransform(sigma=0.05)):
        assert torch.equal(pickle.loads(pickle.dumps(t))(x), t(x))


# ------------------------------------------------------------------------------------------------
# DataLoader workers
# ------------------------------------------------------------------------------------------------


class _Images(Dataset):
    """Images through a transform, tagged with the worker that made them."""

    def __init__(self, transform, n=6):
        self.transform, self.n = transform, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        out = self.transform(_image(C=1, H=24, W=24, seed=i))
        return out[0] if isinstance(out, tuple) else out, get_worker_info().id


class _Points(Dataset):
    """Lookups of one prefiltered image; reports where the stack and the kernels' copy live in the worker."""

    def __init__(self, lookup, n=8):
        self.lookup, self.n = lookup, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        values = self.lookup(torch.rand(16, 2, generator=g) * 20, angle=0.1 * i, scale=1.5)
        pre = self.lookup.prefiltered
        return (values, get_worker_info().id, pre.stack.data_ptr(), pre.stack.is_shared(),
                pre.channels_last_numpy().ctypes.data)


def test_image_transforms_in_two_workers_give_the_parent_results(dec, one_thread):
    for transform in (IFDTransform(dec, angle=0.3, scale=1.2), DenoiseTransform(sigma=0.05)):
        loader = DataLoader(_Images(transform), batch_size=None, num_workers=2)
        items = list(loader)
        assert {w for _, w in items} == {0, 1}  # both workers did some
        for i, (out, _) in enumerate(items):
            # a worker forked after this process started numba's OpenMP pool takes the torch path
            # (torch_ifd._backends), which agrees with the kernels to float32 rounding
            torch.testing.assert_close(out, transform(_image(C=1, H=24, W=24, seed=i)), rtol=1e-5, atol=1e-6)


def test_random_draws_differ_between_workers_and_repeat_with_the_seed(dec, one_thread):
    t = IFDTransform(dec, angle=(0.0, 3.0), return_params=True)

    class Draws(Dataset):
        def __len__(self):
            return 8

        def __getitem__(self, i):
            return t.draw()["angle"]

    def run():
        torch.manual_seed(11)
        return [float(a) for a in DataLoader(Draws(), batch_size=None, num_workers=2)]

    first = run()
    assert first == run()
    assert len(set(first)) == len(first)  # workers are seeded apart: no repeated draws


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_lookup_workers_copy_the_stack_at_most_once(dec, one_thread, context):
    x = _image()
    lookup = PrefilteredLookup(dec, x, scale_range=(1.0, 2.0)).prepare()
    parent_stack, parent_copy = lookup.prefiltered.stack.data_ptr(), lookup.prefiltered.channels_last_numpy().ctypes.data
    loader = DataLoader(_Points(lookup), batch_size=None, num_workers=2, multiprocessing_context=context)
    items = list(loader)
    assert {it[1] for it in items} == {0, 1}
    for i, (values, worker, stack_ptr, shared, copy_ptr) in enumerate(items):
        g = torch.Generator().manual_seed(i)
        expected = lookup(torch.rand(16, 2, generator=g) * 20, angle=0.1 * i, scale=1.5)
        torch.testing.assert_close(values, expected, rtol=1e-5, atol=1e-6)  # fork: maybe the torch path
    for worker in (0, 1):
        mine = [it for it in items if it[1] == worker]
        assert len({it[2] for it in mine}) == 1 and len({it[4] for it in mine}) == 1  # one stack, one copy per worker
        if context == "fork":  # inherited: the parent's memory, not copied
            assert mine[0][2] == parent_stack and mine[0][4] == parent_copy
        else:  # spawn: the stack arrives through shared memory; the copy is rebuilt once
            assert mine[0][3]
