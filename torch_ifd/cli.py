"""The ``torch-ifd`` command line (also ``python -m torch_ifd``).

Sub-commands
------------
``torch-ifd denoise [INPUT ...] [-o OUT]``
    Edge-preserving denoising of PNG, JPEG or TIFF photos (8/16-bit or float, gray/RGB(A)), one
    file, many files or folders (``--recursive`` for sub-folders) in one go. Without INPUT,
    denoises a bundled image with synthetic noise and writes a before/after figure.
``torch-ifd shade ENVMAP -o OUT [--normals NORMAL_MAP]``
    Renders a sphere lit by an environment map with a BRDF, by spherical IFD, or relights a
    normal map (with optional albedo and roughness images) seen straight on.

Safety rules: an input (images and ``--mask``) is never overwritten; every value is range-checked
and every output (existence, folder writable) is checked before any image is processed; outputs
are written atomically (temporary file + rename); an existing output is refused unless
``--overwrite``. Errors are one line on stderr naming the argument or file; a file that fails is
reported and the batch goes on. Exit status 0 = success, 1 = some image (or folder entry) failed
to process, 2 = bad command line or files, 128 + N on signal N (130 Ctrl-C, 143 SIGTERM, 129
SIGHUP: each unwinds like Ctrl-C, so no temporary file is left).

Under ``torchrun`` (``torchrun --nproc-per-node N -m torch_ifd denoise FOLDER -o OUT``), ``denoise``
splits its images across the processes, balanced by pixels x colour planes; rank 0 checks the files
first and prints the summary (see :mod:`torch_ifd.distributed`).

Start-up is fast (``--help`` and ``--version`` import neither torch nor numba): the heavy
modules are imported inside the commands.
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import stat
import sys
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Set, Tuple

PROG = "torch-ifd"
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: kept equal to torch_ifd.io.DEFAULT_MAX_PIXELS (a test checks it) without importing torch here
DEFAULT_MAX_PIXELS = 2**28
#: the largest --max-megapixels: a 10^6-megapixel image (one terapixel) is beyond any decoder here
MAX_MEGAPIXELS = 1e6
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")  # == torch_ifd.io.SUPPORTED_EXTENSIONS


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
# argument types: every range is checked while parsing, so a bad value is exit 2 before any work
# ------------------------------------------------------------------------------------------------


def _number(kind, low=None, high=None, low_open=False):
    """An argparse type: a finite ``kind`` (int/float) in ``[low, high]`` (``(low, high]`` if low_open)."""
    left = "(" if low_open else "["
    if low is not None and high is not None:
        wanted = f"{'an integer' if kind is int else 'a number'} in {left}{low:g}, {high:g}]"
    elif low is not None:
        wanted = f"{'an integer' if kind is int else 'a number'} {'>' if low_open else '>='} {low:g}"
    else:
        wanted = "a finite number"

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}") from None
        ok = math.isfinite(v)
        if ok and low is not None:
            ok = v > low if low_open else v >= low
        if ok and high is not None:
            ok = v <= high
        if not ok:
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}")
        return v

    parse.__name__ = "number"
    return parse


#: the exposure range of ``shade --exposure``: 2**100 takes a float32 radiance of 1e-30 to white
MAX_EXPOSURE_STOPS = 100.0


def _exposure(text: str):
    if text == "auto":
        return "auto"
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and abs(v) <= MAX_EXPOSURE_STOPS):
        raise argparse.ArgumentTypeError(f"expected 'auto' or a finite number of stops in [-{MAX_EXPOSURE_STOPS:g}, "
                                         f"{MAX_EXPOSURE_STOPS:g}], got {text!r}")
    return v


def _noise_mode(text: str):
    """``--noise``: 'auto', 'white' or a white standard deviation in (0, 0.5]."""
    if text in ("auto", "white"):
        return text
    try:
        return _number(float, 0.0, 0.5, low_open=True)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected 'auto', 'white' or a number in (0, 0.5], got {text!r}") from None


def _megapixels(text: str) -> float:
    """``--max-megapixels``: a number > 0 and at most :data:`MAX_MEGAPIXELS` (beyond, pixel counts overflow)."""
    v = _number(float, 0, low_open=True)(text)
    if v > MAX_MEGAPIXELS:
        raise argparse.ArgumentTypeError(f"expected a number > 0 and <= {MAX_MEGAPIXELS:g}, got {text!r}")
    return v


def _path(text: str) -> str:
    """An argparse type: a non-empty path (an empty one would mean the current folder)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a path, got an empty string")
    return text


