"""Reading and writing photos (PNG, JPEG, TIFF) as ``(1, C, H, W)`` tensors, metadata kept.

Images are returned as floating tensors in ``[0, 1]`` with ``C`` = 1 (gray), 2 (gray + alpha),
3 (RGB) or 4 (RGBA), together with an :class:`ImageInfo` that remembers the file's bit depth and
its metadata, so that a filtered image can be written back alike with
``write_image(path, image, info.bit_depth, info=info)``. :func:`read_image_array` and
:func:`write_image_array` do the same with the samples as the file stores them (``(H, W, C)``
numpy ``uint8``/``uint16``/``float32``): a quarter or half of the floating tensor's memory, for
huge images (:func:`torch_ifd.denoise` takes integer tensors).

What happens to each kind of file
---------------------------------
* **Orientation** (EXIF/TIFF tag 274) is *applied on read*: the tensor is upright as a viewer
  shows it, and the EXIF copied to the output says "orientation 1" so that it is not rotated twice.
* **ICC profile, EXIF, DPI and PNG text chunks** are kept in :class:`ImageInfo` and written to the
  output when its format can store them; what it cannot store is named in an
  :class:`ImageNotice` warning (e.g. EXIF into TIFF, text into JPEG).
* **CMYK** is converted to RGB (through its ICC profile to sRGB when it has one, else the plain
  formula), **palette** images to RGB or RGBA, **1-bit** images to 8-bit gray, a transparent
  colour key to an alpha channel; each conversion emits one :class:`ImageNotice`. The output is
  written in the converted mode.
* **16-bit** PNG/TIFF and **float** TIFF are read at full depth (16-bit PNG through ``pypng``:
  Pillow reads 16-bit colour PNG as 8-bit), everything else through Pillow.
* **Corrupt or truncated** files raise :class:`ImageReadError` (a ``ValueError``) naming the file.
  PNG and TIFF damage is caught by the decoders (PNG has checksums). JPEG has no checksum: a
  truncated file or broken markers are errors, but flipped bytes inside the compressed data decode
  to wrong pixels that no reader can tell from right ones.
* **Size limit.** A header that declares more than ``max_pixels`` pixels (default
  :data:`DEFAULT_MAX_PIXELS` = 2**28, e.g. 16384 x 16384) is rejected *before* any pixel memory is
  allocated, so a forged 100 000 x 100 000 header costs nothing; raise ``max_pixels`` for bigger
  images.

Writes are atomic: the data go to a temporary file in the destination folder which is then renamed
over the target with :func:`os.replace`, so a crash never leaves a half-written image behind.
"""
from __future__ import annotations

import io as _bytes_io
import logging
import os
import struct
import tempfile
import threading
import warnings
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
import torch

from ._checks import check_image, check_tensor

__all__ = [
    "ImageInfo",
    "ImageNotice",
    "ImageReadError",
    "read_image",
    "read_image_array",
    "write_image",
    "write_image_array",
    "SUPPORTED_EXTENSIONS",
    "DEFAULT_MAX_PIXELS",
    "is_image_path",
    "labelled_row",
]

PathLike = Union[str, os.PathLike]

#: file extensions (lower case) understood by :func:`read_image` and :func:`write_image`
SUPPORTED_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
#: largest image (width x height) that :func:`read_image` decodes unless told otherwise
DEFAULT_MAX_PIXELS = 2**28
#: the numpy sample type of each bit depth a file may hold
SAMPLE_TYPES = {8: np.uint8, 16: np.uint16, 32: np.float32}
_EXT_FORMAT = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".tif": "tiff", ".tiff": "tiff"}
_ORIENTATION_TAG = 0x0112


class ImageNotice(UserWarning):
    """A conversion or a piece of metadata that could not be kept, announced as a warning."""


class ImageReadError(ValueError):
    """An image file that cannot be read (corrupt, truncated, too large, unsupported layout)."""


