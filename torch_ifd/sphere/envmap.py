"""Equirectangular (lat-long) environment maps: I/O, geometry, exact SH projection, resampling.

Convention (the Conventions page, ``docs/conventions.rst``): a map is a ``(3, H, W)`` tensor with
``W = 2H``; pixel ``(i, j)`` is centred on polar angle :math:`\\theta = \\pi(i+\\tfrac12)/H` from +z and azimuth
:math:`\\phi = 2\\pi(j+\\tfrac12)/W`, direction :math:`(\\sin\\theta\\cos\\phi, \\sin\\theta\\sin\\phi, \\cos\\theta)`;
row 0 is the zenith. A map is treated as *piecewise constant* over its pixels: pixel ``(i, j)`` covers
:math:`\\theta\\in[\\pi i/H, \\pi(i+1)/H]`, :math:`\\phi\\in[2\\pi j/W, 2\\pi(j+1)/W]`, with solid angle
:math:`(\\cos\\theta_i^- - \\cos\\theta_i^+)\\,2\\pi/W`. :func:`sh_project` integrates the SH exactly over
each pixel (closed form in longitude, Gauss–Legendre in :math:`\\cos\\theta`), so projecting a map is
exact up to rounding, not a midpoint rule.

Lossy EXR compression (DWAB) leaves tiny negative values (about -0.002 in the shipped maps); real
maps also hold suns of ~35,000. :func:`check_envmap` rejects NaN/Inf and the wrong shape;
:func:`clean_envmap` clamps negative values to 0 (the shader does this in ``prefilter``).
"""
from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np
import torch

from .._backends import require
from .._checks import check_dtype, check_finite, check_floating, check_int, check_tensor
from .quadrature import row_nodes
from .harmonics import sh_latitude_basis, sh_longitude_basis, sh_longitude_integrals, sh_project_grid, sh_synthesize_grid

__all__ = [
    "read_envmap",
    "write_envmap",
    "check_envmap",
    "clean_envmap",
    "envmap_directions",
    "envmap_solid_angles",
    "sh_project",
    "sh_synthesize",
    "downsample_envmap",
    "bundled_envmap_path",
    "bundled_envmap_names",
    "load_bundled_envmap",
]

PathLike = Union[str, os.PathLike]
_DATA = Path(__file__).resolve().parent.parent / "data" / "envmaps"


# ---------------------------------------------------------------------------------------------- checks
def check_envmap(env: object, name: str = "env") -> torch.Tensor:
    """Validate a ``(3, H, W)`` floating, finite lat-long map with ``W == 2H`` (``H >= 2``)."""
    check_floating(check_tensor(env, name), name)
    if env.dim() != 3 or env.shape[0] != 3:
        raise ValueError(f"{name} must have shape (3, H, W) (RGB lat-long map), got shape {tuple(env.shape)}")
    h, w = env.shape[1:]
    if w != 2 * h or h < 2:
        raise ValueError(f"{name} must be an equirectangular map with W == 2H and H >= 2, got H={h}, W={w}")
    check_finite(env, name)
    return env


def clean_envmap(env: torch.Tensor) -> torch.Tensor:
    """Clamp negative radiance (lossy-compression noise) to 0; radiance is non-negative."""
    return env.clamp_min(0.0)


# ---------------------------------------------------------------------------------------------- I/O
#: largest map (width x height) that :func:`read_envmap` decodes unless told otherwise (as for photos)
DEFAULT_MAX_PIXELS = 2**28


def read_envmap(path: PathLike, dtype: torch.dtype = torch.float32,
                max_pixels: Optional[int] = DEFAULT_MAX_PIXELS) -> torch.Tensor:
    """Read an HDR lat-long environment map (``.exr`` with OpenEXR, ``.hdr`` Radiance RGBE with imagecodecs).

    Parameters
    ----------
    path : str or PathLike
        File to read, or the name of a bundled map (``'courtyard'``, see :func:`bundled_envmap_names`).
        The image must be ``W = 2H`` equirectangular, row 0 at the zenith. RGBA EXR files are read
        as RGB (alpha ignored, with an :class:`torch_ifd.io.ImageNotice`).
    dtype : torch.dtype
        Floating dtype of the result.
    max_pixels : int or None
        Refuse files whose header declares more than this many pixels (width x height), or more
        than the file's size can hold, before any pixel memory is allocated (a forged 100 000 x
        200 000 header costs nothing); ``None`` removes the limit.

    Returns
    -------
    Tensor, shape (3, H, W)
        Linear radiance, values as stored (tiny negatives kept; see :func:`clean_envmap`).

    Raises
    ------
    FileNotFoundError, ValueError
        Missing file, unknown extension, truncated or malformed file, a header over
        ``max_pixels``, wrong aspect ratio, NaN/Inf.
    """
    dtype = check_dtype(dtype)
    if max_pixels is not None:
        max_pixels = check_int(max_pixels, "max_pixels", minimum=1)
    p = Path(path)
    if not p.is_file() and isinstance(path, str) and path in bundled_envmap_names():
        p = bundled_envmap_path(path)  # a bundled map's name, as the command line accepts it
    if not p.is_file():
        raise FileNotFoundError(
            f"path: no such environment map file: {str(p)!r} (bundled maps, by name: {', '.join(bundled_envmap_names())})"
        )
    ext = p.suffix.lower()
    if ext == ".exr":
        arr = _read_exr(p, max_pixels)
    elif ext == ".hdr":
        arr = _read_hdr(p, max_pixels)
    else:
        raise ValueError(f"path must end in .exr or .hdr, got {p.suffix!r} ({str(p)!r})")
    env = torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1))).to(dtype)
    return check_envmap(env, f"environment map read from {str(p)!r}")