def _device(text: str):
    import torch

    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"not a torch device: {text!r} (e.g. cpu, cuda, cuda:1)") from None
    if dev.type not in ("cpu", "cuda", "mps"):  # meta holds no data; xla, hpu ... are not supported here
        raise argparse.ArgumentTypeError(f"device {text!r} is not supported: use cpu, cuda, cuda:N or mps")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"device {text!r} requested but CUDA is not available here")
    if dev.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise argparse.ArgumentTypeError(f"device {text!r} requested but MPS is not available here")
    return dev


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``torch-ifd`` (exposed for the docs and tests)."""
    from ._version import __version__

    parser = _Parser(prog=PROG, description="Fast anisotropic filtering by Isotropic Filter Decomposition.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    d = sub.add_parser(
        "denoise",
        help="edge-preserving denoising of photos",
        description=(
            "Denoise PNG/JPEG/TIFF photos (torch_ifd.denoise: an IFD-steered pilot, a DCT Wiener refinement and "
            "a per-pixel SURE blend). Keeps bit depth, alpha, ICC profile, EXIF and DPI; applies the EXIF "
            "orientation (the output is upright, orientation 1); converts CMYK, palette and 1-bit images "
            "to RGB/RGB(A)/gray with a one-line note. Without INPUT: denoise a bundled image with synthetic "
            "noise and write a before/after figure."
        ),
    )
    d.add_argument("inputs", nargs="*", type=_path, metavar="INPUT", help="image files and/or folders of images")
    d.add_argument("-o", "--output", type=_path, metavar="OUT",
                   help="output file (one input file), or folder: several inputs, a folder input, or OUT ending in '/'")
    d.add_argument("-r", "--recursive", action="store_true",
                   help="also denoise images in sub-folders of folder inputs, keeping the tree under OUT")
    d.add_argument("--mask", type=_path, metavar="MASK", help="gray image: filter only where it is bright (same size as inputs)")
    d.add_argument("--max-megapixels", type=_megapixels,
                   default=DEFAULT_MAX_PIXELS / 1e6, metavar="MP",
                   help=f"refuse images whose header declares more pixels, in (0, {MAX_MEGAPIXELS:g}] "
                        f"(default {DEFAULT_MAX_PIXELS / 1e6:.0f})")
    # ---- denoiser options: passed on by _smooth() only (they follow the denoiser's own API) ----
    d.add_argument("--strength", type=_number(float, 0.0, 4.0), default=1.0,
                   help="multiplier of the noise level the denoiser assumes, in [0, 4]: larger removes more noise "
                        "and more fine detail, smaller keeps both, 0 leaves the image unchanged (default 1)")
    d.add_argument("--noise", type=_noise_mode, default="auto", metavar="{auto,white,SIGMA}",
                   help="the noise model: 'auto' estimates per image its level by brightness and its spectrum "
                        "(camera noise; default), 'white' one level per image, SIGMA in (0, 0.5] a given white "
                        "standard deviation (image values in [0, 1])")
    d.add_argument("--noise-profile", type=_path, metavar="FILE",
                   help="a saved noise model (--save-noise, or torch_ifd.NoiseModel.save) used for every image; "
                        "overrides --noise")
    d.add_argument("--print-noise", action="store_true",
                   help="print each image's noise model, one line per channel (std, by brightness, spectrum)")
    d.add_argument("--save-noise", type=_path, metavar="FILE",
                   help="save the noise model of the one INPUT image as JSON, for --noise-profile on other photos "
                        "of the same camera and ISO")
    d.add_argument("--demo-noise", type=_number(float, 0.0, 0.5, low_open=True), default=0.1, metavar="SIGMA",
                   help="noise in (0, 0.5] added to the bundled image when no INPUT is given (default 0.1)")
    # ---- end of denoiser options ----
    d.add_argument("--device", type=_device, default=None,
                   help="torch device (default cpu); under torchrun, 'cuda' is the GPU of each process's LOCAL_RANK")
    d.add_argument("--threads", type=_number(int, 1, 4096), default=None, metavar="N",
                   help="CPU threads per process in [1, 4096] (default: torch's, or under torchrun the machine's "
                        "cores divided by its processes)")
    d.add_argument("--overwrite", action="store_true", help="replace existing output files (never an input)")
    d.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar or summary (the bar is shown only when stderr is a terminal)")
    d.set_defaults(run=_cmd_denoise)

    s = sub.add_parser(
        "shade",
        help="render a sphere lit by an environment map (spherical IFD)",
        description=(
            "Render a sphere lit by an equirectangular environment map (EXR/HDR) by spherical IFD. The default "
            "material is a plastic: Lambert diffuse (--albedo) plus GGX specular (--alpha, --f0). PNG/JPEG are "
            "tone mapped (exposure, then gamma 2.2); TIFF keeps float radiance."
        ),
    )
    s.add_argument("envmap", type=_path, metavar="ENVMAP",
                   help="equirectangular .exr/.hdr map (2:1), or a bundled map: city, courtyard, forest, interior, studio")
    s.add_argument("-o", "--output", type=_path, metavar="OUT", required=True, help="output image (.png/.jpg 8-bit tone-mapped, .tif float)")
    s.add_argument("--brdf", choices=("plastic", "ggx", "lambert", "phong"), default="plastic",
                   help="material: plastic = lambert + ggx (default), ggx = specular only, lambert = diffuse only, phong")
    s.add_argument("--albedo", type=_number(float, 0.0, 1.0), default=None,
                   help="diffuse reflectance in [0, 1] of lambert and plastic (default 1 for lambert, 0.5 for plastic)")
    s.add_argument("--alpha", type=_number(float, 0.1, 1.0), default=0.3,
                   help="GGX roughness in [0.1, 1] (the tabulated range): larger = blurrier highlight (default 0.3)")
    s.add_argument("--f0", type=_number(float, 0.0, 1.0), default=0.04,
                   help="GGX reflectance at normal incidence in [0, 1]: 0.04 plastic/glass, ~1 metal (default 0.04)")
    s.add_argument("--exponent", type=_number(float, 1.0, 300.0), default=32.0,
                   help="Phong exponent in [1, 300] (the tabulated range): larger = sharper (default 32)")
    s.add_argument("--order", type=_number(int, 1, 32), default=12, help="number of SH bands N in [1, 32] (default 12)")
    s.add_argument("--lights", type=_number(int, 0, 65536), default=256,
                   help="brightest texels shaded exactly as point lights, in [0, 65536]; 0 = plain IFD (default 256)")
    s.add_argument("--residual-samples", type=_auto_or(_number(int, 0, 4096)), default="auto", metavar="{auto,S}",
                   help="directions per pixel that correct what the SH bands miss of a GGX lobe (grazing views, "
                        "fine map detail), an integer in [0, 4096] or auto: 96 for --alpha >= 0.3, more for sharper "
                        "lobes, 0 with --lights 0 (default auto); 0 turns it off")
    s.add_argument("--size", type=_number(int, 1, 8192), default=None,
                   help="output width and height of the sphere in [1, 8192] pixels (default 256)")
    s.add_argument("--normals", type=_path, metavar="NORMAL_MAP",
                   help="relight this tangent-space normal map (PNG/JPEG/TIFF, 8/16-bit or float) seen straight on, "
                        "instead of a sphere; the output has its size")
    s.add_argument("--normal-convention", choices=("opengl", "directx"), default="opengl",
                   help="green channel of --normals: opengl = +Y up (Blender, glTF; default), directx = +Y down (Unreal)")
    s.add_argument("--albedo-map", type=_path, metavar="IMAGE",
                   help="with --normals: diffuse colour image of the same size (8/16-bit sRGB, float TIFF linear)")
    s.add_argument("--roughness-map", type=_path, metavar="IMAGE",
                   help="with --normals: gray roughness image r in [0, 1] of the same size; GGX alpha = r**2, "
                        "raised to 0.1 where lower")
    s.add_argument("--exposure", type=_exposure, default="auto", metavar="STOPS",
                   help="tone-mapping exposure in stops (linear radiance x 2**STOPS before gamma 2.2); 'auto' (default) "
                        "maps the sphere's median luminance to mid-grey 0.18")
    s.add_argument("--device", type=_device, default=None, help="torch device (default cpu)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.set_defaults(run=_cmd_shade)
    return parser


# ------------------------------------------------------------------------------------------------
# file planning: never overwrite inputs, refuse existing outputs, check folders are writable
# ------------------------------------------------------------------------------------------------


def _is_image_path(path: Path) -> bool:
    return path.suffix.lower() in _IMAGE_EXTENSIONS


@dataclass
class _Scan:
    """What a walk of the input folders found besides images.

    ``skipped`` counts entries left out on purpose, by reason (one note); ``notes`` are one line
    each (link cycles, the output folder); ``problems`` name entries that should have been
    readable images or folders and are not (broken links, unreadable folders, devices): they are
    printed as errors and make the exit status 1, like an image that fails.
    """

    skipped: Dict[str, int] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)
    problems: List[str] = field(default_factory=list)
    visited: Set[Tuple[int, int]] = field(default_factory=set)  # (st_dev, st_ino) of every folder walked
    exclude: Optional[Tuple[int, int]] = None  # the output folder, when it already exists

    def skip(self, why: str) -> None:
        self.skipped[why] = self.skipped.get(why, 0) + 1


def _folder_key(st: os.stat_result) -> Tuple[int, int]:
    return st.st_dev, st.st_ino


def _link_problem(q: Path) -> Optional[str]:
    """Why the symbolic link ``q`` leads nowhere (dangling, a loop of links), or None."""
    try:
        q.stat()
    except OSError as e:
        target = os.readlink(q) if q.is_symlink() else "?"
        what = "a loop of links" if e.errno == errno.ELOOP else (e.strerror or str(e))
        return f"broken symbolic link '{q}' -> '{target}' ({what}); skipped"
    return None


def _scan_folder(root: Path, recursive: bool, scan: _Scan, ancestors: Tuple[Path, ...] = ()) -> List[Path]:
    """Images under ``root`` (sorted); what is not an image goes into ``scan``.

    Every folder is walked once, recognised by device and inode: a symbolic link back to a folder
    being walked (a cycle) or to one already walked is skipped with a note, so links cannot make
    the walk endless or exponential.
    """
    try:
        entries = sorted(root.iterdir())
    except OSError as e:
        scan.problems.append(f"cannot list folder '{root}': {e.strerror or e}; skipped")
        return []
    found: List[Path] = []
    for q in entries:
        if q.name.startswith("."):
            scan.skip("hidden")
            continue
        problem = _link_problem(q) if q.is_symlink() else None
        if problem is not None:
            scan.problems.append(problem)
            continue
        try:
            st = q.stat()
        except OSError as e:  # vanished, or unreadable metadata
            scan.problems.append(f"cannot read '{q}': {e.strerror or e}; skipped")
            continue
        if stat.S_ISDIR(st.st_mode):
            key = _folder_key(st)
            if key == scan.exclude:
                scan.notes.append(f"skipped '{q}': it is the output folder")
            elif not recursive:
                scan.skip("sub-folder (use --recursive)")
            elif key in scan.visited:
                cycle = next((a for a in ancestors + (root,) if _folder_key(a.stat()) == key), None)
                scan.notes.append(f"skipped '{q}': " + (f"a link back to '{cycle}' (a cycle)" if cycle is not None
                                                        else "a second path to a folder already walked"))
            else:
                scan.visited.add(key)
                found.extend(_scan_folder(q, recursive, scan, ancestors + (root,)))
        elif not _is_image_path(q):
            scan.skip("not a PNG/JPEG/TIFF")
        elif not stat.S_ISREG(st.st_mode):
            scan.problems.append(f"'{q}' is not a regular file ({_file_kind(st.st_mode)}); skipped")
        else:
            found.append(q)
    return found


def _file_kind(mode: int) -> str:
    for test, kind in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a regular file"


def _collect_inputs(items: Sequence[str], recursive: bool, output: Optional[str] = None
                    ) -> Tuple[List[Tuple[Path, Path]], _Scan]:
    """``(file, path relative to its output folder)`` for every input, and what the folder walk found.

    The output folder, when it exists inside an input folder, is left out of the walk.
    """
    files: List[Tuple[Path, Path]] = []
    scan = _Scan()
    if output:
        try:
            st = os.stat(output)
            scan.exclude = _folder_key(st) if stat.S_ISDIR(st.st_mode) else None
        except OSError:
            pass
    for item in items:
        p = Path(item)
        problem = _link_problem(p) if p.is_symlink() else None
        if problem is not None:
            raise CLIError(problem.replace("; skipped", ""))
        if p.is_dir():
            scan.visited.add(_folder_key(p.stat()))
            found = _scan_folder(p, recursive, scan)
            if not found:
                if scan.problems:  # nothing readable: say why, as a failure (exit 1)
                    raise CLIError(f"folder '{p}' holds no readable images: {scan.problems[-1]}", code=EXIT_FAILED)
                raise CLIError(f"folder '{p}' holds no images ({', '.join(_IMAGE_EXTENSIONS)})"
                               + ("" if recursive else "; use --recursive for sub-folders"))
            files.extend((f, f.relative_to(p)) for f in found)
        elif p.is_file():
            if not _is_image_path(p):
                raise CLIError(f"'{p}' is not a supported image (expected {', '.join(_IMAGE_EXTENSIONS)})")
            files.append((p, Path(p.name)))
        elif p.exists():
            raise CLIError(f"'{p}' is neither a file nor a folder")
        else:
            raise CLIError(f"no such file or folder: '{p}'")
    seen = set()
    unique = []
    for f, rel in files:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((f, rel))
    return unique, scan


def _plan_outputs(inputs: List[Tuple[Path, Path]], output: Optional[str], folder_mode: bool, overwrite: bool,
                  protected: Sequence[Path] = ()) -> List[Tuple[Path, Path]]:
    if output is None:
        raise CLIError("an output is required: -o OUT (a file for one input, a folder for several)")
    out = Path(output)
    if folder_mode or out.is_dir() or output.endswith(("/", os.sep)):
        if out.exists() and not out.is_dir():
            raise CLIError(f"-o '{out}' must be a folder when denoising several images or a folder")
        if not out.exists() and _is_image_path(out) and not output.endswith(("/", os.sep)):
            raise CLIError(f"-o '{out}' looks like an image file, but several images need an output folder "
                           f"(a name without an image extension, or end it with '/')")
        pairs = [(src, out / rel) for src, rel in inputs]
    else:
        if not _is_image_path(out):
            raise CLIError(f"-o '{out}' must end in .png, .jpg, .jpeg, .tif or .tiff (or in '/' to write into a folder)")
        pairs = [(inputs[0][0], out)]
    input_keys = {i.resolve(): i for i, _ in inputs}
    input_keys.update({Path(p).resolve(): Path(p) for p in protected})
    targets = set()
    for src, dst in pairs:
        key = dst.resolve()
        if key in input_keys:
            raise CLIError(f"output '{dst}' would overwrite the input '{input_keys[key]}'; choose another output")
        if key in targets:
            raise CLIError(f"two inputs named '{src.name}' would both be written to '{dst}'")
        targets.add(key)
        if dst.exists() and dst.is_dir():
            raise CLIError(f"output '{dst}' is a folder")
        if os.path.lexists(dst) and not overwrite:  # a symbolic link, even a dangling one, exists
            raise CLIError(f"output '{dst}' exists{' (a symbolic link)' if dst.is_symlink() else ''}; "
                           f"pass --overwrite to replace it")
    return pairs


def _prepare_folders(pairs: List[Tuple[Path, Path]], create: bool) -> None:
    """Create the output folders (folder mode) and prove each is writable, before any work.

    A probe file is created and removed in each folder: permission bits alone do not tell (root,
    read-only mounts, /proc). Folders created here are removed again when a check fails.
    """
    import tempfile

    from .io import signals_held

    created: List[Path] = []
    try:
        for folder in sorted({dst.parent for _, dst in pairs}):
            if not folder.is_dir():
                if not create:
                    raise CLIError(f"output folder does not exist: '{folder}' (for '{pairs[0][1]}')")
                missing = [p for p in [folder, *folder.parents] if not p.exists()]
                try:  # another run may create the same folders meanwhile: that is no error
                    folder.mkdir(parents=True, exist_ok=True)
                except OSError as e:
                    raise CLIError(f"cannot create output folder '{folder}': {e.strerror or e}") from None
                created.extend(reversed(missing))
            try:
                with signals_held():  # no signal between creating the probe and removing it
                    fd, probe = tempfile.mkstemp(prefix=".torch-ifd-probe.", dir=folder)
                    os.close(fd)
                    os.unlink(probe)
            except OSError as e:
                target = next(dst for _, dst in pairs if dst.parent == folder)
                raise CLIError(f"cannot write '{target}': output folder '{folder}' is not writable ({e.strerror or e})") from None
    except CLIError:
        for p in reversed(created):
            try:
                p.rmdir()
            except OSError:
                pass
        raise


@contextmanager
def _notes():
    """Print torch_ifd.io's conversion/metadata notices as one line each on stderr, as they come.

    The notices may come from the batch's reading and writing threads: the handler is installed
    (and removed) on the main thread, around the whole batch, and only called from the others.
    """
    from .io import ImageNotice, path_being_read

    with warnings.catch_warnings():
        warnings.simplefilter("always", ImageNotice)
        show_other = warnings.showwarning
        decoder_notes = set()

        def show(message, category, filename, lineno, file=None, line=None):
            reading = path_being_read()  # a decoder's (Pillow's) own warning, on the thread reading a file
            if issubclass(category, ImageNotice):
                print(f"{PROG}: note: {' '.join(str(message).split())}", file=sys.stderr)
            elif reading is not None and issubclass(category, UserWarning):
                text = f"{PROG}: note: {reading.name}: {' '.join(str(message).split())}"
                if (reading, text) not in decoder_notes:  # Pillow parses an EXIF block up to twice
                    decoder_notes.add((reading, text))
                    print(text, file=sys.stderr)
            else:
                show_other(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        yield


# ------------------------------------------------------------------------------------------------
# denoise
# ------------------------------------------------------------------------------------------------


def _noise_arguments(image, args, src: str = "") -> dict:
    """The noise arguments of :func:`torch_ifd.denoise` for ``image`` (``(1, C, H, W)``, float in
    [0, 1] or integer samples): ``--noise-profile``, a given ``--noise SIGMA``, or the mode; the model
    is estimated here (and passed on, so it is estimated once) so that a note can name the file and
    ``--print-noise`` / ``--save-noise`` can use it."""
    from .denoising import noise_models

    model = getattr(args, "noise_model", None)
    if model is not None and model.channels != image.shape[1]:
        raise ValueError(f"noise profile '{args.noise_profile}' describes {model.channels} channel(s), "
                         f"but {src or 'the image'} has {image.shape[1]}")
    if model is None and isinstance(args.noise, float):
        return {"sigma": args.noise}
    if model is None and args.noise == "white" and not (args.print_noise or args.save_noise):
        return {"noise": "white"}
    if model is None:  # estimated here, so that a fallback note names the file
        model = noise_models(image, noise=args.noise)[0]
    if model.method == "white" and model.note and args.noise == "auto":  # the estimate fell back
        print(f"{PROG}: note: {src or 'image'}: {model.note}", file=sys.stderr)
    if args.print_noise:
        for line in model.describe():
            print(f"{src or 'image'}: noise {line}")
    if args.save_noise:
        model.save(args.save_noise)
    return {"noise": model}


def _smooth(image, args, mask=None, src: str = ""):
    """THE call of the denoiser on a loaded (1, C, H, W) image in [0, 1]; every denoise path goes here."""
    from .denoising import denoise

    out = denoise(image, strength=args.strength, **_noise_arguments(image, args, src))
    return out if mask is None else image + mask * (out - image)


def _load_noise_profile(args) -> None:
    """Read ``--noise-profile`` into ``args.noise_model`` (None without one), before anything is planned."""
    from .noise import NoiseModel, NoiseProfileError

    args.noise_model = None
    if args.noise_profile is None:
        return
    if args.save_noise is not None:
        raise CLIError("--save-noise and --noise-profile exclude each other (the profile is not estimated)")
    try:
        args.noise_model = NoiseModel.load(args.noise_profile)
    except NoiseProfileError as e:
        raise CLIError(str(e)) from None


def _check_save_noise(args, pairs) -> None:
    """``--save-noise``: one input, a file name that is neither that input nor its output, not replaced
    without ``--overwrite``; ``pairs`` are the planned (input, output) pairs."""
    if args.save_noise is None:
        return
    if len(pairs) != 1:
        raise CLIError(f"--save-noise saves the model of one INPUT image, got {len(pairs)}")
    target = Path(args.save_noise).resolve()
    for role, path in zip(("input", "output"), pairs[0]):
        if target == Path(path).resolve():
            raise CLIError(f"--save-noise: '{args.save_noise}' is the {role} image")
    if not args.save_noise or Path(args.save_noise).is_dir():
        raise CLIError(f"--save-noise: expected a file name, got {args.save_noise!r}")
    if Path(args.save_noise).exists() and not args.overwrite:
        raise CLIError(f"--save-noise: '{args.save_noise}' exists; pass --overwrite to replace it")


def _max_pixels(args) -> int:
    return int(args.max_megapixels * 1e6)


def _load_mask(path: str, args, device):
    from .io import read_image

    try:
        with _notes():
            m, info = read_image(path, max_pixels=_max_pixels(args))
    except FileNotFoundError:
        raise CLIError(f"--mask: no such mask file: '{path}'") from None
    except ValueError as e:
        raise CLIError(f"--mask: {e}") from None
    if info.channels in (3, 4):
        m = (0.2126 * m[:, 0:1] + 0.7152 * m[:, 1:2] + 0.0722 * m[:, 2:3])
    else:
        m = m[:, :1]
    return m.to(device)


#: an image whose header declares more samples than this (pixels x colour planes) is not read
#: ahead of its turn, and waits for the previous output to be written: memory holds one big image
READ_AHEAD_SAMPLES = 48 * 2**20


def _output_bits(src: Path, dst: Path, info) -> int:
    """Sample depth written to ``dst``: the input's, where the format can store it."""
    ext = dst.suffix.lower()
    if ext in (".jpg", ".jpeg"):
        if info.channels in (2, 4):
            raise ValueError(f"'{src}' has an alpha channel, which JPEG '{dst}' cannot store; write .png or .tif")
        return 8
    return 16 if ext == ".png" and info.bit_depth == 32 else info.bit_depth


