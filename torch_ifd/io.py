"""Reading and writing 8/16-bit PNG, JPEG and TIFF images as ``(1, C, H, W)`` tensors.

Images are returned as floating tensors in ``[0, 1]`` with ``C`` = 1 (gray), 2 (gray + alpha),
3 (RGB) or 4 (RGBA), together with an :class:`ImageInfo` that remembers the file's bit depth so
that a filtered image can be written back at the same depth. Writes are atomic: the data go to a
temporary file in the destination folder which is then renamed over the target with
:func:`os.replace`, so a crash never leaves a half-written image behind.

PNG and JPEG go through imageio/Pillow; 16-bit PNG through ``pypng`` (Pillow cannot write 16-bit
colour PNG and reads it as 8-bit); TIFF through ``tifffile`` (8, 16 bit and float32).
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Tuple, Union

import numpy as np
import torch

from ._checks import check_image

__all__ = ["ImageInfo", "read_image", "write_image", "SUPPORTED_EXTENSIONS", "is_image_path"]

PathLike = Union[str, os.PathLike]

#: file extensions (lower case) understood by :func:`read_image` and :func:`write_image`
SUPPORTED_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
_BIT_DEPTHS = {8: np.uint8, 16: np.uint16, 32: np.float32}


@dataclass(frozen=True)
class ImageInfo:
    """What :func:`read_image` learnt about a file.

    Attributes
    ----------
    bit_depth : int
        8, 16, or 32 (float32 TIFF).
    channels : int
        1 gray, 2 gray + alpha, 3 RGB, 4 RGBA.
    format : str
        ``'png'``, ``'jpeg'`` or ``'tiff'``.
    """

    bit_depth: int
    channels: int
    format: str

    @property
    def has_alpha(self) -> bool:
        return self.channels in (2, 4)


def _format_of(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise ValueError(
            f"unsupported image extension {path.suffix!r} for '{path}'; expected one of {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    return {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".tif": "tiff", ".tiff": "tiff"}[ext]


def is_image_path(path: PathLike) -> bool:
    """True when ``path`` has one of :data:`SUPPORTED_EXTENSIONS`."""
    return Path(path).suffix.lower() in SUPPORTED_EXTENSIONS


def _png_bit_depth(path: Path) -> int:
    with open(path, "rb") as f:
        head = f.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError("not a PNG file")
    return head[24]


def _read_png16(path: Path) -> np.ndarray:
    png = _pypng()
    width, height, rows, meta = png.Reader(filename=str(path)).asDirect()
    planes = meta["planes"]
    arr = np.vstack([np.asarray(r, dtype=np.uint16) for r in rows]).reshape(height, width, planes)
    return arr


def _pypng():
    try:
        import png  # pypng
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("16-bit PNG needs the 'pypng' package: pip install pypng") from e
    return png


def _read_array(path: Path, fmt: str) -> np.ndarray:
    if fmt == "tiff":
        import tifffile

        arr = tifffile.imread(str(path))
        if arr.ndim == 3 and arr.shape[0] in (1, 2, 3, 4) and arr.shape[-1] not in (1, 2, 3, 4):
            arr = np.moveaxis(arr, 0, -1)  # planar (C, H, W) TIFF
        return arr
    if fmt == "png" and _png_bit_depth(path) == 16:
        return _read_png16(path)
    import imageio.v3 as iio

    return iio.imread(str(path))


def read_image(path: PathLike, dtype: torch.dtype = torch.float32) -> Tuple[torch.Tensor, ImageInfo]:
    """Read an image file into a ``(1, C, H, W)`` tensor in ``[0, 1]``.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.png``, ``.jpg``/``.jpeg`` or ``.tif``/``.tiff`` file.
    dtype : torch.dtype
        Floating dtype of the result.

    Returns
    -------
    image : Tensor
        ``(1, C, H, W)``, ``C`` in {1, 2, 3, 4}; integer images are divided by ``2**bits - 1``,
        float TIFFs are returned as stored.
    info : ImageInfo
        Bit depth, channel count and format, for writing the result back alike.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    ValueError
        Unsupported extension, unreadable or corrupt file, or an unsupported layout.
    """
    path = Path(path)
    fmt = _format_of(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such image file: '{path}'")
    try:
        arr = _read_array(path, fmt)
    except (OSError, ValueError, SyntaxError, KeyError, RuntimeError) as e:
        raise ValueError(f"cannot read image '{path}': {e}") from None
    arr = np.asarray(arr)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[-1] not in (1, 2, 3, 4):
        raise ValueError(f"cannot read image '{path}': unsupported array layout of shape {arr.shape}")
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8) * 255
    if arr.dtype == np.uint8:
        bits, scale = 8, 255.0
    elif arr.dtype == np.uint16:
        bits, scale, arr = 16, 65535.0, arr.astype(np.int32)  # torch has few uint16 kernels
    elif arr.dtype.kind == "f":
        bits, scale = 32, 1.0
    else:
        raise ValueError(f"cannot read image '{path}': unsupported sample type {arr.dtype}")
    # one floating copy, already in (C, H, W) order
    image = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1).to(dtype, memory_format=torch.contiguous_format)
    if scale != 1.0:
        image.div_(scale)
    return image[None], ImageInfo(bit_depth=bits, channels=arr.shape[-1], format=fmt)


def _to_array(image: torch.Tensor, bit_depth: int) -> np.ndarray:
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
    out = np.empty((H, W, C), dtype=_BIT_DEPTHS[bit_depth])
    rows = max(1, 2**22 // max(1, W * C))  # quantise in blocks of rows: bounded float64 temporaries
    for r in range(0, H, rows):
        block = src[:, r : r + rows].to(torch.float64).permute(1, 2, 0).numpy()
        out[r : r + rows] = np.round(np.clip(block, 0.0, 1.0) * top)
    return out


def _write_array(tmp: Path, arr: np.ndarray, fmt: str, bit_depth: int, quality: int) -> None:
    if fmt == "tiff":
        import tifffile

        photometric = "minisblack" if arr.shape[-1] in (1, 2) else "rgb"
        extra = ("unassalpha",) if arr.shape[-1] in (2, 4) else None
        tifffile.imwrite(str(tmp), arr if arr.shape[-1] != 1 else arr[..., 0], photometric=photometric, extrasamples=extra)
    elif fmt == "png" and bit_depth == 16:
        png = _pypng()
        H, W, C = arr.shape
        writer = png.Writer(W, H, greyscale=C in (1, 2), alpha=C in (2, 4), bitdepth=16)
        with open(tmp, "wb") as f:
            writer.write(f, arr.reshape(H, W * C))
    else:
        import imageio.v3 as iio

        data = arr[..., 0] if arr.shape[-1] == 1 else arr
        kwargs = {"quality": quality} if fmt == "jpeg" else {}
        iio.imwrite(str(tmp), data, extension=tmp.suffix, **kwargs)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_image(
    path: PathLike,
    image: torch.Tensor,
    bit_depth: int = 8,
    overwrite: bool = True,
    quality: int = 95,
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

    Returns
    -------
    Path
        The path written.

    Notes
    -----
    The image is first written to a hidden temporary file in the destination folder and then
    moved over ``path`` with :func:`os.replace` (atomic on POSIX and Windows), so readers never see
    a partial file and a failed write leaves any previous file intact.
    """
    path = Path(path)
    fmt = _format_of(path)
    if bit_depth not in _BIT_DEPTHS:
        raise ValueError(f"bit_depth must be 8, 16 or 32, got {bit_depth!r}")
    if fmt == "jpeg" and bit_depth != 8:
        raise ValueError(f"JPEG stores 8-bit images only, got bit_depth={bit_depth}; write a .png or .tif instead")
    if fmt == "png" and bit_depth == 32:
        raise ValueError("bit_depth=32 (float) is supported for TIFF only; use a .tif path or bit_depth 8/16")
    arr = _to_array(image, bit_depth)
    if fmt == "jpeg" and arr.shape[-1] in (2, 4):
        raise ValueError("JPEG cannot store an alpha channel; write a .png or .tif instead, or drop the alpha")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: '{path.parent}'")
    if not overwrite and path.exists():
        raise FileExistsError(f"output exists: '{path}' (pass overwrite=True to replace it)")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        _write_array(tmp, arr, fmt, bit_depth, quality)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