def _check_declared_size(p: Path, width: int, height: int, max_pixels: Optional[int], min_bytes: int) -> None:
    """Refuse a header's size before decoding: over the pixel limit, or more than the file can hold."""
    if width < 1 or height < 1:
        raise ValueError(f"{str(p)!r} declares an empty image ({width}x{height})")
    if max_pixels is not None and width * height > max_pixels:
        raise ValueError(
            f"{str(p)!r} declares {width}x{height} = {width * height:,} pixels, over the limit of {max_pixels:,} "
            f"(a forged or huge file; raise max_pixels to read it)"
        )
    size = p.stat().st_size
    if size < min_bytes:
        raise ValueError(
            f"{str(p)!r} is truncated or malformed: its header declares {width}x{height} pixels, which need at "
            f"least {min_bytes:,} bytes, but the file has {size:,}"
        )


#: scanlines per chunk of each EXR compression (the offset table holds one 8-byte entry per chunk)
_EXR_LINES_PER_CHUNK = {"NO": 1, "RLE": 1, "ZIPS": 1, "ZIP": 16, "PIZ": 32, "PXR24": 16, "B44": 32, "B44A": 32,
                        "DWAA": 32, "DWAB": 256}


def _exr_header_check(p: Path, max_pixels: Optional[int]) -> None:
    OpenEXR = require("OpenEXR", "exr", "reading .exr maps")

    with OpenEXR.File(str(p), header_only=True) as f:
        header = f.header()  # valid while the file is open
        (x0, y0), (x1, y1) = (np.asarray(v).tolist() for v in header["dataWindow"])
        name = str(header.get("compression", "")).split(".")[-1].replace("_COMPRESSION", "")
        tiled = "tile" in str(header.get("type", "")).lower()
    width, height = int(x1) - int(x0) + 1, int(y1) - int(y0) + 1
    lines = _EXR_LINES_PER_CHUNK.get(name, 256)
    # each chunk costs an offset (8 bytes) and its own header (y, size: 8 bytes); tiles are at least 1 x 1 px
    chunks = 1 if tiled else -(-height // lines)
    _check_declared_size(p, width, height, max_pixels, 16 * chunks)


def _read_exr(p: Path, max_pixels: Optional[int] = DEFAULT_MAX_PIXELS) -> np.ndarray:
    OpenEXR = require("OpenEXR", "exr", "reading .exr maps")

    try:
        _exr_header_check(p, max_pixels)
    except ValueError as e:
        if "declares" in str(e):
            raise
        raise ValueError(f"could not read EXR file {str(p)!r} (truncated or malformed?): {e}") from e
    except Exception as e:  # OpenEXR's header reader raises RuntimeError/OSError flavours
        raise ValueError(f"could not read EXR file {str(p)!r} (truncated or malformed?): {e}") from e
    try:
        with OpenEXR.File(str(p)) as f:
            ch = f.channels()
            if "RGB" in ch:
                arr = np.asarray(ch["RGB"].pixels, dtype=np.float32)
            elif all(c in ch for c in "RGB"):
                arr = np.stack([np.asarray(ch[c].pixels, dtype=np.float32) for c in "RGB"], -1)
            elif "RGBA" in ch or all(c in ch for c in "RGBA"):
                rgba = ch["RGBA"].pixels if "RGBA" in ch else np.stack([ch[c].pixels for c in "RGBA"], -1)
                arr = np.asarray(rgba, dtype=np.float32)[..., :3]
                from ..io import ImageNotice

                warnings.warn(f"{p.name}: RGBA environment map: RGB read, alpha ignored", ImageNotice, stacklevel=3)
            elif "Y" in ch:
                y = np.asarray(ch["Y"].pixels, dtype=np.float32)
                arr = np.stack([y, y, y], -1)
            else:
                raise ValueError(f"EXR file {str(p)!r} has no RGB or Y channels (found {sorted(ch)})")
    except Exception as e:  # OpenEXR raises ValueError/RuntimeError/OSError flavours on damaged files
        raise ValueError(f"could not read EXR file {str(p)!r} (truncated or malformed?): {e}") from e
    if arr.ndim != 3 or arr.shape[-1] < 3:
        raise ValueError(f"EXR file {str(p)!r} does not hold an RGB image (pixel array shape {arr.shape})")
    return arr[..., :3]


_HDR_RESOLUTION = re.compile(rb"\n([-+][XY]) +(\d+) +([-+][XY]) +(\d+)[ \t\r]*\n")


def _read_hdr(p: Path, max_pixels: Optional[int] = DEFAULT_MAX_PIXELS) -> np.ndarray:
    imagecodecs = require("imagecodecs", "exr", "reading Radiance .hdr maps")

    with open(p, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"#?"):
        raise ValueError(f"{str(p)!r} is not a Radiance .hdr file (missing '#?' signature)")
    # the resolution line follows the blank line that ends the header; check it before decoding
    end = head.find(b"\n\n")
    match = _HDR_RESOLUTION.match(head, end + 1) if end >= 0 else None
    if match is None:
        raise ValueError(f"could not read Radiance HDR file {str(p)!r} (truncated or malformed?): no resolution line")
    a, n1, b, n2 = match.groups()
    height, width = (int(n1), int(n2)) if a[1:] == b"Y" else (int(n2), int(n1))
    # every scanline takes at least 4 bytes (one RGBE pixel or an RLE scanline header)
    _check_declared_size(p, width, height, max_pixels, match.end() + 4 * (int(n1)))
    data = p.read_bytes()
    try:
        arr = imagecodecs.rgbe_decode(data)
    except Exception as e:
        raise ValueError(f"could not read Radiance HDR file {str(p)!r} (truncated or malformed?): {e}") from e
    return np.asarray(arr, dtype=np.float32)


def write_envmap(path: PathLike, env: torch.Tensor) -> None:
    """Write a ``(3, H, W)`` map as ``.exr`` (float32 RGB, ZIP compression) or ``.hdr`` (RGBE, RLE).

    Negative values are clamped to 0 for ``.hdr`` (RGBE cannot store them).
    """
    p = Path(path)
    check_envmap(env)
    arr = np.ascontiguousarray(env.detach().cpu().to(torch.float32).numpy().transpose(1, 2, 0))
    ext = p.suffix.lower()
    if ext == ".exr":
        OpenEXR = require("OpenEXR", "exr", "writing .exr maps")

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"RGB": arr}) as f:
            f.write(str(p))
    elif ext == ".hdr":
        imagecodecs = require("imagecodecs", "exr", "writing Radiance .hdr maps")

        p.write_bytes(imagecodecs.rgbe_encode(np.maximum(arr, 0.0)))
    else:
        raise ValueError(f"path must end in .exr or .hdr, got {p.suffix!r} ({str(p)!r})")