def _read_input(src: Path, args):
    from .io import read_image_array

    return read_image_array(src, max_pixels=_max_pixels(args))


def _denoise_array(src: Path, dst: Path, arr, info, args, mask, device):
    """Denoise the stored samples ``arr`` (H, W, C) into a new array of the output's sample type.

    Integer images go to :func:`torch_ifd.denoise` as integer tensors (views, no floating copy of
    the image: it converts tile by tile); alpha is copied. With ``--mask`` the image is blended in
    floating point.
    """
    import numpy as np
    import torch

    from .denoising import denoise, store_result
    from .io import SAMPLE_TYPES
    from .noise import integer_full_scale

    if mask is not None and tuple(mask.shape[-2:]) != tuple(arr.shape[:2]):
        raise ValueError(
            f"--mask is {mask.shape[-1]}x{mask.shape[-2]} but '{src}' is {arr.shape[1]}x{arr.shape[0]} (W x H)"
        )
    bits = _output_bits(src, dst, info)
    colour = 3 if info.channels >= 3 else 1
    if not arr.flags.writeable:  # torch.from_numpy warns on read-only arrays
        arr = arr.copy()
    out = np.empty(arr.shape, dtype=SAMPLE_TYPES[bits])
    samples, out_t = torch.from_numpy(arr), torch.from_numpy(out)
    in_top, out_top = integer_full_scale(samples, "image"), integer_full_scale(out_t, "out")  # None: float samples

    def as_float(t):
        return t.to(torch.float32) if in_top is None else t.to(torch.float32) / in_top

    if info.channels in (2, 4):  # alpha is passed through untouched (rescaled if the depth changes)
        if bits == info.bit_depth:
            out[..., -1] = arr[..., -1]
        else:
            store_result(out_t, (..., -1), as_float(samples[..., -1]), out_top)
    image = samples[..., :colour].permute(2, 0, 1)[None].to(device)
    target = out_t[..., :colour].permute(2, 0, 1)[None]
    result = target if device.type == "cpu" else torch.empty(target.shape, dtype=target.dtype, device=device)
    with torch.no_grad():
        if mask is None:
            denoise(image, strength=args.strength, out=result, **_noise_arguments(image, args, str(src)))
        else:
            store_result(result, (...,), _smooth(as_float(image), args, mask=mask, src=str(src)), out_top)
    if result is not target:
        target.copy_(result)
    return out


