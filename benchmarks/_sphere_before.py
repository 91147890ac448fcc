"""The spherical shading kernels as they were before a commit, for before/after timings in one run.

:func:`kernels_of` reads ``torch_ifd/sphere/_shade_numba.py`` at a git revision (the repository this
file is in) and compiles it; :func:`using` makes ``SphericalIFD`` call those kernels instead of the
current ones (the Python glue of the current version stays). The default revision is the parent of
the merge that brought the curvature-corrected lookups (``ea0d108``): its kernels did bilinear
lookups only, i.e. ``interpolation="linear"``.
"""
from __future__ import annotations

import contextlib
import importlib.util
import os
import subprocess
import tempfile

import numpy as np

BEFORE = "ea0d108^1"
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def kernels_of(revision: str = BEFORE):
    """The kernel module at ``revision``, or None outside a git checkout that has it."""
    try:
        src = subprocess.run(["git", "show", f"{revision}:torch_ifd/sphere/_shade_numba.py"], cwd=_ROOT,
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    folder = tempfile.mkdtemp(prefix="torch_ifd_before_")
    path = os.path.join(folder, "shade_numba_before.py")
    with open(path, "w") as f:
        f.write(src.replace("cache=True", "cache=False"))  # no numba cache files beside a temporary copy
    spec = importlib.util.spec_from_file_location("shade_numba_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def using(before):
    """Shade with the kernels of module ``before`` (from :func:`kernels_of`) inside the block."""
    from torch_ifd.sphere import _shade_numba as current

    def lights(n, v, t, aniso, pcoord, has_param, ldirs, lpow, *rest):
        # the current glue passes the lights as (3, K) rows; the earlier kernel read (K, 3)
        ldirs, lpow = np.ascontiguousarray(ldirs.T), np.ascontiguousarray(lpow.T)
        before.lights_kernel(n, v, t, aniso, pcoord, has_param, ldirs, lpow, *rest)

    saved = current.shade_kernel, current.lights_kernel
    current.shade_kernel, current.lights_kernel = before.shade_kernel, lights
    try:
        yield
    finally:
        current.shade_kernel, current.lights_kernel = saved
