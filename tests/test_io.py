"""Tests for torch_ifd.io: round trips per format/depth/channels, independent readers, atomicity, errors."""
import os

import imageio.v3 as iio
import numpy as np
import pytest
import tifffile
import torch

from torch_ifd.io import ImageInfo, is_image_path, read_image, write_image


def _rand(C, H=13, W=17, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).random((1, C, H, W))).float()


@pytest.mark.parametrize("ext", [".png", ".tif"])
@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("C", [1, 2, 3, 4])
def test_lossless_round_trip(tmp_path, ext, bits, C):
    img = _rand(C, seed=C + bits)
    p = write_image(tmp_path / f"a{ext}", img, bit_depth=bits)
    back, info = read_image(p)
    assert info == ImageInfo(bit_depth=bits, channels=C, format="png" if ext == ".png" else "tiff")
    assert back.shape == img.shape and back.dtype == torch.float32
    top = 2**bits - 1
    assert torch.equal(torch.round(back.double() * top), torch.round(img.double().clamp(0, 1) * top))


def test_float_tiff_round_trip(tmp_path):
    img = _rand(3) * 3 - 1  # HDR-ish values survive a float TIFF unclipped
    back, info = read_image(write_image(tmp_path / "f.tiff", img, bit_depth=32))
    assert info.bit_depth == 32 and torch.equal(back, img)


def test_independent_readers_agree(tmp_path):
    img = _rand(3, seed=5)
    write_image(tmp_path / "a.png", img, bit_depth=8)
    ref = iio.imread(tmp_path / "a.png")
    assert ref.dtype == np.uint8 and ref.shape == (13, 17, 3)
    assert np.array_equal(ref, np.round(img[0].numpy().transpose(1, 2, 0) * 255).astype(np.uint8))
    write_image(tmp_path / "b.tif", img, bit_depth=16)
    ref16 = tifffile.imread(tmp_path / "b.tif")
    assert ref16.dtype == np.uint16 and np.array_equal(ref16, np.round(img[0].double().numpy().transpose(1, 2, 0) * 65535))
    # a 16-bit gray PNG written by another tool is read at full depth
    g = (np.arange(13 * 17, dtype=np.uint16).reshape(13, 17) * 300)
    iio.imwrite(tmp_path / "g16.png", g)
    back, info = read_image(tmp_path / "g16.png")
    assert info.bit_depth == 16 and info.channels == 1
    assert np.array_equal(np.round(back[0, 0].numpy() * 65535).astype(np.uint16), g)


def test_jpeg_lossy_but_close(tmp_path):
    y, x = np.mgrid[0:32, 0:40] / 40.0
    img = torch.from_numpy(np.stack([x, y, 0.5 * (x + y)])[None]).float()
    back, info = read_image(write_image(tmp_path / "a.jpg", img))
    assert info.format == "jpeg" and info.bit_depth == 8 and back.shape == img.shape
    assert float((back - img).abs().mean()) < 0.02


def test_values_clipped_and_formats(tmp_path):
    img = torch.tensor([[[[-0.5, 0.25, 1.5]]]])
    back, _ = read_image(write_image(tmp_path / "c.png", img))
    assert torch.allclose(back, torch.tensor([[[[0.0, 64 / 255, 1.0]]]]))
    # (C, H, W) input is accepted too
    back, _ = read_image(write_image(tmp_path / "d.png", img[0]))
    assert back.shape == (1, 1, 1, 3)


def test_atomic_write_leaves_no_temp_and_keeps_old_file_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "out.png"
    write_image(target, _rand(3))
    before = target.read_bytes()
    import torch_ifd.io as tio

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(tio, "_write_array", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_image(target, _rand(3, seed=9))
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]  # no temp file left
    mask = os.umask(0)
    os.umask(mask)  # restore: only read the umask
    assert os.stat(target).st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's private 0600


def test_overwrite_flag(tmp_path):
    p = write_image(tmp_path / "x.png", _rand(1))
    with pytest.raises(FileExistsError, match="exists"):
        write_image(p, _rand(1), overwrite=False)


def test_is_image_path():
    assert is_image_path("a/b.PNG") and is_image_path("x.tiff") and not is_image_path("x.exr")


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such image"):
        read_image(tmp_path / "missing.png")
    with pytest.raises(ValueError, match="unsupported image extension"):
        read_image(tmp_path / "a.gif")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"this is not a png")
    with pytest.raises(ValueError, match="cannot read image"):
        read_image(bad)
    trunc = tmp_path / "trunc.jpg"
    write_image(trunc, _rand(3, 32, 32))
    trunc.write_bytes(trunc.read_bytes()[:40])
    with pytest.raises(ValueError, match="cannot read image"):
        read_image(trunc)
    with pytest.raises(ValueError, match="JPEG stores 8-bit"):
        write_image(tmp_path / "a.jpg", _rand(3), bit_depth=16)
    with pytest.raises(ValueError, match="alpha"):
        write_image(tmp_path / "a.jpg", _rand(4))
    with pytest.raises(ValueError, match="TIFF only"):
        write_image(tmp_path / "a.png", _rand(3), bit_depth=32)
    with pytest.raises(ValueError, match="bit_depth"):
        write_image(tmp_path / "a.png", _rand(3), bit_depth=12)
    with pytest.raises(ValueError, match="batch size 1"):
        write_image(tmp_path / "a.png", torch.rand(2, 3, 4, 4))
    with pytest.raises(ValueError, match="C in 1..4"):
        write_image(tmp_path / "a.png", torch.rand(1, 5, 4, 4))
    with pytest.raises(ValueError, match="finite"):
        write_image(tmp_path / "a.png", torch.full((1, 1, 2, 2), float("nan")))
    with pytest.raises(TypeError, match="floating"):
        write_image(tmp_path / "a.png", torch.zeros(1, 1, 2, 2, dtype=torch.uint8))
    with pytest.raises(FileNotFoundError, match="output folder"):
        write_image(tmp_path / "nope" / "a.png", _rand(1))
