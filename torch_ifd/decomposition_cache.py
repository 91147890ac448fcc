"""On-disk cache of fitted decompositions: packaged files first, then the user cache, else fit.

A decomposition is identified by a *spec*: a tuple of everything the fit depends on (the target
filter's definition, the term count, the levels) and the fitter's version. The file name is a hash
of the spec (:func:`decomposition_file_name`), so a changed definition or a new fitter version
simply misses the stale files instead of loading them.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Callable

__all__ = [
    "FITTER_VERSIONS",
    "PACKAGED_DECOMPOSITIONS",
    "decomposition_cache_dir",
    "decomposition_file_name",
    "cached_decomposition",
]

from .planar.decomposition import FITTER_VERSIONS  # the version field of the specs, per fitter (one source)

#: decompositions shipped with the package (rebuilt with ``python tools/build_decompositions.py``)
PACKAGED_DECOMPOSITIONS = Path(__file__).parent / "data" / "decompositions"


def decomposition_cache_dir() -> Path:
    """Where fitted decompositions are cached: ``$TORCH_IFD_CACHE`` or ``~/.cache/torch_ifd``."""
    root = os.environ.get("TORCH_IFD_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "torch_ifd"


def decomposition_file_name(prefix: str, spec: tuple) -> str:
    """``{prefix}_{sha1(repr(spec))[:12]}.pt``: the one naming rule of packaged and cached files.

    >>> decomposition_file_name("hessian", ("gaussian_derivative", 2.0, "xx", 64, "decompose2d/1"))[:8]
    'hessian_'
    """
    return f"{prefix}_{hashlib.sha1(repr(spec).encode()).hexdigest()[:12]}.pt"


def cached_decomposition(spec: tuple, fit: Callable[[], object], prefix: str):
    """Load a decomposition identified by ``spec`` (packaged, then user cache) or fit and cache it.

    ``spec`` should end with the fitter's version (:data:`FITTER_VERSIONS`).
    """
    from .planar import Decomposition2d

    name = decomposition_file_name(prefix, spec)
    for folder in (PACKAGED_DECOMPOSITIONS, decomposition_cache_dir()):
        path = folder / name
        if path.is_file():
            try:
                return Decomposition2d.load(path)
            except Exception:  # stale or corrupt entry: refit below
                pass
    dec = fit()
    try:
        path = decomposition_cache_dir() / name
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        dec.save(tmp)
        os.replace(tmp, path)
    except OSError:  # read-only home: the in-memory cache still works
        pass
    return dec
