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

from ._common import CLIError
from .app import build_parser, main

__all__ = ["main", "build_parser", "CLIError"]
