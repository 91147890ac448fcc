"""``torch-ifd denoise``: the options, the noise model of each image, and the batch pipeline (the
next image read and the last result written in two helper threads while the current one is
denoised). Under torchrun the images are shared out by :mod:`torch_ifd.cli.denoise_ranks`.
"""
from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import List, Tuple

from ._common import (DEFAULT_MAX_PIXELS, EXIT_FAILED, EXIT_OK, MAX_MEGAPIXELS, PROG, CLIError, compile_progress,
                      megapixels,
                      noise_mode, nonempty_path, notes, number, pixel_limit, print_error, torch_device)
from .files import collect_inputs, header_cost, plan_outputs, prepare_folders, skipped_line

__all__ = ["add_parser", "run_denoise", "run_demo", "load_noise_profile", "check_save_noise", "plan_denoise",
           "load_mask", "denoise_pairs", "summary_line", "set_threads"]


def add_parser(sub) -> None:
    """Add the ``denoise`` sub-command to the sub-parsers ``sub``."""
    d = sub.add_parser(
        "denoise",
        help="edge-preserving denoising of photos",
        description=(
            "Denoise PNG/JPEG/TIFF photos (torch_ifd.denoise: each image's noise estimated by brightness and "
            "frequency, then sliding-DCT hard thresholding and an empirical Wiener step on three scales). Keeps bit depth, alpha, ICC profile, EXIF and DPI; applies the EXIF "
            "orientation (the output is upright, orientation 1); converts CMYK, palette and 1-bit images "
            "to RGB/RGB(A)/gray with a one-line note. Without INPUT: denoise a bundled image with synthetic "
            "noise and write a before/after figure."
        ),
    )
    d.add_argument("inputs", nargs="*", type=nonempty_path, metavar="INPUT", help="image files and/or folders of images")
    d.add_argument("-o", "--output", type=nonempty_path, metavar="OUT",
                   help="output file (one input file), or folder: several inputs, a folder input, or OUT ending in '/'")
    d.add_argument("-r", "--recursive", action="store_true",
                   help="also denoise images in sub-folders of folder inputs, keeping the tree under OUT")
    d.add_argument("--mask", type=nonempty_path, metavar="MASK", help="gray image: filter only where it is bright (same size as inputs)")
    d.add_argument("--max-megapixels", type=megapixels,
                   default=DEFAULT_MAX_PIXELS / 1e6, metavar="MP",
                   help=f"refuse images whose header declares more pixels, in (0, {MAX_MEGAPIXELS:g}] "
                        f"(default {DEFAULT_MAX_PIXELS / 1e6:.0f})")
    # ---- denoiser options: passed on by _smooth() only (they follow the denoiser's own API) ----
    d.add_argument("--strength", type=number(float, 0.0, 4.0), default=1.0,
                   help="multiplier of the noise level the denoiser assumes, in [0, 4]: larger removes more noise "
                        "and more fine detail, smaller keeps both, 0 leaves the image unchanged (default 1)")
    d.add_argument("--noise", type=noise_mode, default="auto", metavar="{auto,white,SIGMA}",
                   help="the noise model: 'auto' estimates per image its level by brightness and its spectrum "
                        "(camera noise; default), 'white' one level per image, SIGMA in (0, 0.5] a given white "
                        "standard deviation (image values in [0, 1])")
    d.add_argument("--noise-profile", type=nonempty_path, metavar="FILE",
                   help="a saved noise model (--save-noise, or torch_ifd.NoiseModel.save) used for every image; "
                        "overrides --noise")
    d.add_argument("--print-noise", action="store_true",
                   help="print each image's noise model, one line per channel (std, by brightness, spectrum)")
    d.add_argument("--save-noise", type=nonempty_path, metavar="FILE",
                   help="save the noise model of the one INPUT image as JSON, for --noise-profile on other photos "
                        "of the same camera and ISO")
    d.add_argument("--demo-noise", type=number(float, 0.0, 0.5, low_open=True), default=0.1, metavar="SIGMA",
                   help="noise in (0, 0.5] added to the bundled image when no INPUT is given (default 0.1)")
    # ---- end of denoiser options ----
    d.add_argument("--device", type=torch_device, default=None,
                   help="torch device (default cpu); under torchrun, 'cuda' is the GPU of each process's LOCAL_RANK")
    d.add_argument("--threads", type=number(int, 1, 4096), default=None, metavar="N",
                   help="CPU threads per process in [1, 4096] (default: torch's, or under torchrun the machine's "
                        "cores divided by its processes)")
    d.add_argument("--overwrite", action="store_true", help="replace existing output files (never an input)")
    d.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar or summary (the bar is shown only when stderr is a terminal)")
    d.set_defaults(run=run_denoise)