def _write_output(dst: Path, out, info, args) -> None:
    from .io import write_image_array

    dst.parent.mkdir(parents=True, exist_ok=True)  # --recursive sub-folders (the top one was checked)
    write_image_array(dst, out, overwrite=args.overwrite, info=info)


def _demo_image():
    """The bundled demo image: scikit-image's 'astronaut' (public domain, NASA), as (1, 3, H, W)."""
    import numpy as np
    import torch
    from skimage import data

    arr = data.astronaut().astype(np.float32) / 255.0
    return torch.from_numpy(arr.transpose(2, 0, 1).copy())[None]


def _cmd_denoise_demo(args) -> int:
    out = Path(args.output) if args.output else Path("torch_ifd_denoise_demo.png")
    if out.suffix.lower() not in (".png", ".tif", ".tiff"):
        raise CLIError(f"-o: demo output '{out}' must end in .png or .tif")
    if os.path.lexists(out) and not args.overwrite:
        raise CLIError(f"output '{out}' exists; pass --overwrite to replace it")
    _prepare_folders([(out, out)], create=False)
    import torch

    from .io import labelled_row, write_image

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
    figure = labelled_row([noisy, den, clean], [f"noisy, PSNR {psnr_in:.2f} dB", f"denoised, PSNR {psnr_out:.2f} dB", "clean"])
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


