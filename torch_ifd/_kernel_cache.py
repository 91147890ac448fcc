"""The compiled state of the numba kernels: the one-line first-run notice, and what is compiled.

The CPU kernels are compiled by numba on their first call, for the argument types of that call,
and kept in numba's disk cache (``__pycache__`` beside each kernel file, or ``NUMBA_CACHE_DIR``).
A later process loads them from there in a fraction of a second; only a process that finds no
cache entry compiles, which takes tens of seconds on a small machine.

What a user sees: the first library call that compiles a group of kernels (the denoiser's, the
planar filter's, the shading kernels) writes one line to stderr before the compile starts::

    torch_ifd: compiling CPU kernels (first run only, about 20 s) for denoising

It is a plain stderr line, as ``torch.hub`` writes its download progress: not a warning (a test
suite run with ``-W error`` must not fail because a cache was empty) and not a log record (a
library's logger prints nothing by default, and the point is that a silent 20 s looks hung).
``TORCH_IFD_COMPILE_NOTICE=0`` or :func:`set_compile_notice` turns it off (the command line does,
to print its own progress).

Detection costs nothing on warm runs: numba broadcasts a ``"numba:compile"`` event (its public
event API, :mod:`numba.core.event`) only after its in-memory overloads and its disk cache both
missed, that is, exactly when it is about to compile. The listener here watches for events of
this package's kernels.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from typing import Dict, List

__all__ = [
    "NOTICE_ENV",
    "GROUP_OF_MODULE",
    "COMPILE_SECONDS",
    "KERNEL_MODULES",
    "install_compile_notice",
    "set_compile_notice",
    "mark_noticed",
    "notice_enabled",
    "compile_log",
    "compiling_since",
    "kernel_dispatchers",
    "compiled_signatures",
    "cache_directories",
    "FIRST_CALL_KERNELS",
    "kernel_cached",
    "kernels_cached",
]

#: environment variable: ``0`` (or ``false``, ``no``, ``off``) silences the first-run notice
NOTICE_ENV = "TORCH_IFD_COMPILE_NOTICE"

#: the modules holding numba kernels, and the group (the pipeline) each belongs to
GROUP_OF_MODULE = {
    "torch_ifd._dct_shrink": "denoising",
    "torch_ifd._separable": "filtering",
    "torch_ifd.planar._lookup_numba": "filtering",
    "torch_ifd.sphere._shade_numba": "shading",
    "torch_ifd.sphere._residual_numba": "shading",
}
KERNEL_MODULES = tuple(GROUP_OF_MODULE)

#: cold compile of a group's kernels as a first call needs them, seconds (docs/install.rst,
#: benchmarks/bench_cold_start.py): the "about N s" of the notice
COMPILE_SECONDS = {"denoising": 20, "filtering": 25, "shading": 30}

#: the kernels the first call of each group compiles (the CLI's commands, the README's Quickstart)
FIRST_CALL_KERNELS = {
    "denoising": (("torch_ifd._dct_shrink", "_shrink_rows"),),
    "filtering": (("torch_ifd._separable", "_rows"), ("torch_ifd._separable", "_columns"),
                  ("torch_ifd.planar._lookup_numba", "_gather_image_kernel")),
    "shading": (("torch_ifd.sphere._shade_numba", "shade_kernel"), ("torch_ifd.sphere._shade_numba", "lights_kernel"),
                ("torch_ifd.sphere._residual_numba", "detail_kernel")),
}

_STATE = {"enabled": None, "noticed": set(), "installed": False, "depth": 0, "start": 0.0}
_LOG: List[tuple] = []  # (kernel, seconds) of each top-level compile of this package's kernels
_LOCK = threading.Lock()


def notice_enabled() -> bool:
    """Whether the first-run notice is printed (:func:`set_compile_notice`, else ``TORCH_IFD_COMPILE_NOTICE``)."""
    if _STATE["enabled"] is not None:
        return bool(_STATE["enabled"])
    return os.environ.get(NOTICE_ENV, "1").strip().lower() not in ("0", "false", "no", "off")


def set_compile_notice(enabled):
    """Print (True), silence (False) or leave to ``TORCH_IFD_COMPILE_NOTICE`` (None) the first-run
    notice; returns the previous setting, to restore it."""
    if enabled is not None and not isinstance(enabled, bool):
        raise TypeError(f"enabled must be True, False or None, got {enabled!r}")
    previous, _STATE["enabled"] = _STATE["enabled"], enabled
    return previous


def mark_noticed(group: str) -> None:
    """Count ``group``'s first-run notice as printed (a command line that said it already, before
    its imports); the other groups keep theirs."""
    if group not in COMPILE_SECONDS:
        raise ValueError(f"group must be one of {tuple(COMPILE_SECONDS)}, got {group!r}")
    with _LOCK:
        _STATE["noticed"].add(group)


def _kernel_of(event) -> str:
    """``module.qualname`` of the function an event compiles, or '' when it is not one of this package's kernels."""
    py_func = getattr(event.data.get("dispatcher"), "py_func", None)
    module = getattr(py_func, "__module__", "") or ""
    if module not in GROUP_OF_MODULE:
        return ""
    return f"{module}.{py_func.__qualname__}"


