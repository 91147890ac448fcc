"""The whole ``torch_ifd`` package as it was at a git revision, importable beside the current one.

For before/after timings in one process (interleaved, under the same load): :func:`package_at`
extracts ``torch_ifd/`` at ``revision`` with ``git archive`` into a temporary folder as the package
``torch_ifd_before`` (the package's imports are all relative, so it runs as it was) and imports
it. Its numba kernels compile (or load from their own cache) there.
"""
from __future__ import annotations

import importlib
import io
import os
import subprocess
import sys
import tarfile
import tempfile

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def package_at(revision: str, name: str = "torch_ifd_before"):
    """The package ``torch_ifd`` at ``revision`` imported as ``name``, or None outside a git checkout that has it."""
    try:
        tar = subprocess.run(["git", "archive", revision, "torch_ifd"], cwd=_ROOT, capture_output=True,
                             check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    folder = os.path.join(tempfile.gettempdir(), f"torch_ifd_at_{revision.replace('/', '_')}")
    target = os.path.join(folder, name)
    if not os.path.isdir(target):
        os.makedirs(folder, exist_ok=True)
        with tarfile.open(fileobj=io.BytesIO(tar)) as t:
            t.extractall(folder, filter="data")
        os.rename(os.path.join(folder, "torch_ifd"), target)
    sys.path.insert(0, folder)
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(folder)