def _skipped_line(skipped: Dict[str, int]) -> str:
    total = sum(skipped.values())
    reasons = ", ".join(f"{n} {why}" for why, n in sorted(skipped.items()))
    return f"{PROG}: note: skipped {total} entr{'y' if total == 1 else 'ies'} in input folders: {reasons}"


def _plan_denoise(args) -> Tuple[List[Tuple[Path, Path]], bool, int]:
    """The ``(input, output)`` pairs of ``denoise INPUT ...``, whether OUT is a folder, and the number
    of unreadable folder entries (broken links, unreadable folders: each counts as a failed file),
    every check done.

    Creates the output folders (folder mode), prints the notes about skipped folder entries and
    one error line per unreadable entry. Raises :class:`CLIError` before any image is processed.
    """
    inputs, scan = _collect_inputs(args.inputs, args.recursive, args.output)
    folder_mode = len(inputs) > 1 or any(Path(i).is_dir() for i in args.inputs)
    if args.mask and not Path(args.mask).is_file():
        raise CLIError(f"--mask: no such mask file: '{args.mask}'")
    pairs = _plan_outputs(inputs, args.output, folder_mode, args.overwrite, protected=[args.mask] if args.mask else [])
    folder_mode = folder_mode or pairs[0][1] != Path(args.output)
    _prepare_folders(pairs, create=folder_mode)
    for note in scan.notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    if scan.skipped:
        print(_skipped_line(scan.skipped), file=sys.stderr)
    for problem in scan.problems:
        _print_error(problem)
    return pairs, folder_mode, len(scan.problems)


def _denoise_pairs(pairs: List[Tuple[Path, Path]], args, mask, device, who: str = "") -> List[Path]:
    """Denoise every pair, a failing file reported on one line (prefixed ``who``); returns the inputs that failed.

    The next image is read, and the last result written, in two helper threads while the current
    image is denoised (Pillow's and zlib's codecs release the GIL): on a folder of photos the
    files' decoding and encoding, about a fifth of the work, then overlap the filtering.
    """
    from concurrent.futures import ThreadPoolExecutor

    iterator = pairs
    if not args.quiet and len(pairs) > 1 and sys.stderr.isatty():  # no '\r' progress lines in logs
        from tqdm import tqdm

        iterator = tqdm(pairs, desc=f"denoise{' (' + who + ')' if who else ''}", unit="image", file=sys.stderr)
    failed: List[Path] = []

    def report(src: Path, e: Exception) -> None:  # one bad file must not end the batch: say so and go on
        failed.append(src)
        text = str(e)
        if str(src) not in text:
            text = f"'{src}': {type(e).__name__}: {text}"
        _print_error(f"{who + ': ' if who else ''}{text}; nothing written for it")

    def finish(pending) -> None:
        if pending is not None:
            try:
                pending[1].result()
            except Exception as e:
                report(pending[0], e)

    # header sizes first, on this thread alone: warnings filters are process-wide, and the
    # catch_warnings of a header read here would race the reading thread's notices
    small = [_header_cost(src) <= READ_AHEAD_SAMPLES for src, _ in pairs]
    with _notes(), ThreadPoolExecutor(1, thread_name_prefix="torch-ifd-read") as reader, \
            ThreadPoolExecutor(1, thread_name_prefix="torch-ifd-write") as writer:
        ahead = {}
        writing = None
        for i, (src, dst) in enumerate(iterator):
            if i + 1 < len(pairs) and small[i + 1]:
                ahead[i + 1] = reader.submit(_read_input, pairs[i + 1][0], args)
            try:
                if i in ahead:
                    arr, info = ahead.pop(i).result()
                else:  # a big image: the previous output leaves memory before it comes in
                    finish(writing)
                    writing = None
                    arr, info = _read_input(src, args)
                out = _denoise_array(src, dst, arr, info, args, mask, device)
            except Exception as e:
                report(src, e)
                continue
            finally:
                arr = None
            finish(writing)
            writing = (src, writer.submit(_write_output, dst, out, info, args))
            out = None
        finish(writing)
    return failed


def _summary_line(total: int, failed: int, seconds: float, where: Path, unreadable: int = 0) -> str:
    done = total - failed
    line = f"denoised {done} of {total} image(s) in {seconds:.2f} s"
    line += f" -> {where}" if done else "; nothing was written"
    if failed and done:
        line += f"; {failed} failed (see above), nothing written for them"
    if unreadable:
        line += f"; {unreadable} folder entr{'y' if unreadable == 1 else 'ies'} could not be read (see above)"
    return line


