"""What every ``torch-ifd`` command shares: the exit codes, the one-line error, the argument
types (each checks its range while parsing, so a bad value is exit 2 before any work) and the
notices printed as one-line notes. Imports neither torch nor numba at module level.
"""
from __future__ import annotations

import argparse
import math
import sys
import warnings
from contextlib import contextmanager

from .._formats import DEFAULT_MAX_PIXELS

__all__ = [
    "PROG", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "DEFAULT_MAX_PIXELS", "MAX_MEGAPIXELS", "MAX_EXPOSURE_STOPS",
    "CLIError", "Parser", "number", "exposure", "noise_mode", "megapixels", "nonempty_path", "torch_device",
    "auto_or", "print_error", "notes", "pixel_limit", "compile_progress",
]

PROG = "torch-ifd"


EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


#: the largest --max-megapixels: a 10^6-megapixel image (one terapixel) is beyond any decoder here
MAX_MEGAPIXELS = 1e6


class CLIError(Exception):
    """A user error: printed as one line, exit status ``code``."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors raised as :class:`CLIError` instead of printing usage."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise CLIError(f"{message} (see '{self.prog} --help')")


def number(kind, low=None, high=None, low_open=False):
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


def exposure(text: str):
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


def noise_mode(text: str):
    """``--noise``: 'auto', 'white' or a white standard deviation in (0, 0.5]."""
    if text in ("auto", "white"):
        return text
    try:
        return number(float, 0.0, 0.5, low_open=True)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected 'auto', 'white' or a number in (0, 0.5], got {text!r}") from None


def megapixels(text: str) -> float:
    """``--max-megapixels``: a number > 0 and at most :data:`MAX_MEGAPIXELS` (beyond, pixel counts overflow)."""
    v = number(float, 0, low_open=True)(text)
    if v > MAX_MEGAPIXELS:
        raise argparse.ArgumentTypeError(f"expected a number > 0 and <= {MAX_MEGAPIXELS:g}, got {text!r}")
    return v


def nonempty_path(text: str) -> str:
    """An argparse type: a non-empty path (an empty one would mean the current folder)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a path, got an empty string")
    return text


def torch_device(text: str):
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


def auto_or(parse):
    """An argparse type: the word ``auto`` or what ``parse`` accepts."""

    def parse_or_auto(text: str):
        if text == "auto":
            return text
        try:
            return parse(text)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"{e} or 'auto'") from None

    return parse_or_auto


def print_error(message: str) -> None:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)


@contextmanager
def notes():
    """Print torch_ifd.io's conversion/metadata notices as one line each on stderr, as they come.

    The notices may come from the batch's reading and writing threads: the handler is installed
    (and removed) on the main thread, around the whole batch, and only called from the others.
    """
    from ..io import ImageNotice, path_being_read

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


def pixel_limit(args) -> int:
    return int(args.max_megapixels * 1e6)


@contextmanager
def compile_progress(group: str, device=None, quiet: bool = False):
    """Say at once when the command's CPU kernels (``group`` of :mod:`torch_ifd._kernel_cache`) are
    not in numba's disk cache and will compile, and on a terminal count the seconds while they do.

    The check reads numba's cache index before torch is imported, so the line comes within a
    second of the start instead of when the compile begins; the library's own notice for the group
    is then not printed again. Nothing is said for a GPU device (no CPU kernels run) or when the
    cache cannot be read (the library's notice still comes when a compile starts).
    """
    import threading
    import time

    if device is not None and getattr(device, "type", "cpu") != "cpu":
        yield
        return
    from .._kernel_cache import COMPILE_SECONDS, compiling_since, kernels_cached, mark_noticed

    if kernels_cached(group) is not False:
        yield
        return
    print(f"{PROG}: note: compiling CPU kernels (first run only, about {COMPILE_SECONDS[group]} s); "
          f"'{PROG} warmup' compiles them ahead", file=sys.stderr, flush=True)
    mark_noticed(group)
    if quiet or not sys.stderr.isatty():  # no '\r' progress lines in logs
        yield
        return
    done = threading.Event()

    def show() -> None:
        shown = False
        while not done.wait(1.0):
            start = compiling_since()
            if start is not None:
                print(f"\rcompiling CPU kernels ... {time.perf_counter() - start:.0f} s", end="", file=sys.stderr,
                      flush=True)
                shown = True
            elif shown:
                print("\r\033[K", end="", file=sys.stderr, flush=True)
                shown = False
        if shown:
            print("\r\033[K", end="", file=sys.stderr, flush=True)

    thread = threading.Thread(target=show, name="torch-ifd-compile-progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
