"""``torch-ifd warmup``: compile every CPU kernel into numba's disk cache now (:func:`torch_ifd.warmup`),
so that the first real command does not wait for the compiler, e.g. while building a container image."""
from __future__ import annotations

from ._common import EXIT_OK

__all__ = ["add_parser", "run_warmup"]

DTYPES = {"float32": ("float32",), "float64": ("float64",), "both": ("float32", "float64")}


def add_parser(sub) -> None:
    """Add the ``warmup`` sub-command to the sub-parsers ``sub``."""
    w = sub.add_parser(
        "warmup",
        help="compile the CPU kernels ahead (first run only; for container images)",
        description=("Compile every CPU kernel into numba's disk cache now, so that the first real call does not "
                     "wait for the compiler. Run it as the user, and with the NUMBA_CACHE_DIR, that the commands "
                     "will run with. Prints one line per step and a summary on stderr."),
    )
    w.add_argument("--dtype", choices=tuple(DTYPES), default="both",
                   help="image dtypes to compile the planar and denoising kernels for (default: both)")
    w.set_defaults(run=run_warmup)


def run_warmup(args) -> int:
    import torch

    from .._warmup import warmup_report

    warmup_report(tuple(getattr(torch, name) for name in DTYPES[args.dtype]))
    return EXIT_OK
