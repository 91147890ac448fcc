"""Tests for torch_ifd._checks messages: a wrong object is described by type and shape, never dumped."""
import numpy as np
import pytest
import torch

import torch_ifd as ifd
from torch_ifd._checks import check_image, check_int, shares_memory


def test_numpy_array_is_described_not_dumped():
    arr = np.zeros((1, 3, 64, 64))
    with pytest.raises(TypeError) as err:
        check_image(arr, "image")
    message = str(err.value)
    assert message == "image must be a torch.Tensor, got numpy.ndarray of shape (1, 3, 64, 64), dtype float64"
    layer = ifd.IFDFilter2d(ifd.decompose2d(ifd.anisotropic_gaussian(4.0, 2.0), terms=8))
    with pytest.raises(TypeError, match=r"numpy.ndarray of shape \(1, 3, 64, 64\)") as err:
        layer(arr)
    assert len(str(err.value).splitlines()) == 1 and len(str(err.value)) < 200


def test_long_reprs_are_cut():
    with pytest.raises(TypeError) as err:
        check_int("x" * 500, "n")
    assert len(str(err.value)) < 150 and str(err.value).endswith("...")


def test_shares_memory():
    a = torch.zeros(4, 6)
    assert shares_memory(a, a) and shares_memory(a[1:3], a[2:]) and shares_memory(a.t(), a[3, 5:])
    assert not shares_memory(a[:2], a[2:]) and not shares_memory(a, a.clone())
    assert not shares_memory(a[:0], a) and not shares_memory(a, 1.0)
    buf = np.zeros((3, 3), dtype=np.float32)  # two tensors over one numpy buffer: different storages
    assert shares_memory(torch.from_numpy(buf), torch.from_numpy(buf[2:]))
    assert shares_memory(a.expand(2, 4, 6)[1], a[0, :1])  # stride-0 views
