"""File formats, limits and the records of an image file: what both the readers and the writers of
:mod:`torch_ifd.io` share, and what the command line needs before it imports torch.

This module imports the standard library only, so ``torch-ifd --help`` and the command line's file
planning stay fast.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Tuple, Union

__all__ = [
    "PathLike", "SUPPORTED_EXTENSIONS", "DEFAULT_MAX_PIXELS", "EXT_FORMAT", "ORIENTATION_TAG", "ImageNotice",
    "ImageReadError", "ImageInfo", "format_of", "is_image_path", "notice",
]

PathLike = Union[str, os.PathLike]

#: file extensions (lower case) understood by :func:`torch_ifd.io.read_image` and :func:`torch_ifd.io.write_image`
SUPPORTED_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
#: largest image (width x height) that :func:`torch_ifd.io.read_image` decodes unless told otherwise
DEFAULT_MAX_PIXELS = 2**28
#: the format written for each extension
EXT_FORMAT = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".tif": "tiff", ".tiff": "tiff"}
#: the EXIF / TIFF orientation tag (274)
ORIENTATION_TAG = 0x0112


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


def format_of(path: Path) -> str:
    """The format (``'png'``, ``'jpeg'``, ``'tiff'``) that ``path``'s extension names; ``ValueError`` otherwise."""
    fmt = EXT_FORMAT.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(
            f"unsupported image extension {path.suffix!r} for '{path}'; expected one of {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    return fmt


def is_image_path(path: PathLike) -> bool:
    """True when ``path`` has one of :data:`SUPPORTED_EXTENSIONS`."""
    return Path(path).suffix.lower() in SUPPORTED_EXTENSIONS


def notice(path: Path, message: str) -> None:
    """Announce a conversion or dropped metadata of ``path`` as one :class:`ImageNotice` (a warning the
    command line prints as a one-line note); reported at the caller of the reader or writer."""
    warnings.warn(f"{path.name}: {message}", ImageNotice, stacklevel=3)