def _set_threads(args, world=None) -> None:
    """``--threads``, or under torchrun an even share of this machine's cores per process."""
    import torch

    from .distributed import threads_per_rank

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    elif world is not None:
        torch.set_num_threads(threads_per_rank(world.local_size))


def _cmd_denoise(args) -> int:
    from .distributed import torchrun_world

    try:
        world = torchrun_world()
    except ValueError as e:
        raise CLIError(str(e)) from None
    if world is not None and world.size > 1:
        return _cmd_denoise_ranks(args, world)
    _set_threads(args)
    if not args.inputs:
        if args.mask:
            raise CLIError("--mask needs INPUT images")
        _load_noise_profile(args)
        _check_save_noise(args, [(Path("<demo>"), Path(args.output or "torch_ifd_denoise_demo.png"))])
        return _cmd_denoise_demo(args)
    _load_noise_profile(args)
    pairs, folder_mode, unreadable = _plan_denoise(args)
    _check_save_noise(args, pairs)

    import torch

    device = args.device or torch.device("cpu")
    mask = _load_mask(args.mask, args, device) if args.mask else None
    t0 = time.perf_counter()
    failed = _denoise_pairs(pairs, args, mask, device)
    if not args.quiet:
        print(_summary_line(len(pairs), len(failed), time.perf_counter() - t0,
                            pairs[0][1].parent if folder_mode else pairs[0][1], unreadable))
    return EXIT_FAILED if failed or unreadable else EXIT_OK


def _header_cost(path: Path) -> int:
    """The work of denoising an image, from its header (no decoding): pixels x colour planes; 1 if unreadable.

    Colour images are denoised on 3 planes, gray on 1; alpha is copied, not denoised.
    """
    from .io import logged_by

    try:
        with warnings.catch_warnings(), logged_by("tifffile"):  # the read says it, once, naming the file
            warnings.simplefilter("ignore")  # e.g. Pillow's DecompressionBombWarning: read_image decides
            if path.suffix.lower() in (".tif", ".tiff"):
                import tifffile

                with tifffile.TiffFile(path) as tif:
                    page = tif.pages[0]
                    pixels, samples = int(page.imagewidth) * int(page.imagelength), int(page.samplesperpixel)
            else:
                from PIL import Image

                with Image.open(path) as im:
                    pixels, samples = im.width * im.height, len(im.getbands())
        return max(1, pixels * (3 if samples >= 3 else 1))
    except Exception:  # a file that cannot even be parsed fails fast on whichever rank reads it
        return 1


def _rank_device(device, world):
    """``--device`` of one rank: ``cuda`` without an index is GPU ``LOCAL_RANK`` (modulo the GPUs there are).

    Ranks may share a GPU: the command exchanges only Python objects, over gloo.
    """
    import torch

    if device is None:
        return torch.device("cpu")
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", world.local_rank % max(1, torch.cuda.device_count()))
    return device


def _cmd_denoise_ranks(args, world) -> int:
    """``denoise`` under torchrun: rank 0 checks and plans, every rank denoises its share, rank 0 reports.

    The shares are balanced by work, pixels x colour planes as the headers declare them
    (:func:`torch_ifd.distributed.split_by_cost`). Each rank writes its own outputs atomically, so a file that fails, or a rank
    that dies, loses nothing that others wrote. Rank 0 exits 1 when any file failed on any rank.
    """
    from . import distributed

    if not args.inputs:
        if world.rank != 0:
            return EXIT_OK
        _set_threads(args, world)
        if args.mask:
            raise CLIError("--mask needs INPUT images")
        _load_noise_profile(args)
        _check_save_noise(args, [(Path("<demo>"), Path(args.output or "torch_ifd_denoise_demo.png"))])
        return _cmd_denoise_demo(args)  # one image: rank 0 alone
    _set_threads(args, world)
    device = _rank_device(args.device, world)
    with distributed.process_group(world, device):
        plan = (None, None, None, None, 0)
        mask = None
        if world.rank == 0:  # one rank checks the file system, so ranks do not race each other's outputs
            try:
                _load_noise_profile(args)
                pairs, folder_mode, unreadable = _plan_denoise(args)
                _check_save_noise(args, pairs)
                mask = _load_mask(args.mask, args, device) if args.mask else None
                plan = (pairs, folder_mode, [_header_cost(src) for src, _ in pairs], None, unreadable)
            except CLIError as e:
                plan = (None, None, None, (str(e), e.code), 0)
            except (ValueError, OSError) as e:  # as main() reports them, but the other ranks must hear of it
                plan = (None, None, None, (str(e), EXIT_FAILED), 0)
        pairs, folder_mode, costs, error, unreadable = distributed.broadcast_object(plan)
        if error is not None:  # rank 0 alone carries the status (see below), so it is never cut short
            if world.rank == 0:
                raise CLIError(*error)
            return EXIT_OK
        if world.rank != 0:
            _load_noise_profile(args)  # rank 0 checked the options
            if args.mask:
                mask = _load_mask(args.mask, args, device)
        t0 = time.perf_counter()
        mine = [pairs[i] for i in distributed.split_by_cost(costs, world.size)[world.rank]]
        failed = _denoise_pairs(mine, args, mask, device, who=f"rank {world.rank}")
        report = (len(mine), len(failed), time.perf_counter() - t0)
        reports = distributed.gather_objects(report)
        seconds = time.perf_counter() - t0
    if world.rank != 0:
        # rank 0 alone carries the status: a rank exiting non-zero first would make torchrun stop
        # the others (SIGTERM), rank 0 perhaps before its summary is out
        return EXIT_OK
    n_failed = sum(r[1] for r in reports)
    if not args.quiet:
        line = _summary_line(len(pairs), n_failed, seconds, pairs[0][1].parent if folder_mode else pairs[0][1],
                             unreadable)
        shares = " + ".join(str(r[0]) for r in reports)
        busy = " + ".join(f"{r[2]:.2f}" for r in reports)
        print(f"{line} ({world.size} processes: {shares} images, busy {busy} s)")
    return EXIT_FAILED if n_failed or unreadable else EXIT_OK


# ------------------------------------------------------------------------------------------------
# shade
# ------------------------------------------------------------------------------------------------


def _auto_or(parse):
    """An argparse type: the word ``auto`` or what ``parse`` accepts."""

    def parse_or_auto(text: str):
        if text == "auto":
            return text
        try:
            return parse(text)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"{e} or 'auto'") from None

    return parse_or_auto


def _make_brdf(sphere, args):
    if args.brdf == "ggx":
        return sphere.GGX(alpha=args.alpha, f0=args.f0)
    if args.brdf == "lambert":
        return sphere.Lambert(albedo=1.0 if args.albedo is None else args.albedo)
    if args.brdf == "plastic":
        return sphere.SumBRDF(sphere.GGX(alpha=args.alpha, f0=args.f0),
                              sphere.Lambert(albedo=0.5 if args.albedo is None else args.albedo))
    return sphere.Phong(exponent=args.exponent)


