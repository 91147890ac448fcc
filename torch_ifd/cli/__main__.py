"""``python -m torch_ifd.cli``: the ``torch-ifd`` command."""
import sys

from .app import main

if __name__ == "__main__":  # not when imported (the docs build imports every module)
    sys.exit(main())
