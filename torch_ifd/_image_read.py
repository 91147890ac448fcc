"""The decoders behind :func:`torch_ifd.io.read_image_array`: Pillow (8-bit PNG, JPEG), pypng (16-bit
PNG) and tifffile (TIFF), each with its size checks before any pixel memory is allocated, its
metadata (ICC, EXIF, DPI, text) and its conversions (CMYK, palette, 1-bit, colour key), every
conversion announced by an :class:`~torch_ifd.io.ImageNotice`.
"""
from __future__ import annotations

import io as _bytes_io
import logging
import struct
import threading
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

from ._formats import (DEFAULT_MAX_PIXELS, ORIENTATION_TAG, ImageInfo, ImageReadError, PathLike, format_of,
                       notice)

__all__ = ["path_being_read", "logged_by", "read_samples"]

_READING = threading.local()


def path_being_read() -> Optional[Path]:
    """The file :func:`read_image_array` is reading on this thread (None outside a read): lets a
    warning handler name the file a decoder's own warning (Pillow's ``UserWarning``) is about."""
    return getattr(_READING, "path", None)


class _ThreadRecords(logging.Filter):
    """Holds back the records this thread logs to one logger, keeping their messages."""

    def __init__(self) -> None:
        super().__init__()
        self.thread = threading.get_ident()
        self.messages: List[str] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.thread != self.thread:
            return True
        self.messages.append(" ".join(record.getMessage().split()))
        return False


@contextmanager
def logged_by(name: str = "tifffile"):
    """Collect (and hold back) what this thread logs to logger ``name`` in the block: yields the
    list of messages. tifffile logs damaged tags without naming the file, one line each."""
    logger = logging.getLogger(name)
    records = _ThreadRecords()
    logger.addFilter(records)
    try:
        yield records.messages
    finally:
        logger.removeFilter(records)


def _decoder_notice(path: Path, messages: List[str]) -> None:
    """One notice for all the lines a decoder logged about ``path``."""
    if messages:
        unique = list(dict.fromkeys(messages))
        more = f" (and {len(unique) - 1} more)" if len(unique) > 1 else ""
        notice(path, f"the decoder reported damage it read past: {unique[0]}{more}")


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------


def _check_size(width: int, height: int, max_pixels: Optional[int]) -> None:
    if width < 1 or height < 1:
        raise ImageReadError(f"header declares an empty image ({width}x{height})")
    if max_pixels is not None and width * height > max_pixels:
        raise ImageReadError(
            f"header declares {width}x{height} = {width * height:,} pixels, over the limit of {max_pixels:,} "
            "(a forged or huge image; raise max_pixels / --max-megapixels to read it)"
        )


def _orient(arr: np.ndarray, orientation: int) -> np.ndarray:
    """Apply an EXIF orientation to an ``(H, W, C)`` array (the transform Pillow's ``exif_transpose`` does)."""
    ops = {
        1: lambda a: a,
        2: lambda a: a[:, ::-1],
        3: lambda a: a[::-1, ::-1],
        4: lambda a: a[::-1],
        5: lambda a: a.swapaxes(0, 1),
        6: lambda a: np.rot90(a, -1),
        7: lambda a: np.rot90(a, 2).swapaxes(0, 1),
        8: lambda a: np.rot90(a, 1),
    }
    return ops.get(orientation, ops[1])(arr)


_PIL_LOCK = threading.Lock()
#: the largest PNG ICC profile read (decompressed); Pillow's own limit, 1 MiB, refused the file
MAX_PNG_PROFILE_BYTES = 64 * 2**20


def _pil_open(path: Path, max_pixels: Optional[int]):
    """Open with Pillow and check the declared size; Pillow's own bomb limit is replaced by ours."""
    from PIL import Image

    from PIL import PngImagePlugin

    with _PIL_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        saved, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
        # a PNG's ICC profile (read here, before the pixels) may be as large as a TIFF's or a JPEG's
        saved_chunk = PngImagePlugin.MAX_TEXT_CHUNK
        PngImagePlugin.MAX_TEXT_CHUNK = max(saved_chunk, MAX_PNG_PROFILE_BYTES)
        try:
            im = Image.open(path)
        finally:
            Image.MAX_IMAGE_PIXELS = saved
            PngImagePlugin.MAX_TEXT_CHUNK = saved_chunk
    try:
        _check_size(im.width, im.height, max_pixels)
    except ImageReadError:
        im.close()
        raise
    frames = getattr(im, "n_frames", 1)
    if frames > 1:  # an animated PNG (APNG), a multi-picture JPEG (MPO)
        notice(path, f"{im.format} holds {frames} frames; only the first is read")
    return im


