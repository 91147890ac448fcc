"""``python -m torch_ifd.cli``: the ``torch-ifd`` command."""
import sys

from .app import main

sys.exit(main())