def _noise_arguments(image, args, src: str = "") -> dict:
    """The noise arguments of :func:`torch_ifd.denoise` for ``image`` (``(1, C, H, W)``, float in
    [0, 1] or integer samples): ``--noise-profile``, a given ``--noise SIGMA``, or the mode; the model
    is estimated here (and passed on, so it is estimated once) so that a note can name the file and
    ``--print-noise`` / ``--save-noise`` can use it."""
    from ..denoising import noise_models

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
    from ..denoising import denoise

    out = denoise(image, strength=args.strength, **_noise_arguments(image, args, src))
    return out if mask is None else image + mask * (out - image)


def load_noise_profile(args) -> None:
    """Read ``--noise-profile`` into ``args.noise_model`` (None without one), before anything is planned."""
    from ..noise import NoiseModel, NoiseProfileError

    args.noise_model = None
    if args.noise_profile is None:
        return
    if args.save_noise is not None:
        raise CLIError("--save-noise and --noise-profile exclude each other (the profile is not estimated)")
    try:
        args.noise_model = NoiseModel.load(args.noise_profile)
    except NoiseProfileError as e:
        raise CLIError(str(e)) from None


def check_save_noise(args, pairs) -> None:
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


def load_mask(path: str, args, device):
    from ..io import read_image

    try:
        with notes():
            m, info = read_image(path, max_pixels=pixel_limit(args))
    except FileNotFoundError:
        raise CLIError(f"--mask: no such mask file: '{path}'") from None
    except ValueError as e:
        raise CLIError(f"--mask: {e}") from None
    if info.channels in (3, 4):
        from ..tonemap import REC709_LUMA

        r, g, b = REC709_LUMA
        m = r * m[:, 0:1] + g * m[:, 1:2] + b * m[:, 2:3]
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
    from ..io import read_image_array

    return read_image_array(src, max_pixels=pixel_limit(args))


def _denoise_array(src: Path, dst: Path, arr, info, args, mask, device):
    """Denoise the stored samples ``arr`` (H, W, C) into a new array of the output's sample type.

    Integer images go to :func:`torch_ifd.denoise` as integer tensors (views, no floating copy of
    the image: it converts tile by tile); alpha is copied. With ``--mask`` the image is blended in
    floating point.
    """
    import numpy as np
    import torch

    from ..denoising import denoise, store_result
    from ..io import SAMPLE_TYPES
    from ..noise import integer_full_scale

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
    from ..io import write_image_array

    dst.parent.mkdir(parents=True, exist_ok=True)  # --recursive sub-folders (the top one was checked)
    write_image_array(dst, out, overwrite=args.overwrite, info=info)


def _demo_image():
    """The bundled demo image: scikit-image's 'astronaut' (public domain, NASA), as (1, 3, H, W)."""
    import numpy as np
    import torch
    from skimage import data

    arr = data.astronaut().astype(np.float32) / 255.0
    return torch.from_numpy(arr.transpose(2, 0, 1).copy())[None]


def run_demo(args) -> int:
    out = Path(args.output) if args.output else Path("torch_ifd_denoise_demo.png")
    if out.suffix.lower() not in (".png", ".tif", ".tiff"):
        raise CLIError(f"-o: demo output '{out}' must end in .png or .tif")
    if os.path.lexists(out) and not args.overwrite:
        raise CLIError(f"output '{out}' exists; pass --overwrite to replace it")
    prepare_folders([(out, out)], create=False)
    with compile_progress("denoising", args.device, args.quiet):
        return _demo(args, out)


def _demo(args, out: Path) -> int:
    import torch

    from ..io import labelled_row, write_image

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