def _exif_of(im, path: Path) -> Tuple[Optional[bytes], int]:
    """The EXIF bytes (orientation reset to 1 if it is not) and the orientation found.

    A block that does not parse (garbage after ``Exif\\0\\0``, a broken TIFF header) is dropped
    with a notice, never copied to the output, where it would make the written file unreadable.
    An orientation that is not an integer in 1..8 (e.g. stored as text) is ignored and reset to 1.
    """
    from PIL import Image

    raw = im.info.get("exif")
    try:
        if raw:  # the block that would be copied must parse on its own (parsed once: one warning at most)
            exif = Image.Exif()
            exif.load(bytes(raw))
        else:  # no EXIF block yet: Pillow may read one after the pixels (an OSError there is the file's)
            exif = im.getexif()
    except (SyntaxError, ValueError, TypeError, KeyError, IndexError, struct.error) as e:
        notice(path, f"dropped an unreadable EXIF block ({type(e).__name__}: {' '.join(str(e).split()[:8])}); "
                      "the output has no EXIF")
        return None, 1
    value = exif.get(ORIENTATION_TAG, 1)
    try:
        orientation = int(value or 1)
    except (TypeError, ValueError):
        orientation = 0
    if orientation not in range(1, 9):
        notice(path, f"ignored an invalid EXIF orientation {value!r}")
        orientation = 0
    if orientation != 1:
        exif[ORIENTATION_TAG] = 1
        try:
            raw = exif.tobytes()
        except Exception as e:  # noqa: BLE001 - a tag Pillow cannot write back
            notice(path, f"dropped the EXIF block: it cannot be rewritten with orientation 1 ({type(e).__name__})")
            raw = None
    return (bytes(raw) if raw else None), max(orientation, 1)


def _text_of(im) -> Tuple[Tuple[str, str], ...]:
    return tuple((k, str(v)) for k, v in getattr(im, "text", {}).items()) if im.format == "PNG" else ()


def _dpi_of(info: dict) -> Optional[Tuple[float, float]]:
    dpi = info.get("dpi")
    return (float(dpi[0]), float(dpi[1])) if dpi else None


def _cmyk_to_rgb(im, icc: Optional[bytes], path: Path):
    """CMYK -> RGB through the file's profile when it has one (-> sRGB), else Pillow's formula."""
    if icc:
        try:
            from PIL import ImageCms

            srgb = ImageCms.createProfile("sRGB")
            src = ImageCms.ImageCmsProfile(_bytes_io.BytesIO(icc))
            rgb = ImageCms.profileToProfile(im, src, srgb, outputMode="RGB")
            notice(path, "CMYK image converted to RGB through its ICC profile; the output carries an sRGB profile")
            return rgb, ImageCms.ImageCmsProfile(srgb).tobytes()
        except Exception as e:  # a damaged or non-CMYK profile: fall back to the plain formula
            notice(path, f"CMYK colour profile unusable ({e}); using the plain conversion")
    notice(path, "CMYK image converted to RGB (plain formula, no colour profile); the output is RGB")
    return im.convert("RGB"), None


def _pil_to_array(im, path: Path, icc: Optional[bytes]):
    """Pillow image -> (H, W, C) array in a mode we write back; announces every conversion."""
    mode = im.mode
    has_key = "transparency" in im.info
    if mode == "1":
        notice(path, "1-bit image read as 8-bit gray (black 0, white 1); the output is 8-bit gray")
        im = im.convert("L")
    elif mode in ("P", "PA"):
        target = "RGBA" if (mode == "PA" or has_key) else "RGB"
        notice(path, f"palette image converted to {target}; the output is {target}")
        im = im.convert(target)
    elif mode == "CMYK":
        im, icc = _cmyk_to_rgb(im, icc, path)
    elif mode in ("L", "RGB") and has_key:
        target = "LA" if mode == "L" else "RGBA"
        notice(path, f"transparent colour key converted to an alpha channel; the output is {target}")
        im = im.convert(target)
    elif mode in ("La", "RGBa"):
        im = im.convert(mode.upper())  # premultiplied -> straight alpha
    elif mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        return np.array(im).astype(np.uint16), icc
    elif mode == "F":
        return np.array(im, dtype=np.float32), icc
    elif mode not in ("L", "LA", "RGB", "RGBA"):
        notice(path, f"{mode} image converted to RGB; the output is RGB")
        im = im.convert("RGB")
    return np.array(im), icc  # a writable copy (torch.from_numpy wants one)