def _on_start(kernel: str) -> None:
    with _LOCK:
        _STATE["depth"] += 1
        if _STATE["depth"] == 1:
            _STATE["start"] = time.perf_counter()
        # the module is a prefix: a nested function's qualname has dots of its own
        group = next(g for m, g in GROUP_OF_MODULE.items() if kernel.startswith(m + "."))
        if group in _STATE["noticed"] or not notice_enabled():
            return
        _STATE["noticed"].add(group)
    print(f"torch_ifd: compiling CPU kernels (first run only, about {COMPILE_SECONDS[group]} s) for {group}",
          file=sys.stderr, flush=True)


def _on_end(kernel: str) -> None:
    with _LOCK:
        _STATE["depth"] -= 1
        if _STATE["depth"] == 0:
            _LOG.append((kernel, time.perf_counter() - _STATE["start"]))


def install_compile_notice() -> None:
    """Register the listener of numba's compile events (once per process; a no-op without numba)."""
    if _STATE["installed"]:
        return
    try:
        from numba.core import event
    except ImportError:  # pragma: no cover - exercised only where numba is missing
        return

    class _Listener(event.Listener):
        def on_start(self, ev):
            kernel = _kernel_of(ev)
            if kernel:
                _on_start(kernel)

        def on_end(self, ev):
            kernel = _kernel_of(ev)
            if kernel:
                _on_end(kernel)

    event.register("numba:compile", _Listener())
    _STATE["installed"] = True


def compile_log() -> List[tuple]:
    """``(kernel, seconds)`` of every compile of this package's kernels in this process so far
    (top-level compiles only: a kernel's helpers are counted in its time). Empty when every
    kernel came from numba's disk cache."""
    with _LOCK:
        return list(_LOG)


def compiling_since():
    """``time.perf_counter()`` at the start of the compile now under way (of this package's
    kernels), or None: a command line's progress display polls it from another thread."""
    with _LOCK:
        return _STATE["start"] if _STATE["depth"] > 0 else None


def kernel_dispatchers() -> Dict[str, object]:
    """Every numba kernel of this package, ``{"module.qualname": dispatcher}`` (imports the kernel
    modules; helpers inlined into their callers, which are never compiled alone, are left out)."""
    import importlib

    from numba.core.registry import CPUDispatcher

    found = {}
    for name in KERNEL_MODULES:
        module = importlib.import_module(name)
        for attr, value in vars(module).items():
            inlined = isinstance(value, CPUDispatcher) and value.targetoptions.get("inline") == "always"
            if isinstance(value, CPUDispatcher) and value.py_func.__module__ == name and not inlined:
                found[f"{name}.{value.py_func.__qualname__}"] = value
    return found


def compiled_signatures() -> Dict[str, list]:
    """The signatures each kernel holds in memory (compiled or loaded from the cache) in this process."""
    return {name: list(d.signatures) for name, d in kernel_dispatchers().items()}


def cache_directories() -> List[str]:
    """The folders numba's disk cache of this package's kernels lives in (one per kernel folder)."""
    return sorted({d.stats.cache_path for d in kernel_dispatchers().values() if d.stats.cache_path})


def _source_stub(module: str, name: str):
    """A stand-in for kernel ``name`` of ``module`` with what numba's cache keys on (source file,
    first line, module and qualified name), built from the source alone: no import of torch or numba."""
    import ast
    import types
    from pathlib import Path

    path = Path(__file__).resolve().parent.joinpath(*module.split(".")[1:]).with_suffix(".py")
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.FunctionDef) and node.name == name:
            # co_firstlineno of a decorated function is its first decorator's line
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            break
    else:
        raise LookupError(f"no function {name!r} in {path}")
    code = compile("def stub():\n    pass\n", str(path), "exec").co_consts[0]
    code = code.replace(co_firstlineno=first, co_name=name, co_qualname=name) if hasattr(code, "co_qualname") \
        else code.replace(co_firstlineno=first, co_name=name)
    stub = types.FunctionType(code, {"__name__": module}, name)
    stub.__qualname__ = name
    return stub


def kernel_cached(module: str, name: str):
    """Whether numba's disk cache holds a current entry of kernel ``name`` of ``module`` (for some
    argument types), without importing torch or the kernel (numba's import, about half a second).

    True: the source file is unchanged since the entry was written, by this numba version.
    False: a first call will compile. None: it cannot tell (numba missing, or its cache internals
    changed). An entry compiled for another CPU counts as present (the check does not start LLVM).
    """
    try:
        from numba.core.caching import FunctionCache
    except ImportError:  # pragma: no cover - exercised only where numba is missing
        return None
    try:
        index = FunctionCache(_source_stub(module, name))._cache_file._load_index()
    except Exception:  # numba's private cache API moved: say so rather than guess
        return None
    return bool(index)


def kernels_cached(group: str):
    """:func:`kernel_cached` for every kernel of ``FIRST_CALL_KERNELS[group]``: False as soon as one
    will compile, None when one cannot be told. Lets a command say "compiling" before its imports."""
    if group not in FIRST_CALL_KERNELS:
        raise ValueError(f"group must be one of {tuple(FIRST_CALL_KERNELS)}, got {group!r}")
    states = [kernel_cached(module, name) for module, name in FIRST_CALL_KERNELS[group]]
    if False in states:
        return False
    return None if None in states else True
