"""The encoders behind :func:`torch_ifd.io.write_image` and :func:`torch_ifd.io.write_image_array`:
quantisation, the metadata each format can store, and the atomic write (a temporary file in the
destination folder, renamed over the target with :func:`os.replace`).
"""
from __future__ import annotations

import io as _bytes_io
import os
import struct
import tempfile
import threading
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from ._checks import check_image, check_tensor
from ._formats import ImageInfo, notice

__all__ = ["SAMPLE_TYPES", "to_array", "check_bit_depth", "write_file", "signals_held"]

#: the numpy sample type of each bit depth a file may hold
SAMPLE_TYPES = {8: np.uint8, 16: np.uint16, 32: np.float32}


def to_array(image: torch.Tensor, bit_depth: int) -> np.ndarray:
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
        notice(path, "the EXIF block of info does not parse and was not written (it would make the file unreadable)")
        meta["exif"] = None
    if dropped:
        notice(path, f"{' and '.join(dropped)} cannot be stored in {fmt.upper()} and were not written")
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


def check_bit_depth(fmt: str, bit_depth: int) -> None:
    if bit_depth not in SAMPLE_TYPES:
        raise ValueError(f"bit_depth must be 8, 16 or 32, got {bit_depth!r}")
    if fmt == "jpeg" and bit_depth != 8:
        raise ValueError(f"JPEG stores 8-bit images only, got bit_depth={bit_depth}; write a .png or .tif instead")
    if fmt == "png" and bit_depth == 32:
        raise ValueError("bit_depth=32 (float) is supported for TIFF only; use a .tif path or bit_depth 8/16")


def write_file(path: Path, fmt: str, arr: np.ndarray, bit_depth: int, overwrite: bool, quality: int,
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

