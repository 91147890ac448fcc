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

from pathlib import Path
from typing import Optional, Tuple

import numpy as np
import torch

from ._formats import (DEFAULT_MAX_PIXELS, SUPPORTED_EXTENSIONS, ImageInfo, ImageNotice, ImageReadError, PathLike,
                       format_of, is_image_path)
from ._image_read import logged_by, path_being_read, read_samples
from ._image_write import SAMPLE_TYPES, check_bit_depth, signals_held, to_array, write_file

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
    "SAMPLE_TYPES",
    "is_image_path",
    "labelled_row",
    "logged_by",
    "path_being_read",
    "signals_held",
]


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
    return read_samples(path, max_pixels)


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
    fmt = format_of(path)
    check_bit_depth(fmt, bit_depth)
    return write_file(path, fmt, to_array(image, bit_depth), bit_depth, overwrite, quality, info)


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
    fmt = format_of(path)
    if not isinstance(array, np.ndarray):
        raise TypeError(f"array must be a numpy array, got {type(array).__name__}")
    bit_depth = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16, np.dtype(np.float32): 32}.get(array.dtype)
    if bit_depth is None:
        raise TypeError(f"array must hold uint8, uint16 or float32 samples, got dtype {array.dtype}")
    arr = array[..., None] if array.ndim == 2 else array
    if arr.ndim != 3 or arr.shape[-1] not in (1, 2, 3, 4) or min(arr.shape) < 1:
        raise ValueError(f"array must have shape (H, W, C) or (H, W) with C in 1..4, got {array.shape}")
    check_bit_depth(fmt, bit_depth)
    if bit_depth == 32 and not np.isfinite(arr).all():
        raise ValueError("array must be finite (it holds NaN or infinity)")
    return write_file(path, fmt, arr, bit_depth, overwrite, quality, info)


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