# ---------------------------------------------------------------------------------------------- bundled data
def bundled_envmap_names() -> List[str]:
    """Names of the CC0 maps shipped with the package (``city``, ``courtyard``, ...)."""
    return sorted(q.stem for q in _DATA.glob("*.exr"))


def bundled_envmap_path(name: str) -> Path:
    """Path of a shipped map (1024x512 DWAB EXR, CC0 Poly Haven; see ``data/envmaps/LICENSE.txt``)."""
    p = _DATA / f"{name}.exr"
    if not p.is_file():
        raise ValueError(f"name must be one of {bundled_envmap_names()}, got {name!r}")
    return p


def load_bundled_envmap(name: str, height: Optional[int] = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Read a shipped map, optionally downsampled (solid-angle weighted) to ``height`` rows (512 / 2^k)."""
    env = read_envmap(bundled_envmap_path(name), dtype=torch.float64)
    if height is not None:
        h = env.shape[1]
        check_int(height, "height", minimum=1, maximum=h)
        if h % height:
            raise ValueError(f"height must divide {h}, got {height}")
        env = downsample_envmap(env, h // height)
    return env.to(dtype)


# ---------------------------------------------------------------------------------------------- geometry
def envmap_directions(height: int, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """Unit directions of the pixel centres, shape ``(H, 2H, 3)``."""
    h = check_int(height, "height", minimum=1)
    w = 2 * h
    theta = math.pi * (torch.arange(h, dtype=torch.float64) + 0.5) / h
    phi = 2 * math.pi * (torch.arange(w, dtype=torch.float64) + 0.5) / w
    st, ct = torch.sin(theta)[:, None], torch.cos(theta)[:, None]
    d = torch.stack([st * torch.cos(phi)[None], st * torch.sin(phi)[None], ct.expand(h, w)], dim=-1)
    return d.to(dtype=dtype, device=device)


def envmap_solid_angles(height: int, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """Exact solid angle of each pixel of a row, shape ``(H,)`` (all pixels of a row are equal); sums to 4π over the map."""
    h = check_int(height, "height", minimum=1)
    edges = torch.cos(math.pi * torch.arange(h + 1, dtype=torch.float64) / h)
    return ((edges[:-1] - edges[1:]) * (2 * math.pi / (2 * h))).to(dtype=dtype, device=device)


def _row_latitude_integrals(height: int, order: int, nodes: int = 6) -> torch.Tensor:
    """∫ A_k(z) dz over each pixel row (Gauss–Legendre in z = cos θ), shape ``(H, order**2)``, float64."""
    z, w = row_nodes(height, nodes)  # (H, nodes)
    s = torch.sqrt((1 - z * z).clamp_min(0))
    a = sh_latitude_basis(z.reshape(-1), s.reshape(-1), order).reshape(height, nodes, -1)
    return (a * w[..., None]).sum(1)


def sh_project(env: torch.Tensor, order: int) -> torch.Tensor:
    """SH coefficients of a piecewise-constant lat-long map, integrated exactly over each pixel.

    .. math:: e_l^m = \\sum_{i,j} E_{ij} \\int_{\\text{pixel } ij} y_l^m(\\omega)\\,d\\omega

    computed separably as a matrix product: closed-form longitude integrals of
    :math:`\\cos m\\phi, \\sin m\\phi` and 6-point Gauss–Legendre latitude integrals per row.

    Parameters
    ----------
    env : Tensor, shape (C, H, 2H) or (B, C, H, 2H)
    order : int
        Number of bands.

    Returns
    -------
    Tensor, shape (C, order**2) or (B, C, order**2), dtype of ``env``; differentiable in ``env``.
    """
    check_floating(check_tensor(env, "env"), "env")
    if env.dim() not in (3, 4) or env.shape[-1] != 2 * env.shape[-2]:
        raise ValueError(f"env must have shape (C, H, 2H) or (B, C, H, 2H), got shape {tuple(env.shape)}")
    order = check_int(order, "order", minimum=1)
    h, w = env.shape[-2:]
    lat = _row_latitude_integrals(h, order).to(env.device)
    phi_edges = 2 * math.pi * torch.arange(w + 1, dtype=torch.float64) / w
    lon = sh_longitude_integrals(phi_edges, order).to(env.device)
    return sh_project_grid(env, lat, lon, order)


def sh_synthesize(coeffs: torch.Tensor, height: int) -> torch.Tensor:
    """Evaluate an SH expansion ``(..., order**2)`` at the pixel centres of an ``(H, 2H)`` map -> ``(..., H, 2H)``."""
    order = int(round(math.sqrt(coeffs.shape[-1])))
    if order * order != coeffs.shape[-1]:
        raise ValueError(f"coeffs must have a square last dimension (order**2), got {coeffs.shape[-1]}")
    h = check_int(height, "height", minimum=1)
    theta = math.pi * (torch.arange(h, dtype=torch.float64) + 0.5) / h
    phi = 2 * math.pi * (torch.arange(2 * h, dtype=torch.float64) + 0.5) / (2 * h)
    lat = sh_latitude_basis(torch.cos(theta), torch.sin(theta), order).to(coeffs.device)
    lon = sh_longitude_basis(phi, order).to(coeffs.device)
    return sh_synthesize_grid(coeffs, lat, lon, order)


def downsample_envmap(env: torch.Tensor, factor: int) -> torch.Tensor:
    """Solid-angle-weighted box downsampling by an integer ``factor`` (preserves ∫E dω exactly)."""
    check_envmap(env)
    factor = check_int(factor, "factor", minimum=1)
    c, h, w = env.shape
    if h % factor:
        raise ValueError(f"factor must divide the map height {h}, got {factor}")
    sa = envmap_solid_angles(h, dtype=env.dtype, device=env.device)[:, None]
    num = (env * sa).reshape(c, h // factor, factor, w // factor, factor).sum((2, 4))
    den = sa.expand(h, w).reshape(h // factor, factor, w // factor, factor).sum((1, 3))
    return num / den