def plan_denoise(args) -> Tuple[List[Tuple[Path, Path]], bool, int]:
    """The ``(input, output)`` pairs of ``denoise INPUT ...``, whether OUT is a folder, and the number
    of unreadable folder entries (broken links, unreadable folders: each counts as a failed file),
    every check done.

    Creates the output folders (folder mode), prints the notes about skipped folder entries and
    one error line per unreadable entry. Raises :class:`CLIError` before any image is processed.
    """
    inputs, scan = collect_inputs(args.inputs, args.recursive, args.output)
    folder_mode = len(inputs) > 1 or any(Path(i).is_dir() for i in args.inputs)
    if args.mask and not Path(args.mask).is_file():
        raise CLIError(f"--mask: no such mask file: '{args.mask}'")
    pairs = plan_outputs(inputs, args.output, folder_mode, args.overwrite, protected=[args.mask] if args.mask else [])
    folder_mode = folder_mode or pairs[0][1] != Path(args.output)
    prepare_folders(pairs, create=folder_mode)
    for note in scan.notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    if scan.skipped:
        print(skipped_line(scan.skipped), file=sys.stderr)
    for problem in scan.problems:
        print_error(problem)
    return pairs, folder_mode, len(scan.problems)


def denoise_pairs(pairs: List[Tuple[Path, Path]], args, mask, device, who: str = "") -> List[Path]:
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
        print_error(f"{who + ': ' if who else ''}{text}; nothing written for it")

    def finish(pending) -> None:
        if pending is not None:
            try:
                pending[1].result()
            except Exception as e:
                report(pending[0], e)

    # header sizes first, on this thread alone: warnings filters are process-wide, and the
    # catch_warnings of a header read here would race the reading thread's notices
    small = [header_cost(src) <= READ_AHEAD_SAMPLES for src, _ in pairs]
    with notes(), ThreadPoolExecutor(1, thread_name_prefix="torch-ifd-read") as reader, \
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


def summary_line(total: int, failed: int, seconds: float, where: Path, unreadable: int = 0) -> str:
    done = total - failed
    line = f"denoised {done} of {total} image(s) in {seconds:.2f} s"
    line += f" -> {where}" if done else "; nothing was written"
    if failed and done:
        line += f"; {failed} failed (see above), nothing written for them"
    if unreadable:
        line += f"; {unreadable} folder entr{'y' if unreadable == 1 else 'ies'} could not be read (see above)"
    return line


def set_threads(args, world=None) -> None:
    """``--threads``, or under torchrun an even share of this machine's cores per process."""
    import torch

    from ..distributed import threads_per_rank

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    elif world is not None:
        torch.set_num_threads(threads_per_rank(world.local_size))


def run_denoise(args) -> int:
    from ..distributed import torchrun_world

    try:
        world = torchrun_world()
    except ValueError as e:
        raise CLIError(str(e)) from None
    if world is not None and world.size > 1:
        from .denoise_ranks import run_denoise_ranks  # it imports this module

        return run_denoise_ranks(args, world)
    set_threads(args)
    if not args.inputs:
        if args.mask:
            raise CLIError("--mask needs INPUT images")
        load_noise_profile(args)
        check_save_noise(args, [(Path("<demo>"), Path(args.output or "torch_ifd_denoise_demo.png"))])
        return run_demo(args)
    load_noise_profile(args)
    pairs, folder_mode, unreadable = plan_denoise(args)
    check_save_noise(args, pairs)
    with compile_progress("denoising", args.device, args.quiet):
        return _denoise_planned(args, pairs, folder_mode, unreadable)


def _denoise_planned(args, pairs, folder_mode: bool, unreadable: int) -> int:
    import torch

    device = args.device or torch.device("cpu")
    mask = load_mask(args.mask, args, device) if args.mask else None
    t0 = time.perf_counter()
    failed = denoise_pairs(pairs, args, mask, device)
    if not args.quiet:
        print(summary_line(len(pairs), len(failed), time.perf_counter() - t0,
                            pairs[0][1].parent if folder_mode else pairs[0][1], unreadable))
    return EXIT_FAILED if failed or unreadable else EXIT_OK
