"""A corpus of odd photo files, made here with Pillow/pypng/tifffile/struct (no downloads).

``make_corpus(folder)`` writes every file and returns ``{name: Expect}``, which says how
``torch_ifd.io.read_image`` (and so ``torch-ifd denoise``) must handle it: the upright array an
independent reader gives, the channels and bit depth after conversion, the notice to expect, the
metadata that must survive, or the error.
"""
from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
import png  # pypng
import tifffile
from PIL import Image, ImageCms, ImageOps, PngImagePlugin

H, W = 20, 28  # small and not square, so a rotation shows in the shape


@dataclass
class Expect:
    channels: int = 3
    bit_depth: int = 8
    upright: Optional[np.ndarray] = None  # (H, W, C) as an independent reader displays it, in [0, 1]
    tolerance: float = 0.0  # max |read - upright| (JPEG is lossy)
    notice: Optional[str] = None  # substring of the one ImageNotice expected on read
    icc: Optional[bytes] = None
    exif_make: Optional[str] = None  # EXIF 'Make' tag that must survive
    dpi: Optional[Tuple[float, float]] = None
    text: Tuple[Tuple[str, str], ...] = ()
    error: Optional[str] = None  # substring of the ImageReadError
    write_ext: Optional[str] = None  # output extension if not the input's
    extra: Dict[str, object] = field(default_factory=dict)


