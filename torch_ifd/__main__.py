"""``python -m torch_ifd`` runs the ``torch-ifd`` command line."""
import sys

from .cli import main

if __name__ == "__main__":  # not when imported (the docs build imports every module)
    sys.exit(main())
