"""``python -m torch_ifd`` runs the ``torch-ifd`` command line; ``python -m torch_ifd warmup``
compiles the CPU kernels ahead (:func:`torch_ifd.warmup`), e.g. while building a container image."""
import sys

from .cli import main

if __name__ == "__main__":  # not when imported (the docs build imports every module)
    sys.exit(main())
