"""``python -m torch_ifd`` runs the ``torch-ifd`` command line; ``python -m torch_ifd warmup``
compiles the CPU kernels ahead (:func:`torch_ifd.warmup`), e.g. while building a container image."""
import sys


def _warmup_main(argv) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m torch_ifd warmup",
                                 description="Compile every CPU kernel into numba's disk cache now, so that the "
                                             "first real call does not wait for the compiler.")
    ap.add_argument("--dtype", choices=("float32", "float64", "both"), default="both",
                    help="image dtypes to compile the planar and denoising kernels for (default: both)")
    args = ap.parse_args(argv)
    import torch

    from ._warmup import warmup_report

    dtypes = {"float32": (torch.float32,), "float64": (torch.float64,), "both": (torch.float32, torch.float64)}
    return warmup_report(dtypes[args.dtype])


if __name__ == "__main__":
    if sys.argv[1:2] == ["warmup"]:
        sys.exit(_warmup_main(sys.argv[2:]))
    from .cli import main

    sys.exit(main())
