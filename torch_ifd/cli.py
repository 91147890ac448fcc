"""The ``torch-ifd`` command line (also ``python -m torch_ifd``).

Sub-commands
------------
``torch-ifd denoise [INPUT ...] [-o OUT]``
    Hessian/structure-guided anisotropic smoothing (:func:`torch_ifd.anisotropic_smooth`) of PNG,
    JPEG or TIFF images (8/16-bit, gray/RGB(A)), one file, many files or folders in one go.
    Without INPUT, denoises a bundled image with synthetic noise and writes a before/after figure.
``torch-ifd shade ENVMAP -o OUT``
    Renders a sphere lit by an environment map with a BRDF, by spherical IFD.

Safety rules: an input is never overwritten; every output is written atomically (temporary file +
rename); an existing output is refused unless ``--overwrite``. Errors are one line on stderr;
exit status 0 = success, 1 = some image failed to process, 2 = bad command line or files.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

PROG = "torch-ifd"
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class CLIError(Exception):
    """A user error: printed as one line, exit status ``code``."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors raised as :class:`CLIError` instead of printing usage."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise CLIError(f"{message} (see '{self.prog} --help')")


# ------------------------------------------------------------------------------------------------
# argument types
# ------------------------------------------------------------------------------------------------


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _nonnegative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def _strength(text: str) -> float:
    v = _nonnegative_float(text)
    if v > 4.0:  # torch_ifd.denoising.MAX_STRENGTH (not imported here: --help must not import torch)
        raise argparse.ArgumentTypeError(f"expected a number in [0, 4], got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return v


def _nonnegative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def _device(text: str):
    import torch

    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"not a torch device: {text!r} (e.g. cpu, cuda, cuda:1)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"device {text!r} requested but CUDA is not available here")
    if dev.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise argparse.ArgumentTypeError(f"device {text!r} requested but MPS is not available here")
    return dev


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``torch-ifd`` (exposed for the docs and tests)."""
    parser = _Parser(prog=PROG, description="Fast anisotropic filtering by Isotropic Filter Decomposition.")
    from ._version import __version__

    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    d = sub.add_parser(
        "denoise",
        help="edge-preserving anisotropic denoising of images",
        description=(
            "Denoise PNG/JPEG/TIFF images (8/16-bit, gray/RGB(A)): an IFD-steered pilot, a DCT Wiener refinement "
            "and a per-pixel SURE blend (torch_ifd.denoise). "
            "Keeps bit depth and alpha. Without INPUT: denoise a bundled image with synthetic noise and write "
            "a before/after figure."
        ),
    )
    d.add_argument("inputs", nargs="*", metavar="INPUT", help="image files and/or folders of images")
    d.add_argument("-o", "--output", metavar="OUT", help="output file (one input) or folder (several inputs / a folder)")
    d.add_argument("--strength", type=_strength, default=1.0,
                   help="multiplier of the noise level the denoiser assumes, in [0, 4]: higher removes more noise "
                        "and more fine detail, lower keeps both, 0 leaves the image unchanged (default 1)")
    d.add_argument("--noise", type=_positive_float, default=None, metavar="SIGMA",
                   help="noise standard deviation in [0, 1] units (default: estimated per image)")
    d.add_argument("--mask", metavar="MASK", help="gray image: filter only where it is bright (same size as inputs)")
    d.add_argument("--device", type=_device, default=None, help="torch device (default cpu)")
    d.add_argument("--overwrite", action="store_true", help="replace existing output files")
    d.add_argument("--demo-noise", type=_positive_float, default=0.1, metavar="SIGMA",
                   help="noise added to the bundled image when no INPUT is given (default 0.1)")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    d.set_defaults(run=_cmd_denoise)

    s = sub.add_parser(
        "shade",
        help="render a sphere lit by an environment map (spherical IFD)",
        description="Render a sphere with a BRDF lit by an equirectangular environment map (EXR/HDR), by spherical IFD.",
    )
    s.add_argument("envmap", metavar="ENVMAP",
                   help="equirectangular .exr/.hdr map (2:1), or a bundled map: city, courtyard, forest, interior, studio")
    s.add_argument("-o", "--output", metavar="OUT", required=True, help="output image (.png/.jpg 8-bit tone-mapped, .tif float)")
    s.add_argument("--brdf", choices=("ggx", "lambert", "phong"), default="ggx", help="BRDF model (default ggx)")
    s.add_argument("--alpha", type=_positive_float, default=0.3, help="GGX roughness alpha (default 0.3)")
    s.add_argument("--exponent", type=_positive_float, default=32.0, help="Phong exponent (default 32)")
    s.add_argument("--order", type=_positive_int, default=12, help="number of SH bands N (default 12)")
    s.add_argument("--lights", type=_nonnegative_int, default=256,
                   help="brightest texels shaded exactly as point lights, 0 = plain IFD (default 256)")
    s.add_argument("--size", type=_positive_int, default=256, help="output width and height in pixels (default 256)")
    s.add_argument("--exposure", type=float, default=0.0, help="exposure in stops for tone mapping (default 0)")
    s.add_argument("--device", type=_device, default=None, help="torch device (default cpu)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.set_defaults(run=_cmd_shade)
    return parser


# ------------------------------------------------------------------------------------------------
# file planning: never overwrite inputs, refuse existing outputs
# ------------------------------------------------------------------------------------------------


def _collect_inputs(items: Sequence[str]) -> List[Path]:
    from .io import SUPPORTED_EXTENSIONS, is_image_path

    files: List[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and is_image_path(q) and not q.name.startswith("."))
            if not found:
                raise CLIError(f"folder '{p}' holds no images ({', '.join(SUPPORTED_EXTENSIONS)})")
            files.extend(found)
        elif p.is_file():
            if not is_image_path(p):
                raise CLIError(f"'{p}' is not a supported image (expected {', '.join(SUPPORTED_EXTENSIONS)})")
            files.append(p)
        elif p.exists():
            raise CLIError(f"'{p}' is neither a file nor a folder")
        else:
            raise CLIError(f"no such file or folder: '{p}'")
    seen = set()
    unique = []
    for f in files:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique


def _plan_outputs(inputs: List[Path], output: Optional[str], several: bool, overwrite: bool) -> List[Tuple[Path, Path]]:
    from .io import is_image_path

    if output is None:
        raise CLIError("an output is required: -o OUT (a file for one input, a folder for several)")
    out = Path(output)
    if several or out.is_dir() or output.endswith(("/", os.sep)):
        if out.exists() and not out.is_dir():
            raise CLIError(f"output '{out}' must be a folder when denoising several images")
        pairs = [(i, out / i.name) for i in inputs]
    else:
        if not is_image_path(out):
            raise CLIError(f"output '{out}' must end in .png, .jpg, .jpeg, .tif or .tiff")
        pairs = [(inputs[0], out)]
    input_keys = {i.resolve() for i in inputs}
    targets = set()
    for src, dst in pairs:
        key = dst.resolve()
        if key in input_keys:
            raise CLIError(f"output '{dst}' would overwrite the input '{src}'; choose another output")
        if key in targets:
            raise CLIError(f"two inputs named '{src.name}' would both be written to '{dst}'")
        targets.add(key)
        if dst.exists() and not overwrite:
            raise CLIError(f"output '{dst}' exists; pass --overwrite to replace it")
        if dst.exists() and dst.is_dir():
            raise CLIError(f"output '{dst}' is a folder")
    return pairs


# ------------------------------------------------------------------------------------------------
# denoise
# ------------------------------------------------------------------------------------------------


def _smooth(image, args, mask=None):
    """The one call of the denoiser (``torch_ifd.denoise``), with the optional mask blend."""
    from .denoising import denoise

    out = denoise(image, sigma=args.noise, strength=args.strength)
    return out if mask is None else image + mask * (out - image)


def _load_mask(path: str, device):
    from .io import read_image

    try:
        m, info = read_image(path)
    except FileNotFoundError:
        raise CLIError(f"no such mask file: '{path}'") from None
    except ValueError as e:
        raise CLIError(f"--mask: {e}") from None
    if info.channels in (3, 4):
        m = (0.2126 * m[:, 0:1] + 0.7152 * m[:, 1:2] + 0.0722 * m[:, 2:3])
    else:
        m = m[:, :1]
    return m.to(device)


def _denoise_one(src: Path, dst: Path, args, mask, device) -> None:
    import torch

    from .io import read_image, write_image

    image, info = read_image(src)
    colour = image[:, : 3 if info.channels >= 3 else 1]
    m = None
    if mask is not None:
        if tuple(mask.shape[-2:]) != tuple(image.shape[-2:]):
            raise ValueError(
                f"mask is {mask.shape[-1]}x{mask.shape[-2]} but '{src}' is {image.shape[-1]}x{image.shape[-2]} (W x H)"
            )
        m = mask
    with torch.no_grad():
        out = _smooth(colour.to(device), args, mask=m).cpu()
    if info.channels in (2, 4):  # alpha is passed through untouched
        out = torch.cat([out, image[:, -1:]], dim=1)
    bits = info.bit_depth
    if dst.suffix.lower() in (".jpg", ".jpeg"):
        bits = 8
    elif dst.suffix.lower() == ".png" and bits == 32:
        bits = 16
    write_image(dst, out.clamp(0, 1) if bits != 32 else out, bit_depth=bits, overwrite=args.overwrite)


def _demo_image():
    """The bundled demo image: scikit-image's 'astronaut' (public domain, NASA), as (1, 3, H, W)."""
    import numpy as np
    import torch
    from skimage import data

    arr = data.astronaut().astype(np.float32) / 255.0
    return torch.from_numpy(arr.transpose(2, 0, 1).copy())[None]


def _cmd_denoise_demo(args) -> int:
    import torch

    from .io import write_image

    out = Path(args.output) if args.output else Path("torch_ifd_denoise_demo.png")
    from .io import is_image_path

    if not is_image_path(out) or out.suffix.lower() not in (".png", ".tif", ".tiff"):
        raise CLIError(f"demo output '{out}' must end in .png or .tif")
    if out.exists() and not args.overwrite:
        raise CLIError(f"output '{out}' exists; pass --overwrite to replace it")
    if not out.parent.is_dir():
        raise CLIError(f"output folder does not exist: '{out.parent}'")
    device = args.device or torch.device("cpu")
    clean = _demo_image()
    gen = torch.Generator().manual_seed(0)
    noisy = (clean + args.demo_noise * torch.randn(clean.shape, generator=gen)).clamp(0, 1)
    t0 = time.perf_counter()
    with torch.no_grad():
        den = _smooth(noisy.to(device), args).cpu().clamp(0, 1)
    elapsed = time.perf_counter() - t0
    psnr_in = _psnr(noisy, clean)
    psnr_out = _psnr(den, clean)
    gap = torch.ones(1, 3, clean.shape[-2], 8)
    figure = torch.cat([noisy, gap, den, gap, clean], dim=-1)
    write_image(out, figure, overwrite=args.overwrite)
    if not args.quiet:
        print(
            f"denoised the bundled 'astronaut' image ({clean.shape[-1]}x{clean.shape[-2]}) with noise sigma "
            f"{args.demo_noise:g}: PSNR {psnr_in:.2f} dB -> {psnr_out:.2f} dB in {elapsed:.2f} s"
        )
        print(f"wrote {out} (left: noisy, middle: denoised, right: clean)")
    return EXIT_OK


def _psnr(a, b) -> float:
    mse = float(((a - b) ** 2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-20))


def _cmd_denoise(args) -> int:
    import torch

    if not args.inputs:
        if args.mask:
            raise CLIError("--mask needs INPUT images")
        return _cmd_denoise_demo(args)
    inputs = _collect_inputs(args.inputs)
    several = len(inputs) > 1 or any(Path(i).is_dir() for i in args.inputs)
    pairs = _plan_outputs(inputs, args.output, several, args.overwrite)
    out_dir = pairs[0][1].parent
    if several and not out_dir.exists():
        out_dir.mkdir(parents=True)
    elif not out_dir.is_dir():
        raise CLIError(f"output folder does not exist: '{out_dir}'")
    device = args.device or torch.device("cpu")
    mask = _load_mask(args.mask, device) if args.mask else None
    show_bar = not args.quiet and len(pairs) > 1
    iterator = pairs
    if show_bar:
        from tqdm import tqdm

        iterator = tqdm(pairs, desc="denoise", unit="image", file=sys.stderr)
    failures = 0
    t0 = time.perf_counter()
    for src, dst in iterator:
        try:
            _denoise_one(src, dst, args, mask, device)
        except (ValueError, OSError) as e:
            failures += 1
            _print_error(f"{src}: {e}")
    if not args.quiet:
        done = len(pairs) - failures
        print(f"denoised {done} of {len(pairs)} image(s) in {time.perf_counter() - t0:.2f} s -> {out_dir if several else pairs[0][1]}")
    return EXIT_FAILED if failures else EXIT_OK


# ------------------------------------------------------------------------------------------------
# shade
# ------------------------------------------------------------------------------------------------


def _make_brdf(sphere, args):
    if args.brdf == "ggx":
        return sphere.GGX(alpha=args.alpha)
    if args.brdf == "lambert":
        return sphere.Lambert()
    return sphere.Phong(exponent=args.exponent)


def _cmd_shade(args) -> int:
    import torch

    try:
        from . import sphere
    except ImportError as e:  # pragma: no cover - the subpackage ships with torch_ifd
        raise CLIError(f"'shade' needs torch_ifd.sphere, which failed to import ({e})", code=EXIT_FAILED) from None
    env_path = Path(args.envmap)
    bundled = not env_path.exists() and args.envmap in sphere.bundled_envmap_names()
    if not bundled and not env_path.is_file():
        raise CLIError(
            f"no such environment map: '{env_path}' (give an .exr/.hdr file or one of the bundled maps: "
            f"{', '.join(sphere.bundled_envmap_names())})"
        )
    out = Path(args.output)
    from .io import is_image_path

    if not bundled and out.resolve() == env_path.resolve():
        raise CLIError(f"output '{out}' would overwrite the input environment map")
    if not is_image_path(out):
        raise CLIError(f"output '{out}' must end in .png, .jpg, .jpeg, .tif or .tiff")
    if out.exists() and not args.overwrite:
        raise CLIError(f"output '{out}' exists; pass --overwrite to replace it")
    if not out.parent.is_dir():
        raise CLIError(f"output folder does not exist: '{out.parent}'")
    device = args.device or torch.device("cpu")
    try:
        env = sphere.load_bundled_envmap(args.envmap) if bundled else sphere.read_envmap(env_path)
        sphere.check_envmap(env)
    except (ValueError, OSError, ImportError, TypeError) as e:
        raise CLIError(f"cannot read environment map '{env_path}': {e}", code=EXIT_FAILED) from None
    brdf = _make_brdf(sphere, args)
    t0 = time.perf_counter()
    with torch.no_grad():
        shader = sphere.SphericalIFD(brdf, order=args.order, lights=args.lights).to(device)
        shader.prefilter(env.to(device=device, dtype=torch.float32))
        g = sphere.sphere_gbuffer(args.size, eye=(0.0, -1.0, 0.0), dtype=torch.float32)
        inside = g["mask"].to(device)
        radiance = shader(g["normal"].to(device), g["view"].to(device), tangent=g["tangent"].to(device), mask=inside)
        radiance = (radiance * inside).cpu().float()
        inside = inside.cpu()
    elapsed = time.perf_counter() - t0
    from .io import write_image

    if out.suffix.lower() in (".tif", ".tiff"):
        write_image(out, radiance.clamp_min(0), bit_depth=32, overwrite=args.overwrite)
    else:
        ldr = ((radiance.clamp_min(0) * 2.0**args.exposure) ** (1 / 2.2)).clamp(0, 1)
        if out.suffix.lower() == ".png":  # transparent background around the sphere
            ldr = torch.cat([ldr, inside.float()], dim=1)
        write_image(out, ldr, bit_depth=8, overwrite=args.overwrite)
    print(f"rendered a {args.size}x{args.size} sphere ({args.brdf}, N={args.order}, {args.lights} lights) "
          f"in {elapsed:.2f} s -> {out}")
    return EXIT_OK


# ------------------------------------------------------------------------------------------------


def _print_error(message: str) -> None:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 processing failed, 2 usage error)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if getattr(args, "run", None) is None:
            parser.print_help()
            return EXIT_USAGE
        return args.run(args)
    except CLIError as e:
        _print_error(str(e))
        return e.code
    except SystemExit as e:  # --help / --version
        return int(e.code or 0)
    except KeyboardInterrupt:
        _print_error("interrupted")
        return 130
    except (ValueError, OSError) as e:
        _print_error(str(e))
        return EXIT_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