def _read_pillow(path: Path, max_pixels: Optional[int], fmt: str):
    im = _pil_open(path, max_pixels)
    with im:
        if (im.format or "").lower() != fmt:
            notice(path, f"the file holds {im.format} data, not {fmt.upper()} as its extension says; read as {im.format}")
        im.load()
        icc = im.info.get("icc_profile") or None
        exif, orientation = _exif_of(im, path)
        meta = dict(mode=im.mode, dpi=_dpi_of(im.info), text=_text_of(im))
        arr, icc = _pil_to_array(im, path, icc)
    return arr, dict(meta, icc_profile=icc, exif=exif, orientation=orientation)


def _png_bit_depth(path: Path) -> int:
    with open(path, "rb") as f:
        head = f.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return 0  # not a PNG: Pillow tells what it is
    return head[24]


def _read_png16(path: Path, max_pixels: Optional[int]):
    """16-bit PNG: pixels through pypng (full depth), metadata through Pillow's header reader."""
    import png  # pypng

    im = _pil_open(path, max_pixels)  # checks the declared size before pypng allocates anything
    with im:
        icc = im.info.get("icc_profile") or None
        exif, orientation = _exif_of(im, path)
        mode, dpi = im.mode, _dpi_of(im.info)
    with open(path, "rb") as f:
        width, height, rows, info = png.Reader(file=f).asDirect()
        arr = np.vstack([np.asarray(r, dtype=np.uint16) for r in rows]).reshape(height, width, info["planes"])
    text = tuple((k, str(v)) for k, v in im.info.items() if isinstance(v, str))
    return arr, dict(mode=mode, dpi=dpi, text=text, icc_profile=icc, exif=exif, orientation=orientation)


def _tiff_dpi(page) -> Optional[Tuple[float, float]]:
    tags = page.tags
    if "XResolution" not in tags or "YResolution" not in tags:
        return None
    unit = int(tags["ResolutionUnit"].value) if "ResolutionUnit" in tags else 2
    per_inch = {2: 1.0, 3: 2.54}.get(unit)
    if per_inch is None:
        return None

    def value(tag):
        v = tags[tag].value
        return v[0] / v[1] if isinstance(v, tuple) else float(v)

    return (value("XResolution") * per_inch, value("YResolution") * per_inch)


#: decoded bytes a file may cost per pixel of ``max_pixels``: a 16-bit RGBA image, the largest 8/16-bit
#: layout, fits at the pixel limit; float TIFFs count 4 bytes a sample (float64 is converted strip by strip)
DECODED_BYTES_PER_PIXEL = 8


def _check_decoded_bytes(page, max_pixels: Optional[int]) -> None:
    """Refuse a TIFF page whose decoded samples would exceed ``max_pixels * DECODED_BYTES_PER_PIXEL``
    bytes: a pixel limit alone lets 4 float64 samples a pixel (or hundreds of extra samples) cost
    far more than an ordinary photo, from a tiny compressed file."""
    if max_pixels is None:
        return
    samples = int(page.imagewidth) * int(page.imagelength) * int(page.imagedepth) * int(page.samplesperpixel)
    itemsize = 4 if page.dtype == np.float64 else np.dtype(page.dtype).itemsize
    budget = max_pixels * DECODED_BYTES_PER_PIXEL
    if samples * itemsize > budget:
        raise ImageReadError(
            f"decoding needs {_bytes_text(samples * itemsize)} ({page.imagewidth}x{page.imagelength} pixels x "
            f"{page.samplesperpixel} samples x {itemsize} bytes), over the limit of {_bytes_text(budget)} "
            f"({DECODED_BYTES_PER_PIXEL} bytes x max_pixels; raise max_pixels / --max-megapixels to read it)")


def _bytes_text(n: int) -> str:
    return f"{n / 2**20:,.0f} MiB" if n >= 2**20 else f"{n:,} bytes"


def _tiff_as_float32(page) -> np.ndarray:
    """A float64 TIFF page as ``(H, W, S)`` float32, converted one strip or tile at a time."""
    H, W, S = int(page.imagelength), int(page.imagewidth), int(page.samplesperpixel)
    out = np.zeros((H, W, S), dtype=np.float32)
    for segment, (s, _, h, w, _), _ in page.segments():
        if segment is None:  # a missing strip reads as zeros, as tifffile's own asarray fills it
            continue
        block = segment[0]
        rows, cols = min(block.shape[0], H - h), min(block.shape[1], W - w)
        out[h:h + rows, w:w + cols, s:s + block.shape[-1]] = block[:rows, :cols]
    return out