def _gradient(C, dtype=np.uint8, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    top = 255 if dtype == np.uint8 else 65535
    base = np.stack([(x / (W - 1)), (y / (H - 1)), 0.5 + 0.0 * x, (x + y) / (W + H)], -1)[..., :C]
    noise = 0.05 * rng.standard_normal(base.shape)
    return np.round(np.clip(base + noise, 0, 1) * top).astype(dtype)


def srgb_profile() -> bytes:
    return ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()


def _exif(orientation: Optional[int]) -> Image.Exif:
    exif = Image.Exif()
    exif[0x010F] = "TestCam"  # Make
    if orientation is not None:
        exif[0x0112] = orientation
    return exif


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def forged_png(width: int, height: int) -> bytes:
    """A tiny PNG whose header declares ``width x height`` (a 'decompression bomb')."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + _png_chunk(b"IEND", b"")


def forged_tiff(width: int, height: int) -> bytes:
    """A tiny little-endian TIFF whose header declares ``width x height`` 8-bit gray, one strip."""
    tags = [(256, 4, width), (257, 4, height), (258, 3, 8), (259, 3, 1), (262, 3, 1),
            (273, 4, 8 + 2 + 12 * 9 + 4), (277, 3, 1), (278, 4, height), (279, 4, 64)]
    ifd = struct.pack("<H", len(tags)) + b"".join(struct.pack("<HHII", t, typ, 1, v) for t, typ, v in tags) + b"\x00" * 4
    return b"II*\x00" + struct.pack("<I", 8) + ifd + b"\x00" * 64


def make_corpus(folder: Path) -> Dict[str, Expect]:
    folder.mkdir(parents=True, exist_ok=True)
    icc = srgb_profile()
    out: Dict[str, Expect] = {}

    # 1. phone photo: EXIF orientation 6 and an ICC profile
    rgb = _gradient(3, seed=1)
    Image.fromarray(rgb).save(folder / "phone_rotated.jpg", quality=95, exif=_exif(6), icc_profile=icc, dpi=(72, 72))
    upright = np.asarray(ImageOps.exif_transpose(Image.open(folder / "phone_rotated.jpg")).convert("RGB")) / 255.0
    out["phone_rotated.jpg"] = Expect(3, 8, upright, 0.0, icc=icc, exif_make="TestCam", dpi=(72.0, 72.0))

    # 2. PNG with an ICC profile, a DPI and text chunks
    info = PngImagePlugin.PngInfo()
    info.add_text("Title", "odd corpus")
    info.add_itxt("Comment", "naïve ünïcode")
    Image.fromarray(rgb).save(folder / "icc_text.png", icc_profile=icc, pnginfo=info, dpi=(300, 300))
    out["icc_text.png"] = Expect(3, 8, rgb / 255.0, icc=icc, dpi=(300.0, 300.0),
                                 text=(("Title", "odd corpus"), ("Comment", "naïve ünïcode")))

    # 3. CMYK JPEG -> RGB
    cmyk = Image.fromarray(rgb).convert("CMYK")
    cmyk.save(folder / "cmyk.jpg", quality=95)
    ref = np.asarray(Image.open(folder / "cmyk.jpg").convert("RGB")) / 255.0
    out["cmyk.jpg"] = Expect(3, 8, ref, 0.0, notice="CMYK image converted to RGB")

    # 4. palette PNG -> RGB; 5. palette PNG with a transparent entry -> RGBA
    pal = Image.fromarray(rgb).quantize(16)
    pal.save(folder / "palette.png")
    out["palette.png"] = Expect(3, 8, np.asarray(pal.convert("RGB")) / 255.0, notice="palette image converted to RGB")
    pal.save(folder / "palette_transparent.png", transparency=0)
    ref = np.asarray(Image.open(folder / "palette_transparent.png").convert("RGBA")) / 255.0
    out["palette_transparent.png"] = Expect(4, 8, ref, notice="palette image converted to RGBA")

    # 6. 1-bit PNG -> 8-bit gray
    bilevel = Image.fromarray(rgb[..., 0] > 128)
    bilevel.save(folder / "bilevel.png")
    out["bilevel.png"] = Expect(1, 8, (rgb[..., :1] > 128).astype(float), notice="1-bit image read as 8-bit gray")

    # 7. 16-bit gray PNG; 8. 16-bit RGB PNG with ICC and DPI (through pypng + chunks)
    g16 = _gradient(1, np.uint16, seed=2)
    with open(folder / "gray16.png", "wb") as f:
        png.Writer(W, H, greyscale=True, bitdepth=16).write(f, g16.reshape(H, W))
    out["gray16.png"] = Expect(1, 16, g16 / 65535.0)
    rgb16 = _gradient(3, np.uint16, seed=3)
    Image.fromarray(rgb).save(buf := io.BytesIO(), format="PNG", icc_profile=icc, dpi=(150, 150))  # metadata donor
    chunks = [c for c in png.Reader(bytes=buf.getvalue()).chunks() if c[0] in (b"iCCP", b"pHYs")]
    body = io.BytesIO()
    png.Writer(W, H, greyscale=False, bitdepth=16).write(body, rgb16.reshape(H, W * 3))
    all_chunks = list(png.Reader(bytes=body.getvalue()).chunks())
    all_chunks[1:1] = chunks
    with open(folder / "rgb16_icc.png", "wb") as f:
        png.write_chunks(f, all_chunks)
    out["rgb16_icc.png"] = Expect(3, 16, rgb16 / 65535.0, icc=icc, dpi=(150.0, 150.0))

    # 9. 16-bit RGBA TIFF with a mirrored orientation tag (4 = top-bottom flip)
    rgba16 = _gradient(4, np.uint16, seed=4)
    tifffile.imwrite(folder / "rgba16_flipped.tif", rgba16, photometric="rgb", extrasamples=("unassalpha",),
                     extratags=[(274, 3, 1, 4, True)])
    out["rgba16_flipped.tif"] = Expect(4, 16, rgba16[::-1] / 65535.0)

    # 10. gray + alpha PNG
    la = _gradient(2, seed=5)
    Image.fromarray(la, mode="LA").save(folder / "gray_alpha.png")
    out["gray_alpha.png"] = Expect(2, 8, la / 255.0)

    # 11. float TIFF with values outside [0, 1] (HDR-ish) and a DPI
    flt = (_gradient(3, seed=6) / 255.0 * 1.5 - 0.1).astype(np.float32)
    tifffile.imwrite(folder / "float32.tif", flt, photometric="rgb", resolution=(200, 200), resolutionunit="INCH",
                     iccprofile=icc)
    out["float32.tif"] = Expect(3, 32, flt.astype(np.float64), icc=icc, dpi=(200.0, 200.0))

    # 12. non-ASCII file name, and a file name of 249 characters (the temporary name must still fit)
    Image.fromarray(rgb).save(folder / "café_фото_写真.png")
    out["café_фото_写真.png"] = Expect(3, 8, rgb / 255.0)
    long_name = "l" * 245 + ".png"
    Image.fromarray(rgb).save(folder / long_name)
    out[long_name] = Expect(3, 8, rgb / 255.0)

    # 13. RGB PNG with a transparent colour key (tRNS) -> RGBA
    Image.fromarray(rgb).save(folder / "colour_key.png", transparency=tuple(int(v) for v in rgb[0, 0]))
    ref = np.asarray(Image.open(folder / "colour_key.png").convert("RGBA")) / 255.0
    out["colour_key.png"] = Expect(4, 8, ref, notice="colour key converted to an alpha channel")

    # broken files: each is an error naming the file, and the batch goes on
    jpeg = (folder / "phone_rotated.jpg").read_bytes()
    (folder / "truncated.jpg").write_bytes(jpeg[: len(jpeg) // 2])
    out["truncated.jpg"] = Expect(error="OSError")
    sos = jpeg.find(b"\xff\xda")  # corrupt bytes in the structure: the start-of-scan marker broken
    (folder / "corrupt_marker.jpg").write_bytes(jpeg[:sos] + b"\xff\xf1" + jpeg[sos + 2 :])
    out["corrupt_marker.jpg"] = Expect(error="OSError")
    flipped = bytearray((folder / "icc_text.png").read_bytes())  # a flipped byte inside the pixel data
    idat = flipped.find(b"IDAT")
    flipped[idat + 20] ^= 0xFF
    (folder / "flipped_byte.png").write_bytes(bytes(flipped))
    out["flipped_byte.png"] = Expect(error="Error")
    p16 = (folder / "rgb16_icc.png").read_bytes()
    (folder / "truncated16.png").write_bytes(p16[: len(p16) * 2 // 3])
    out["truncated16.png"] = Expect(error="Error")
    (folder / "bomb.png").write_bytes(forged_png(20000, 20000))
    out["bomb.png"] = Expect(error="over the limit")
    (folder / "bomb.tif").write_bytes(forged_tiff(100000, 100000))
    out["bomb.tif"] = Expect(error="over the limit")
    (folder / "not_a_png.png").write_bytes(b"plain text, not an image")
    out["not_a_png.png"] = Expect(error="cannot identify")
    return out