def _auto_exposure(radiance, inside) -> float:
    """Stops that map the median luminance of the pixels inside the sphere to mid-grey 0.18."""
    lum = 0.2126 * radiance[:, 0] + 0.7152 * radiance[:, 1] + 0.0722 * radiance[:, 2]
    values = lum[inside[:, 0] > 0.5]
    median = float(values.median()) if values.numel() else 0.0
    return math.log2(0.18 / median) if median > 0 else 0.0


def _cmd_shade(args) -> int:
    from .sphere.envmap import bundled_envmap_names

    _check_normal_options(args)

    names = bundled_envmap_names()
    env_path = Path(args.envmap)
    bundled = not env_path.exists() and args.envmap in names
    if not bundled and not env_path.is_file():
        raise CLIError(
            f"no such environment map: '{env_path}' (give an .exr/.hdr file or one of the bundled maps: {', '.join(names)})"
        )
    out = Path(args.output)
    if not bundled and out.resolve() == env_path.resolve():
        raise CLIError(f"output '{out}' would overwrite the input environment map")
    if not _is_image_path(out):
        raise CLIError(f"-o '{out}' must end in .png, .jpg, .jpeg, .tif or .tiff")
    for flag, image in _normal_inputs(args):
        if out.resolve() == Path(image).resolve():
            raise CLIError(f"output '{out}' would overwrite the input {flag} '{image}'; choose another output")
    if os.path.lexists(out) and not args.overwrite:
        raise CLIError(f"output '{out}' exists; pass --overwrite to replace it")
    _prepare_folders([(env_path, out)], create=False)

    import torch

    from . import sphere

    device = args.device or torch.device("cpu")
    if args.residual_samples not in ("auto", 0) and args.brdf not in ("ggx", "plastic"):
        raise CLIError(f"--residual-samples {args.residual_samples} needs a GGX lobe (--brdf ggx or plastic), got "
                       f"--brdf {args.brdf}; leave it at auto or 0")
    maps = _load_normal_maps(args) if args.normals else None  # sizes checked before the map is read
    try:
        with _notes():
            env = sphere.load_bundled_envmap(args.envmap) if bundled else sphere.read_envmap(env_path)
        sphere.check_envmap(env)
    except (ValueError, OSError, ImportError, TypeError) as e:
        raise CLIError(f"cannot read environment map '{env_path}': {e}", code=EXIT_FAILED) from None
    if maps is not None:
        return _relight_normal_map(args, env, maps, out, device)
    args.size = 256 if args.size is None else args.size
    brdf = _make_brdf(sphere, args)
    t0 = time.perf_counter()
    with torch.no_grad():
        shader = sphere.SphericalIFD(brdf, order=args.order, lights=args.lights,
                                     residual_samples=args.residual_samples).to(device)
        shader.prefilter(env.to(device=device, dtype=torch.float32))
        g = sphere.sphere_gbuffer(args.size, eye=(0.0, -1.0, 0.0), dtype=torch.float32)
        inside = g["mask"].to(device)
        radiance = shader(g["normal"].to(device), g["view"].to(device), tangent=g["tangent"].to(device), mask=inside)
        radiance = (radiance * inside).cpu().float().clamp_min(0)
        inside = inside.cpu()
    elapsed = time.perf_counter() - t0
    from .io import write_image

    stops = None
    if out.suffix.lower() in (".tif", ".tiff"):
        write_image(out, radiance, bit_depth=32, overwrite=args.overwrite)
    else:
        stops = _auto_exposure(radiance, inside) if args.exposure == "auto" else args.exposure
        ldr = ((radiance * 2.0**stops) ** (1 / 2.2)).clamp(0, 1)
        if out.suffix.lower() == ".png":  # transparent background around the sphere
            ldr = torch.cat([ldr, inside.float()], dim=1)
        write_image(out, ldr, bit_depth=8, overwrite=args.overwrite)
    exposure = "" if stops is None else f", exposure {stops:+.2f} stops"
    print(f"rendered a {args.size}x{args.size} sphere ({args.brdf}, N={args.order}, {args.lights} lights{exposure}) "
          f"in {elapsed:.2f} s -> {out}")
    return EXIT_OK


def _normal_inputs(args) -> List[Tuple[str, str]]:
    return [(f, v) for f, v in (("--normals", args.normals), ("--albedo-map", args.albedo_map),
                                ("--roughness-map", args.roughness_map)) if v]


def _check_normal_options(args) -> None:
    """Option combinations of ``shade --normals``, refused before any file is read (exit 2)."""
    if not args.normals:
        for flag, value in (("--albedo-map", args.albedo_map), ("--roughness-map", args.roughness_map)):
            if value:
                raise CLIError(f"{flag} needs --normals (the maps texture a relit normal map, not the sphere)")
        return
    if args.size is not None:
        raise CLIError("--size does not apply with --normals: the output has the normal map's size")
    if args.roughness_map and args.brdf not in ("ggx", "plastic"):
        raise CLIError(f"--roughness-map needs a GGX material (--brdf ggx or plastic), got --brdf {args.brdf}")
    for flag, image in _normal_inputs(args):
        if not Path(image).is_file():
            raise CLIError(f"{flag}: no such image file: '{image}'")
        if not _is_image_path(Path(image)):
            raise CLIError(f"{flag}: '{image}' is not a supported image (expected {', '.join(_IMAGE_EXTENSIONS)})")


def _load_normal_maps(args) -> Dict[str, object]:
    """Decoded ``--normals`` (unit tangent normals), ``--albedo-map`` (linear) and ``--roughness-map`` (alpha)."""
    import torch

    from .io import read_image
    from .sphere.gbuffer import decode_normal_map

    loaded = {}
    for flag, image in _normal_inputs(args):
        try:
            with _notes():
                loaded[flag] = read_image(image, dtype=torch.float64)
        except ValueError as e:
            raise CLIError(f"{flag}: {e}", code=EXIT_FAILED) from None
    normal_img, normal_info = loaded["--normals"]
    H, W = normal_img.shape[-2:]
    for flag, (img, _) in loaded.items():
        if tuple(img.shape[-2:]) != (H, W):
            raise CLIError(f"{flag} '{getattr(args, flag[2:].replace('-', '_'))}' is {img.shape[-1]}x{img.shape[-2]} "
                           f"but --normals '{args.normals}' is {W}x{H} (W x H): give images of the same size")
    try:
        normals = decode_normal_map(normal_img, args.normal_convention, name=f"--normals '{args.normals}'")
    except ValueError as e:
        raise CLIError(str(e)) from None
    if normal_info.channels == 4:
        print(f"{PROG}: note: --normals '{args.normals}': alpha channel ignored", file=sys.stderr)
    maps = {"normals": normals, "info": normal_info, "albedo": None, "alpha": None}
    if "--albedo-map" in loaded:
        img, info = loaded["--albedo-map"]
        colour = img[:, :3] if info.channels >= 3 else img[:, :1].expand(-1, 3, -1, -1)
        if info.bit_depth != 32:  # 8/16-bit colour textures are sRGB-encoded
            colour = torch.where(colour <= 0.04045, colour / 12.92, ((colour + 0.055) / 1.055) ** 2.4)
        if bool((colour < 0).any()):
            raise CLIError(f"--albedo-map '{args.albedo_map}' has negative values (albedo must be >= 0)")
        maps["albedo"] = colour
    if "--roughness-map" in loaded:
        img, info = loaded["--roughness-map"]
        if info.channels >= 3 and not bool((img[:, :3] == img[:, :1]).all()):
            raise CLIError(f"--roughness-map '{args.roughness_map}' must be gray (its R, G and B differ)")
        rough = img[:, :1]
        if bool((rough < 0).any()) or bool((rough > 1).any()):
            raise CLIError(f"--roughness-map '{args.roughness_map}' must hold values in [0, 1], got "
                           f"[{float(rough.min()):.3g}, {float(rough.max()):.3g}]")
        maps["alpha"] = (rough * rough).clamp(0.1, 1.0)  # the tabulated GGX range starts at 0.1
    return maps


