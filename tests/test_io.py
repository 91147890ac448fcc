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
    assert (info.bit_depth, info.channels, info.format) == (bits, C, "png" if ext == ".png" else "tiff")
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
    import torch_ifd._image_write as image_write

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(image_write, "_write_array", boom)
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


# ------------------------------------------------------------------------------------------------
# the odd-photo corpus (tests/photo_corpus.py): conversions, orientation, metadata, broken files
# ------------------------------------------------------------------------------------------------
import warnings  # noqa: E402

from PIL import Image  # noqa: E402

from photo_corpus import make_corpus  # noqa: E402
from torch_ifd.io import DEFAULT_MAX_PIXELS, ImageNotice, ImageReadError  # noqa: E402


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("corpus")
    return folder, make_corpus(folder)


def _read_with_notices(path, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        image, info = read_image(path, **kw)
    return image, info, [str(w.message) for w in caught if issubclass(w.category, ImageNotice)]


def _exif_make(info):
    if not info.exif:
        return None
    exif = Image.Exif()
    exif.load(info.exif)
    return exif.get(0x010F), exif.get(0x0112, 1)


def test_corpus_has_enough_odd_files(corpus):
    _, expect = corpus
    assert len([e for e in expect.values() if e.error is None]) >= 12


def test_corpus_read_upright_converted_with_metadata(corpus):
    folder, expect = corpus
    for name, e in expect.items():
        if e.error:
            continue
        image, info, notes = _read_with_notices(folder / name)
        assert (info.channels, info.bit_depth) == (e.channels, e.bit_depth), name
        assert image.shape == (1, e.channels, *e.upright.shape[:2]), name
        got = image[0].double().permute(1, 2, 0).numpy()
        assert np.abs(got - e.upright).max() <= e.tolerance + 1e-6, name
        if e.notice:
            assert len(notes) == 1 and e.notice in notes[0] and name in notes[0], (name, notes)
        else:
            assert notes == [], (name, notes)
        assert info.icc_profile == e.icc, name
        assert info.dpi == (pytest.approx(e.dpi, abs=0.03) if e.dpi else None), name  # PNG stores whole pixels per metre
        assert info.text == e.text, name
        if e.exif_make:
            assert _exif_make(info) == (e.exif_make, 1), name  # orientation applied -> reset to 1


def test_corpus_round_trip_keeps_pixels_depth_and_metadata(corpus, tmp_path):
    folder, expect = corpus
    for name, e in expect.items():
        if e.error:
            continue
        image, info, _ = _read_with_notices(folder / name)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            dst = write_image(tmp_path / name, image, bit_depth=info.bit_depth, info=info)
        assert not [w for w in caught if issubclass(w.category, ImageNotice)], name
        back, info2, notes = _read_with_notices(dst)
        assert notes == [], (name, notes)  # written in the converted mode: nothing to convert again
        assert (info2.channels, info2.bit_depth, info2.orientation) == (info.channels, info.bit_depth, 1), name
        tol = 0.03 if info.format == "jpeg" else 1e-6  # JPEG re-encodes
        assert float((back - image).abs().mean()) <= tol, name
        assert (info2.icc_profile, info2.text) == (info.icc_profile, info.text), name
        assert info2.dpi == (pytest.approx(info.dpi, abs=0.03) if info.dpi else None), name
        assert _exif_make(info2) == _exif_make(info), name
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temp files


def test_corpus_broken_files_are_errors_naming_the_file(corpus):
    folder, expect = corpus
    import tracemalloc

    for name, e in expect.items():
        if not e.error:
            continue
        tracemalloc.start()
        with pytest.raises(ImageReadError) as err:
            read_image(folder / name)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        message = str(err.value)
        assert name in message and e.error in message and "\n" not in message, (name, message)
        assert peak < 50e6, (name, peak)  # forged headers are refused before any pixel buffer is allocated


def test_max_pixels_limit_is_documented_and_adjustable(corpus):
    folder, _ = corpus
    assert DEFAULT_MAX_PIXELS == 2**28
    with pytest.raises(ImageReadError, match=r"28x20 = 560 pixels, over the limit of 559"):
        read_image(folder / "icc_text.png", max_pixels=559)
    with pytest.raises(ImageReadError, match="over the limit of 100"):
        read_image(folder / "rgb16_icc.png", max_pixels=100)
    with pytest.raises(ImageReadError, match="over the limit of 100"):
        read_image(folder / "float32.tif", max_pixels=100)
    assert read_image(folder / "icc_text.png", max_pixels=560)[0].shape == (1, 3, 20, 28)


def test_orientation_matches_pillow_exif_transpose_for_all_eight(tmp_path):
    from PIL import ImageOps

    arr = (np.arange(5 * 7 * 3) % 251).astype(np.uint8).reshape(5, 7, 3)
    for o in range(1, 9):
        exif = Image.Exif()
        exif[0x0112] = o
        path = tmp_path / f"o{o}.png"
        Image.fromarray(arr).save(path, exif=exif)
        ref = np.asarray(ImageOps.exif_transpose(Image.open(path)))
        image, info = read_image(path)
        assert info.orientation == o
        assert np.array_equal(np.round(image[0].numpy().transpose(1, 2, 0) * 255).astype(np.uint8), ref), o


def test_metadata_a_format_cannot_store_is_announced(corpus, tmp_path):
    folder, _ = corpus
    image, info, _ = _read_with_notices(folder / "icc_text.png")
    with pytest.warns(ImageNotice, match="PNG text chunks cannot be stored in JPEG"):
        write_image(tmp_path / "t.jpg", image, info=info)
    back, info2 = read_image(tmp_path / "t.jpg")
    assert info2.icc_profile == info.icc_profile and info2.text == ()
    image, info, _ = _read_with_notices(folder / "phone_rotated.jpg")
    with pytest.warns(ImageNotice, match="EXIF cannot be stored in TIFF"):
        write_image(tmp_path / "p.tif", image, info=info)


def test_content_that_does_not_match_the_extension_is_announced(tmp_path):
    arr = (np.arange(6 * 8 * 3) % 255).astype(np.uint8).reshape(6, 8, 3)
    Image.fromarray(arr).save(tmp_path / "really_png.jpg", format="PNG")
    image, info, notes = _read_with_notices(tmp_path / "really_png.jpg")
    assert len(notes) == 1 and "holds PNG data, not JPEG" in notes[0]
    assert np.array_equal(np.round(image[0].numpy().transpose(1, 2, 0) * 255).astype(np.uint8), arr)  # read losslessly


@pytest.mark.parametrize("ext", [".png", ".tif", ".jpg"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_sample_arrays_round_trip_and_match_independent_readers(tmp_path, ext, dtype):
    from torch_ifd.io import read_image_array, write_image_array

    if ext == ".jpg" and dtype == np.uint16:
        with pytest.raises(ValueError, match="JPEG stores 8-bit"):
            write_image_array(tmp_path / "a.jpg", np.zeros((4, 5, 3), dtype))
        return
    top = np.iinfo(dtype).max
    arr = np.random.default_rng(1).integers(0, top + 1, (13, 17, 3), dtype=dtype)
    p = write_image_array(tmp_path / f"a{ext}", arr)
    ref = tifffile.imread(p) if ext == ".tif" else (iio.imread(p) if dtype == np.uint8 else None)
    back, info = read_image_array(p)
    assert back.dtype == dtype and back.shape == arr.shape and back.flags.c_contiguous
    assert info.bit_depth == (8 if dtype == np.uint8 else 16) and info.channels == 3
    if ext != ".jpg":
        assert np.array_equal(back, arr)
    if ref is not None:
        assert np.array_equal(back, ref)
    # read_image is the same samples over 2**bits - 1
    image, _ = read_image(p, dtype=torch.float64)
    assert torch.equal(image[0].permute(1, 2, 0), torch.from_numpy(back.astype(np.float64) / top))


def test_sample_array_write_errors(tmp_path):
    from torch_ifd.io import write_image_array

    with pytest.raises(TypeError, match="uint8, uint16 or float32"):
        write_image_array(tmp_path / "a.png", np.zeros((4, 5, 3), np.int32))
    with pytest.raises(TypeError, match="numpy array"):
        write_image_array(tmp_path / "a.png", torch.zeros(4, 5, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\(H, W, C\)"):
        write_image_array(tmp_path / "a.png", np.zeros((4, 5, 6), np.uint8))
    with pytest.raises(ValueError, match="TIFF only"):
        write_image_array(tmp_path / "a.png", np.zeros((4, 5), np.float32))
    with pytest.raises(ValueError, match="finite"):
        write_image_array(tmp_path / "a.tif", np.full((4, 5), np.nan, np.float32))
    assert not list(tmp_path.iterdir())  # nothing written
    gray = write_image_array(tmp_path / "g.png", np.arange(20, dtype=np.uint8).reshape(4, 5))
    assert np.array_equal(iio.imread(gray), np.arange(20, dtype=np.uint8).reshape(4, 5))