@dataclass(frozen=True)
class ImageInfo:
    """What :func:`read_image` learnt about a file.

    Attributes
    ----------
    bit_depth : int
        8, 16, or 32 (float TIFF).
    channels : int
        1 gray, 2 gray + alpha, 3 RGB, 4 RGBA (after the conversions listed in :mod:`torch_ifd.io`).
    format : str
        ``'png'``, ``'jpeg'`` or ``'tiff'``.
    mode : str
        How the file stored its pixels (Pillow mode names: ``'RGB'``, ``'CMYK'``, ``'P'``,
        ``'1'``, ``'I;16'`` ...); empty when unknown.
    orientation : int
        The EXIF orientation found in the file (1..8); it has been applied to the pixels.
    icc_profile : bytes or None
        The embedded colour profile, copied to the output.
    exif : bytes or None
        The EXIF block, with orientation reset to 1 when it was applied.
    dpi : tuple of float or None
        Horizontal and vertical resolution in dots per inch.
    text : tuple of (str, str)
        PNG text chunks (``tEXt``/``zTXt``/``iTXt``) in file order.
    """

    bit_depth: int
    channels: int
    format: str
    mode: str = ""
    orientation: int = 1
    icc_profile: Optional[bytes] = field(default=None, repr=False)
    exif: Optional[bytes] = field(default=None, repr=False)
    dpi: Optional[Tuple[float, float]] = None
    text: Tuple[Tuple[str, str], ...] = ()

    @property
    def has_alpha(self) -> bool:
        return self.channels in (2, 4)