def _relight_normal_map(args, env, maps, out: Path, device) -> int:
    """``shade --normals``: a material preview of the normal map (and maps) under ``env``, seen straight on."""
    import torch

    from . import sphere
    from ._version import __version__
    from .io import ImageInfo, write_image

    g = sphere.normal_map_gbuffer(maps["normals"].to(torch.float32), eye=(0.0, -1.0, 0.0))
    normal, view, tangent, inside = (g[k].to(device) for k in ("normal", "view", "tangent", "mask"))
    albedo = None if maps["albedo"] is None else maps["albedo"].to(device=device, dtype=torch.float32)
    alpha = maps["alpha"]
    t0 = time.perf_counter()

    def shade(brdf, params=None, **options):
        shader = sphere.SphericalIFD(brdf, order=args.order, lights=args.lights, **options).to(device)
        shader.prefilter(env.to(device=device, dtype=torch.float32))
        return shader(normal, view, tangent=tangent, params=params, mask=inside)

    with torch.no_grad():
        diffuse_albedo = 1.0 if args.brdf == "lambert" else 0.5
        diffuse_albedo = diffuse_albedo if args.albedo is None else args.albedo
        if args.brdf in ("ggx", "plastic"):
            if alpha is None:
                specular = shade(sphere.GGX(alpha=args.alpha, f0=args.f0), residual_samples=args.residual_samples)
            else:
                lo, hi = float(alpha.min()), float(alpha.max())
                if hi - lo < 1e-6 * hi:  # a constant map: one alpha, no parameter table
                    specular = shade(sphere.GGX(alpha=lo, f0=args.f0), residual_samples=args.residual_samples)
                else:  # tabulate only the range the map uses, about one node per 15% of alpha
                    nodes = min(16, max(2, math.ceil(math.log(hi / lo) / math.log(1.15)) + 1))
                    specular = shade(sphere.GGX(alpha=math.sqrt(lo * hi), f0=args.f0),
                                     params={"alpha": alpha.to(device=device, dtype=torch.float32)},
                                     param_range=(lo, hi), param_samples=nodes,
                                     residual_samples=args.residual_samples)
            if args.brdf == "plastic":
                diffuse = shade(sphere.Lambert(albedo=1.0))
                radiance = specular + diffuse * (diffuse_albedo if albedo is None else albedo)
            else:  # a metal: the albedo image tints its reflection
                radiance = specular if albedo is None else specular * albedo
        else:
            brdf = sphere.Lambert(albedo=1.0) if args.brdf == "lambert" else sphere.Phong(exponent=args.exponent)
            scale = (diffuse_albedo if args.brdf == "lambert" else 1.0) if albedo is None else albedo
            radiance = shade(brdf) * scale
        radiance = (radiance * inside).cpu().float().clamp_min(0)
        inside = inside.cpu()
    elapsed = time.perf_counter() - t0
    H, W = radiance.shape[-2:]
    what = ", ".join([args.brdf, f"{args.normal_convention} normals"] + (["albedo map"] if albedo is not None else [])
                     + (["roughness map"] if alpha is not None else []))
    ext = out.suffix.lower()
    # the preview keeps the normal map's resolution (DPI) and says in PNG text how it was made
    text = (("Software", f"{PROG} {__version__}"),
            ("Description", f"{PROG} shade {args.envmap} --normals {args.normals}: {what}, N={args.order}"))
    info = ImageInfo(bit_depth=8, channels=3, format="png", dpi=maps["info"].dpi, text=text if ext == ".png" else ())
    stops = None
    if ext in (".tif", ".tiff"):
        write_image(out, radiance, bit_depth=32, overwrite=args.overwrite, info=info)
    else:
        stops = _auto_exposure(radiance, inside) if args.exposure == "auto" else args.exposure
        ldr = ((radiance * 2.0**stops) ** (1 / 2.2)).clamp(0, 1)
        write_image(out, ldr, bit_depth=8, overwrite=args.overwrite, info=info)
    exposure = "" if stops is None else f", exposure {stops:+.2f} stops"
    print(f"relit a {W}x{H} normal map ({what}, N={args.order}, {args.lights} lights{exposure}) in {elapsed:.2f} s -> {out}")
    return EXIT_OK


# ------------------------------------------------------------------------------------------------


def _print_error(message: str) -> None:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)


def _sleeping_threads() -> None:
    """Idle OpenMP threads (torch's and numba's) sleep instead of spinning, unless the user chose.

    By default GNU OpenMP threads spin at every barrier. When the cores are shared with other
    processes, a spinning thread takes the time slice a working one needs: beside other load two
    threads took 6.2 s for a photo where one took 3.8 s, and with ``OMP_WAIT_POLICY=PASSIVE`` both
    took 3.1 s. Only effective before torch is imported, which the command does lazily.
    """
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like SIGINT's ``KeyboardInterrupt``."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: signals that end a run as Ctrl-C does; the default action of SIGTERM and SIGHUP kills the process
#: at once, leaving the temporary file of an image being written in the output folder
_TERMINATING = ("SIGTERM", "SIGHUP")


@contextmanager
def _signals_interrupt():
    """Turn SIGTERM and SIGHUP into :class:`Terminated` for the duration of a run, then restore them.

    The exception unwinds like ``KeyboardInterrupt``: the atomic writes remove their temporary
    files and the writing thread finishes (or cleans up) the image it holds before the exit.
    Handlers set by an embedding program (anything but the default) are left alone.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_terminated(signum, frame):
        raise Terminated(signum)

    saved = {}
    for name in _TERMINATING:
        signum = getattr(signal, name, None)
        if signum is not None and signal.getsignal(signum) == signal.SIG_DFL:
            saved[signum] = signal.signal(signum, raise_terminated)
    try:
        yield
    finally:
        for signum, handler in saved.items():
            signal.signal(signum, handler)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 processing failed, 2 usage error,
    130 Ctrl-C, 128 + the signal's number for SIGTERM (143) and SIGHUP (129))."""
    _sleeping_threads()
    parser = build_parser()
    try:
        with _signals_interrupt():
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
    except Terminated as e:
        import signal

        _print_error(f"terminated ({signal.Signals(e.signum).name})")
        return 128 + e.signum
    except KeyboardInterrupt:
        _print_error("interrupted")
        return 130
    except (ValueError, OSError) as e:
        _print_error(str(e))
        return EXIT_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
