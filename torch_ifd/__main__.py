"""``python -m torch_ifd`` runs the ``torch-ifd`` command line."""
import sys

from .cli import main

sys.exit(main())