def _format_of(path: Path) -> str:
    fmt = _EXT_FORMAT.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(
            f"unsupported image extension {path.suffix!r} for '{path}'; expected one of {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    return fmt


def is_image_path(path: PathLike) -> bool:
    """True when ``path`` has one of :data:`SUPPORTED_EXTENSIONS`."""
    return Path(path).suffix.lower() in SUPPORTED_EXTENSIONS


def _notice(path: Path, message: str) -> None:
    warnings.warn(f"{path.name}: {message}", ImageNotice, stacklevel=3)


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
        _notice(path, f"the decoder reported damage it read past: {unique[0]}{more}")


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
        _notice(path, f"{im.format} holds {frames} frames; only the first is read")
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
        _notice(path, f"dropped an unreadable EXIF block ({type(e).__name__}: {' '.join(str(e).split()[:8])}); "
                      "the output has no EXIF")
        return None, 1
    value = exif.get(_ORIENTATION_TAG, 1)
    try:
        orientation = int(value or 1)
    except (TypeError, ValueError):
        orientation = 0
    if orientation not in range(1, 9):
        _notice(path, f"ignored an invalid EXIF orientation {value!r}")
        orientation = 0
    if orientation != 1:
        exif[_ORIENTATION_TAG] = 1
        try:
            raw = exif.tobytes()
        except Exception as e:  # noqa: BLE001 - a tag Pillow cannot write back
            _notice(path, f"dropped the EXIF block: it cannot be rewritten with orientation 1 ({type(e).__name__})")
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
            _notice(path, "CMYK image converted to RGB through its ICC profile; the output carries an sRGB profile")
            return rgb, ImageCms.ImageCmsProfile(srgb).tobytes()
        except Exception as e:  # a damaged or non-CMYK profile: fall back to the plain formula
            _notice(path, f"CMYK colour profile unusable ({e}); using the plain conversion")
    _notice(path, "CMYK image converted to RGB (plain formula, no colour profile); the output is RGB")
    return im.convert("RGB"), None


def _pil_to_array(im, path: Path, icc: Optional[bytes]):
    """Pillow image -> (H, W, C) array in a mode we write back; announces every conversion."""
    mode = im.mode
    has_key = "transparency" in im.info
    if mode == "1":
        _notice(path, "1-bit image read as 8-bit gray (black 0, white 1); the output is 8-bit gray")
        im = im.convert("L")
    elif mode in ("P", "PA"):
        target = "RGBA" if (mode == "PA" or has_key) else "RGB"
        _notice(path, f"palette image converted to {target}; the output is {target}")
        im = im.convert(target)
    elif mode == "CMYK":
        im, icc = _cmyk_to_rgb(im, icc, path)
    elif mode in ("L", "RGB") and has_key:
        target = "LA" if mode == "L" else "RGBA"
        _notice(path, f"transparent colour key converted to an alpha channel; the output is {target}")
        im = im.convert(target)
    elif mode in ("La", "RGBa"):
        im = im.convert(mode.upper())  # premultiplied -> straight alpha
    elif mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        return np.array(im).astype(np.uint16), icc
    elif mode == "F":
        return np.array(im, dtype=np.float32), icc
    elif mode not in ("L", "LA", "RGB", "RGBA"):
        _notice(path, f"{mode} image converted to RGB; the output is RGB")
        im = im.convert("RGB")
    return np.array(im), icc  # a writable copy (torch.from_numpy wants one)


def _read_pillow(path: Path, max_pixels: Optional[int], fmt: str):
    im = _pil_open(path, max_pixels)
    with im:
        if (im.format or "").lower() != fmt:
            _notice(path, f"the file holds {im.format} data, not {fmt.upper()} as its extension says; read as {im.format}")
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
            _notice(path, f"TIFF holds {len(tif.pages)} pages; only the first is read")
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
        _notice(path, "1-bit image read as 8-bit gray (black 0, white 1); the output is 8-bit gray")
        arr = arr.astype(np.uint8) * 255
        mode = "1"
    if photometric == 0:
        _notice(path, "min-is-white TIFF inverted to ordinary gray; the output is min-is-black")
        top = np.iinfo(arr.dtype).max if arr.dtype.kind == "u" else 1.0
        arr = top - arr
    elif photometric == 3 and colormap is not None:
        _notice(path, "palette TIFF converted to 16-bit RGB; the output is RGB")
        arr = np.moveaxis(colormap[:, arr[..., 0]], 0, -1).astype(np.uint16)
    elif photometric == 5:
        _notice(path, "CMYK TIFF converted to RGB (plain formula, profile dropped); the output is RGB")
        top = float(np.iinfo(arr.dtype).max) if arr.dtype.kind == "u" else 1.0
        cmyk = arr[..., :4].astype(np.float64) / top
        rgb = (1 - cmyk[..., :3]) * (1 - cmyk[..., 3:4])
        arr = np.round(rgb * top).astype(arr.dtype) if arr.dtype.kind == "u" else rgb.astype(np.float32)
        icc = None
    elif photometric not in (1, 2):
        raise ImageReadError(f"unsupported TIFF colour space ({mode})")
    if has_exif:
        _notice(path, "TIFF EXIF block is not carried to the output")
    return arr, dict(mode=mode, dpi=dpi, text=(), icc_profile=icc, exif=None, orientation=orientation)


def read_image_array(path: PathLike, max_pixels: Optional[int] = DEFAULT_MAX_PIXELS) -> Tuple[np.ndarray, ImageInfo]:
    """Read an image file's samples as stored, upright, with its metadata: ``(H, W, C)`` numpy.

    What :func:`read_image` reads, before the conversion to a floating tensor: ``uint8`` (8-bit),
    ``uint16`` (16-bit) or ``float32`` (float TIFF) samples, one byte or two per sample instead of
    four, which is what a huge image should be held in (:func:`torch_ifd.denoise` reads integer
    tensors tile by tile).

    Parameters
    ----------
    path : str or os.PathLike
        A ``.png``, ``.jpg``/``.jpeg`` or ``.tif``/``.tiff`` file.
    max_pixels : int or None
        Refuse files whose header declares more than this many pixels (width x height), before
        decoding; ``None`` removes the limit.

    Returns
    -------
    array : numpy.ndarray
        ``(H, W, C)``, ``C`` in {1, 2, 3, 4}, C-contiguous. EXIF orientation is applied.
    info : ImageInfo
        As for :func:`read_image`.

    Raises
    ------
    As :func:`read_image`.
    """
    path = Path(path)
    fmt = _format_of(path)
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


def read_image(
    path: PathLike, dtype: torch.dtype = torch.float32, max_pixels: Optional[int] = DEFAULT_MAX_PIXELS
) -> Tuple[torch.Tensor, ImageInfo]:
    """Read an image file into a ``(1, C, H, W)`` tensor in ``[0, 1]``, upright, with its metadata.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.png``, ``.jpg``/``.jpeg`` or ``.tif``/``.tiff`` file.
    dtype : torch.dtype
        Floating dtype of the result.
    max_pixels : int or None
        Refuse files whose header declares more than this many pixels (width x height), before
        decoding; ``None`` removes the limit.

    Returns
    -------
    image : Tensor
        ``(1, C, H, W)``, ``C`` in {1, 2, 3, 4}; integer images are divided by ``2**bits - 1``,
        float TIFFs are returned as stored. EXIF orientation is applied.
    info : ImageInfo
        Bit depth, channels, format and metadata (ICC, EXIF, DPI, text), for writing back alike.

    Warns
    -----
    ImageNotice
        One line for each conversion (CMYK, palette, 1-bit, colour key) or dropped metadata.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    ImageReadError
        (a ``ValueError``) Corrupt, truncated or over-large file, or an unsupported layout; the
        message names the file.
    ValueError
        Unsupported extension.

    See Also
    --------
    read_image_array : the stored samples, without the floating copy.
    """
    arr, info = read_image_array(path, max_pixels)
    scale = {8: 255.0, 16: 65535.0, 32: 1.0}[info.bit_depth]
    if info.bit_depth == 16:
        arr = arr.astype(np.int32)  # torch has few uint16 kernels
    # one floating copy, already in (C, H, W) order
    image = torch.from_numpy(arr).permute(2, 0, 1).to(dtype, memory_format=torch.contiguous_format)
    if scale != 1.0:
        image.div_(scale)
    return image[None], info


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------


def _to_array(image: torch.Tensor, bit_depth: int) -> np.ndarray:
    check_tensor(image, "image")
    if image.dim() == 4:
        if image.shape[0] != 1:
            raise ValueError(f"image must hold one image (batch size 1), got shape {tuple(image.shape)}")
        image = image[0]
    if image.dim() == 2:
        image = image[None]
    if image.dim() != 3 or image.shape[0] not in (1, 2, 3, 4):
        raise ValueError(f"image must have shape (C, H, W) or (1, C, H, W) with C in 1..4, got {tuple(image.shape)}")
    check_image(image[None], "image", finite=True)
    src = image.detach().to("cpu")
    C, H, W = src.shape
    if bit_depth == 32:
        return src.to(torch.float32).permute(1, 2, 0).contiguous().numpy()
    top = 2**bit_depth - 1
    out = np.empty((H, W, C), dtype=SAMPLE_TYPES[bit_depth])
    rows = max(1, 2**22 // max(1, W * C))  # quantise in blocks of rows: bounded float64 temporaries
    for r in range(0, H, rows):
        block = src[:, r : r + rows].to(torch.float64).permute(1, 2, 0).numpy()
        out[r : r + rows] = np.round(np.clip(block, 0.0, 1.0) * top)
    return out


def _metadata_for(fmt: str, bit_depth: int, info: Optional[ImageInfo], path: Path) -> Dict[str, object]:
    """The metadata of ``info`` that ``fmt`` can store; a notice names what it cannot."""
    if info is None:
        return {}
    meta: Dict[str, object] = {"icc_profile": info.icc_profile, "exif": info.exif, "dpi": info.dpi, "text": info.text}
    dropped: List[str] = []
    if fmt == "jpeg" and info.text:
        dropped.append("PNG text chunks")
        meta["text"] = ()
    if fmt == "tiff" and info.exif:
        dropped.append("EXIF")
        meta["exif"] = None
    if meta["exif"] and not _exif_parses(meta["exif"]):
        _notice(path, "the EXIF block of info does not parse and was not written (it would make the file unreadable)")
        meta["exif"] = None
    if dropped:
        _notice(path, f"{' and '.join(dropped)} cannot be stored in {fmt.upper()} and were not written")
    return {k: v for k, v in meta.items() if v}


def _exif_parses(raw: bytes) -> bool:
    """Whether an EXIF block starts as one must (a TIFF header after the optional ``Exif\\0\\0``):
    readers refuse a file whose block does not. A header check, silent and thread-safe, where a
    full parse would warn about each damaged tag again."""
    head = bytes(raw[6:14]) if bytes(raw[:6]) == b"Exif\x00\x00" else bytes(raw[:8])
    return len(head) == 8 and head[:4] in (b"II*\x00", b"MM\x00*")


def _png_chunks(meta: Dict[str, object]) -> List[Tuple[bytes, bytes]]:
    """Metadata chunks for a PNG written by pypng (which writes none of these itself)."""
    chunks = []
    if "icc_profile" in meta:
        chunks.append((b"iCCP", b"ICC Profile\x00\x00" + zlib.compress(meta["icc_profile"])))
    if "dpi" in meta:
        x, y = (int(round(d / 0.0254)) for d in meta["dpi"])
        chunks.append((b"pHYs", struct.pack(">IIB", x, y, 1)))
    if "exif" in meta:
        exif = meta["exif"]
        chunks.append((b"eXIf", exif[6:] if exif.startswith(b"Exif\x00\x00") else exif))
    for key, value in meta.get("text", ()):
        chunks.append((b"iTXt", key.encode("latin-1", "replace")[:79] + b"\x00\x00\x00\x00\x00" + value.encode("utf-8")))
    return chunks


def _write_array(tmp: Path, arr: np.ndarray, fmt: str, bit_depth: int, quality: int, meta: Dict[str, object]) -> None:
    if fmt == "tiff":
        import tifffile

        photometric = "minisblack" if arr.shape[-1] in (1, 2) else "rgb"
        extra = ("unassalpha",) if arr.shape[-1] in (2, 4) else None
        kwargs: Dict[str, object] = {}
        if "icc_profile" in meta:
            kwargs["iccprofile"] = meta["icc_profile"]
        if "dpi" in meta:
            kwargs.update(resolution=tuple(meta["dpi"]), resolutionunit="INCH")
        tifffile.imwrite(str(tmp), arr if arr.shape[-1] != 1 else arr[..., 0], photometric=photometric,
                         extrasamples=extra, metadata=None, **kwargs)
    elif fmt == "png" and bit_depth == 16:
        import png  # pypng: Pillow cannot write 16-bit colour PNG

        H, W, C = arr.shape
        buffer = _bytes_io.BytesIO()
        png.Writer(W, H, greyscale=C in (1, 2), alpha=C in (2, 4), bitdepth=16).write(buffer, arr.reshape(H, W * C))
        chunks = list(png.Reader(bytes=buffer.getvalue()).chunks())
        chunks[1:1] = _png_chunks(meta)  # right after IHDR, before IDAT as the PNG spec requires
        with open(tmp, "wb") as f:
            png.write_chunks(f, chunks)
    else:
        from PIL import Image, PngImagePlugin

        im = Image.fromarray(arr[..., 0] if arr.shape[-1] == 1 else arr)
        kwargs = {k: meta[k] for k in ("icc_profile", "exif", "dpi") if k in meta}
        if fmt == "jpeg":
            kwargs.update(quality=quality, subsampling=0)  # 4:4:4: no colour blur on top of the filter's
        elif meta.get("text"):
            pnginfo = PngImagePlugin.PngInfo()
            for key, value in meta["text"]:
                pnginfo.add_itxt(key, value)
            kwargs["pnginfo"] = pnginfo
        im.save(tmp, format="JPEG" if fmt == "jpeg" else "PNG", **kwargs)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def signals_held():
    """Hold back SIGINT, SIGTERM and SIGHUP (POSIX) while the block runs; they arrive right after it.

    Python runs signal handlers between bytecodes of the main thread, so the ``KeyboardInterrupt``
    of Ctrl-C (or the command line's SIGTERM/SIGHUP handler) could come between creating a
    temporary file and remembering its name, where no clean-up can find it.
    """
    import signal

    block = getattr(signal, "pthread_sigmask", None)
    if block is None or threading.current_thread() is not threading.main_thread():
        yield  # other threads never run Python signal handlers
        return
    held = {getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n)}
    previous = block(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        block(signal.SIG_SETMASK, previous)


def _temp_prefix(path: Path) -> str:
    """A hidden temporary name beside ``path`` that stays within the file system's name limit."""
    try:
        name_max = os.pathconf(path.parent, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        name_max = 255
    room = name_max - len(os.fsencode(path.suffix)) - 8 - 2  # mkstemp adds 8 random characters, we add 2 dots
    stem = path.stem
    while len(os.fsencode(stem)) > room:  # the bytes the file system stores (any name, even not UTF-8)
        stem = stem[:-1]
    return f".{stem}."


def write_image(
    path: PathLike,
    image: torch.Tensor,
    bit_depth: int = 8,
    overwrite: bool = True,
    quality: int = 95,
    info: Optional[ImageInfo] = None,
) -> Path:
    """Write a ``(C, H, W)`` or ``(1, C, H, W)`` image in ``[0, 1]`` atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; the extension picks the format (PNG, JPEG, TIFF).
    image : Tensor
        Floating image, values clipped to ``[0, 1]`` for integer formats.
    bit_depth : {8, 16, 32}
        Sample depth: 8 (any format), 16 (PNG, TIFF), 32 (float TIFF only).
    overwrite : bool
        If False, raise ``FileExistsError`` when ``path`` exists.
    quality : int
        JPEG quality (1-95).
    info : ImageInfo, optional
        Metadata to carry over, usually from :func:`read_image`: ICC profile, EXIF, DPI and PNG
        text are written where the format can store them (an :class:`ImageNotice` names the rest).

    Returns
    -------
    Path
        The path written.

    Notes
    -----
    The image is first written to a hidden temporary file in the destination folder and then
    moved over ``path`` with :func:`os.replace` (atomic on POSIX and Windows), so readers never see
    a partial file and a failed write leaves any previous file intact.

    See Also
    --------
    write_image_array : the same for samples already quantised (numpy ``uint8``/``uint16``).
    """
    path = Path(path)
    fmt = _format_of(path)
    _check_bit_depth(fmt, bit_depth)
    return _write_file(path, fmt, _to_array(image, bit_depth), bit_depth, overwrite, quality, info)


def write_image_array(
    path: PathLike,
    array: np.ndarray,
    overwrite: bool = True,
    quality: int = 95,
    info: Optional[ImageInfo] = None,
) -> Path:
    """Write ``(H, W, C)`` or ``(H, W)`` samples as they are, atomically (see :func:`write_image`).

    Parameters
    ----------
    path : str or os.PathLike
        Destination; the extension picks the format (PNG, JPEG, TIFF).
    array : numpy.ndarray
        ``uint8`` (any format), ``uint16`` (PNG, TIFF) or ``float32`` (TIFF) samples, ``C`` in
        {1, 2, 3, 4}; the dtype is the bit depth written.
    overwrite, quality, info
        As for :func:`write_image`.

    Returns
    -------
    Path
        The path written.
    """
    path = Path(path)
    fmt = _format_of(path)
    if not isinstance(array, np.ndarray):
        raise TypeError(f"array must be a numpy array, got {type(array).__name__}")
    bit_depth = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16, np.dtype(np.float32): 32}.get(array.dtype)
    if bit_depth is None:
        raise TypeError(f"array must hold uint8, uint16 or float32 samples, got dtype {array.dtype}")
    arr = array[..., None] if array.ndim == 2 else array
    if arr.ndim != 3 or arr.shape[-1] not in (1, 2, 3, 4) or min(arr.shape) < 1:
        raise ValueError(f"array must have shape (H, W, C) or (H, W) with C in 1..4, got {array.shape}")
    _check_bit_depth(fmt, bit_depth)
    if bit_depth == 32 and not np.isfinite(arr).all():
        raise ValueError("array must be finite (it holds NaN or infinity)")
    return _write_file(path, fmt, arr, bit_depth, overwrite, quality, info)


def _check_bit_depth(fmt: str, bit_depth: int) -> None:
    if bit_depth not in SAMPLE_TYPES:
        raise ValueError(f"bit_depth must be 8, 16 or 32, got {bit_depth!r}")
    if fmt == "jpeg" and bit_depth != 8:
        raise ValueError(f"JPEG stores 8-bit images only, got bit_depth={bit_depth}; write a .png or .tif instead")
    if fmt == "png" and bit_depth == 32:
        raise ValueError("bit_depth=32 (float) is supported for TIFF only; use a .tif path or bit_depth 8/16")


def _write_file(path: Path, fmt: str, arr: np.ndarray, bit_depth: int, overwrite: bool, quality: int,
                info: Optional[ImageInfo]) -> Path:
    """The checks on the destination, then the atomic write of ``(H, W, C)`` samples."""
    if fmt == "jpeg" and arr.shape[-1] in (2, 4):
        raise ValueError("JPEG cannot store an alpha channel; write a .png or .tif instead, or drop the alpha")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: '{path.parent}'")
    if not overwrite and os.path.lexists(path):  # a dangling symbolic link is an existing output too
        raise FileExistsError(f"output exists: '{path}' (pass overwrite=True to replace it)")
    meta = _metadata_for(fmt, bit_depth, info, path)
    tmp = None
    try:
        with signals_held():  # the temporary file exists only once its name is known to the clean-up
            fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=path.suffix, dir=path.parent)
            tmp = Path(tmp_name)
        os.close(fd)
        _write_array(tmp, arr, fmt, bit_depth, quality, meta)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual permissions
        os.replace(tmp, path)
    except OSError as e:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise OSError(f"cannot write '{path}': {e.strerror or e}") from None
    except BaseException:  # KeyboardInterrupt, the command line's SIGTERM/SIGHUP, a codec's error
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise
    return path


def labelled_row(panels, labels, gap: int = 8, font_size: int = 0) -> torch.Tensor:
    """Put images side by side with a caption above each, for figures (``(1, 3, H', W')`` in [0, 1]).

    Parameters
    ----------
    panels : sequence of Tensor
        ``(1, C, H, W)`` or ``(C, H, W)`` images in ``[0, 1]`` of one height; ``C`` = 1 is shown gray.
    labels : sequence of str
        One caption per panel, drawn in black on a white strip above it.
    gap : int
        White pixels between panels.
    font_size : int
        Caption height in pixels; 0 picks ``max(12, H // 20)``.
    """
    from PIL import Image, ImageDraw, ImageFont

    if len(panels) != len(labels) or not panels:
        raise ValueError(f"panels and labels must be non-empty and of one length, got {len(panels)} and {len(labels)}")
    rows = [p[0] if p.dim() == 4 else p for p in panels]
    heights = {int(p.shape[-2]) for p in rows}
    if len(heights) != 1:
        raise ValueError(f"panels must share one height, got heights {sorted(heights)}")
    H = heights.pop()
    rgb = [p.expand(3, -1, -1) if p.shape[0] == 1 else p[:3] for p in rows]
    size = font_size or max(12, H // 20)
    strip = size + size // 2
    white = torch.ones(3, H + strip, gap)
    parts = []
    for i, (p, text) in enumerate(zip(rgb, labels)):
        caption = Image.new("L", (int(p.shape[-1]), strip), 255)
        ImageDraw.Draw(caption).text((size // 3, size // 6), text, fill=0, font=ImageFont.load_default(size))
        head = torch.from_numpy(np.asarray(caption, dtype=np.float32) / 255.0).expand(3, -1, -1)
        parts += ([white] if i else []) + [torch.cat([head, p.detach().float().cpu().clamp(0, 1)], dim=-2)]
    return torch.cat(parts, dim=-1)[None]