def _read_tiff(path: Path, max_pixels: Optional[int]):
    import tifffile

    with tifffile.TiffFile(str(path)) as tif:
        page = tif.pages.first
        _check_size(int(page.imagewidth), int(page.imagelength), max_pixels)
        _check_decoded_bytes(page, max_pixels)
        if len(tif.pages) > 1:
            notice(path, f"TIFF holds {len(tif.pages)} pages; only the first is read")
        axes = page.axes
        if page.dtype == np.float64 and int(page.imagedepth) == 1:
            arr, axes = _tiff_as_float32(page), "YXS"  # strip by strip: no float64 copy of the image
        else:
            arr = page.asarray()
        photometric = int(page.photometric)
        tags = page.tags
        icc = bytes(tags["InterColorProfile"].value) if "InterColorProfile" in tags else None
        orientation = int(tags["Orientation"].value) if "Orientation" in tags else 1
        has_exif = "ExifTag" in tags
        dpi = _tiff_dpi(page)
        colormap = page.colormap
    if "S" in axes and axes.index("S") < axes.index("Y"):
        arr = np.moveaxis(arr, axes.index("S"), -1)  # planar (C, H, W) TIFF
    if arr.ndim == 2:
        arr = arr[..., None]
    mode = {0: "MINISWHITE", 1: "MINISBLACK", 2: "RGB", 3: "P", 5: "CMYK"}.get(photometric, f"photometric {photometric}")
    if arr.dtype == np.bool_:
        notice(path, "1-bit image read as 8-bit gray (black 0, white 1); the output is 8-bit gray")
        arr = arr.astype(np.uint8) * 255
        mode = "1"
    if photometric == 0:
        notice(path, "min-is-white TIFF inverted to ordinary gray; the output is min-is-black")
        top = np.iinfo(arr.dtype).max if arr.dtype.kind == "u" else 1.0
        arr = top - arr
    elif photometric == 3 and colormap is not None:
        notice(path, "palette TIFF converted to 16-bit RGB; the output is RGB")
        arr = np.moveaxis(colormap[:, arr[..., 0]], 0, -1).astype(np.uint16)
    elif photometric == 5:
        notice(path, "CMYK TIFF converted to RGB (plain formula, profile dropped); the output is RGB")
        top = float(np.iinfo(arr.dtype).max) if arr.dtype.kind == "u" else 1.0
        cmyk = arr[..., :4].astype(np.float64) / top
        rgb = (1 - cmyk[..., :3]) * (1 - cmyk[..., 3:4])
        arr = np.round(rgb * top).astype(arr.dtype) if arr.dtype.kind == "u" else rgb.astype(np.float32)
        icc = None
    elif photometric not in (1, 2):
        raise ImageReadError(f"unsupported TIFF colour space ({mode})")
    if has_exif:
        notice(path, "TIFF EXIF block is not carried to the output")
    return arr, dict(mode=mode, dpi=dpi, text=(), icc_profile=icc, exif=None, orientation=orientation)



def read_samples(path: PathLike, max_pixels: Optional[int] = DEFAULT_MAX_PIXELS) -> Tuple[np.ndarray, ImageInfo]:
    """:func:`torch_ifd.io.read_image_array` (documented there): the decoders, the checks, the orientation."""
    path = Path(path)
    fmt = format_of(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such image file: '{path}'")
    _READING.path = path
    try:
        with logged_by("tifffile") as logged:
            if fmt == "tiff":
                arr, meta = _read_tiff(path, max_pixels)
            elif fmt == "png" and _png_bit_depth(path) == 16:
                arr, meta = _read_png16(path, max_pixels)
            else:
                arr, meta = _read_pillow(path, max_pixels, fmt)
        _decoder_notice(path, logged)
    except ImageReadError as e:
        raise ImageReadError(f"cannot read image '{path}': {e}") from None
    except (MemoryError, Exception) as e:  # noqa: B014 - decoders raise many types (OSError, png.Error, ...)
        # one message for every decoder failure, naming the file, so a batch can go on with the next
        raise ImageReadError(f"cannot read image '{path}': {type(e).__name__}: {e}") from None
    finally:
        _READING.path = None
    arr = np.asarray(arr)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[-1] not in (1, 2, 3, 4):
        raise ImageReadError(f"cannot read image '{path}': unsupported array layout of shape {arr.shape}")
    arr = _orient(arr, meta["orientation"])
    if arr.dtype == np.uint8:
        bits = 8
    elif arr.dtype == np.uint16:
        bits = 16
    elif arr.dtype.kind == "f":
        bits, arr = 32, arr.astype(np.float32, copy=False)
    else:
        raise ImageReadError(f"cannot read image '{path}': unsupported sample type {arr.dtype}")
    return np.ascontiguousarray(arr), ImageInfo(bit_depth=bits, channels=arr.shape[-1], format=fmt, **meta)

