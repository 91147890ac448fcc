"""The one place that decides between the fused numba kernels and the differentiable torch path.

Both pipelines (planar filtering and spherical shading) have a ``backend`` argument with the same
meaning:

* ``"torch"``: pure PyTorch (any device, autograd, forward-mode AD, ``torch.compile``);
* ``"numba"``: the fused CPU kernels (forward only); raises ``ValueError`` when they cannot run;
* ``"auto"``: the kernels when they can run and give the same answer, torch otherwise.

The kernels can run when numba is installed, every tensor is a float32/float64 CPU tensor, no
gradient is needed (neither reverse mode, ``requires_grad`` under grad mode, nor forward mode,
dual tensors), dynamo is not tracing (``torch.compile`` must not trace into numba's dispatcher) and
numba's thread pool is usable in this process (see :func:`numba_usable`).

Threads: before each launch the kernels' thread count is set to ``torch.get_num_threads()``, so
``torch.set_num_threads`` governs both pools (DataLoader workers set it to 1). The kernels' loops
are scheduled dynamically in small chunks (:func:`balanced`), so a core shared with another process
slows only its own share of the work.

Fork safety: numba's default threading layer on Linux is GNU OpenMP, whose thread pool does not
survive ``fork()``. A process forked before numba's pool started (a ``DataLoader`` worker, a
``multiprocessing`` fork pool) gets the fork-safe ``workqueue`` layer instead, unless the user chose
one with ``NUMBA_THREADING_LAYER``; a process forked after the parent started an OpenMP pool cannot
use the kernels at all, and ``"auto"`` then takes the torch path.
"""
from __future__ import annotations

import contextlib
import functools
import os
from typing import Iterable, Optional, Tuple

import numpy as np
import torch

try:  # numba is a core dependency, but keep the library importable without it
    import numba
    from numba.np.ufunc import parallel as _numba_parallel

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None
    HAVE_NUMBA = False

from ._kernel_cache import install_compile_notice

install_compile_notice()  # before any kernel module is imported: the first compile says so on stderr

__all__ = [
    "BACKENDS",
    "HAVE_NUMBA",
    "check_backend",
    "is_compiling",
    "needs_autograd",
    "numba_usable",
    "use_numba",
    "to_numpy",
    "balanced",
    "tile_order",
    "require",
]

BACKENDS = ("auto", "torch", "numba")
#: dtypes the kernels are compiled for
KERNEL_DTYPES = (torch.float32, torch.float64)

# set in a forked child: whether the parent had already started numba's (GNU OpenMP) pool
_FORK_STATE = {"forked": False, "inherited_omp": False}


def _numba_pool_started() -> bool:
    return HAVE_NUMBA and bool(getattr(_numba_parallel, "_is_initialized", False))


def _after_fork_in_child() -> None:
    _FORK_STATE["forked"] = True
    _FORK_STATE["inherited_omp"] = _numba_pool_started() and numba.threading_layer() == "omp"


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def check_backend(backend: object) -> str:
    """Validate a ``backend`` argument."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend  # type: ignore[return-value]


def is_compiling() -> bool:
    """True while dynamo traces (``torch.compile``): skip host syncs and never call numba."""
    return torch.compiler.is_compiling()


def _has_tangent(t: torch.Tensor) -> bool:
    # dual tensors of torch.autograd.forward_ad carry a tangent at the current level
    return torch.autograd.forward_ad.unpack_dual(t).tangent is not None


def needs_autograd(tensors: Iterable[object]) -> bool:
    """Whether any tensor needs a derivative: reverse mode (grad mode and ``requires_grad``) or forward mode."""
    ts = [t for t in tensors if isinstance(t, torch.Tensor)]
    if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
        return True
    if torch.autograd.forward_ad._current_level >= 0:  # inside a dual_level() context
        return any(_has_tangent(t) for t in ts)
    return False


def numba_usable() -> Tuple[bool, str]:
    """Whether numba's kernels can run in this process, and why not."""
    if not HAVE_NUMBA:
        return False, "the numba package is not installed (pip install numba)"
    if _FORK_STATE["inherited_omp"]:
        return False, ("this process was forked after its parent started numba's OpenMP threads, which do not "
                       "survive fork(); use backend='torch', the 'spawn' start method, or NUMBA_THREADING_LAYER=workqueue")
    if _FORK_STATE["forked"] and not _numba_pool_started() and "NUMBA_THREADING_LAYER" not in os.environ:
        numba.config.THREADING_LAYER = "workqueue"  # fork-safe; chosen before this process starts its pool
    return True, ""


def _set_threads() -> None:
    torch_threads = torch.get_num_threads()
    n = max(1, min(torch_threads, numba.config.NUMBA_NUM_THREADS))
    if numba.get_num_threads() != n:  # the first call starts numba's OpenMP pool ...
        numba.set_num_threads(n)
    if torch.get_num_threads() != torch_threads:  # ... which resets the OpenMP thread count torch shares
        torch.set_num_threads(torch_threads)


def use_serial_numba(backend: str, device: torch.device, dtype: torch.dtype, tensors: Iterable[object] = (),
                     unsupported: Optional[str] = None) -> bool:
    """Whether a call that :func:`use_numba` declined may run a kernel's serial build instead.

    True only in a process forked after its parent started numba's OpenMP pool (the one reason
    :func:`numba_usable` gives that a serial kernel does not share: serial code starts no threads),
    with every other condition of :func:`use_numba` met. Kernels whose result must not depend on the
    process (the denoiser's hard thresholding: a float-rounding difference flips a coefficient)
    take it, so a ``DataLoader`` worker returns the parent's values bit for bit.
    """
    if backend == "torch" or not HAVE_NUMBA or not _FORK_STATE["inherited_omp"] or is_compiling():
        return False
    return (unsupported is None and device.type == "cpu" and dtype in KERNEL_DTYPES
            and not needs_autograd(tensors))


def use_numba(backend: str, device: torch.device, dtype: torch.dtype, tensors: Iterable[object] = (),
              unsupported: Optional[str] = None) -> bool:
    """Decide the backend of one call (see module docstring); raises when ``backend="numba"`` cannot run.

    ``device``/``dtype``: of the data the kernel would read; ``tensors``: every tensor argument
    (checked for gradients); ``unsupported``: a reason the kernels do not cover this call
    (e.g. ``lookup="sh"``), or None.
    """
    if backend == "torch":
        return False
    if is_compiling():
        if backend == "numba":
            raise ValueError("backend='numba' cannot run under torch.compile; use backend='torch' or 'auto'")
        return False
    reason = unsupported
    if reason is None:
        ok, reason = numba_usable()
    if not reason and (device.type != "cpu" or dtype not in KERNEL_DTYPES):
        reason = f"the kernels run on CPU float32/float64 data, got {device} {dtype}"
    if not reason and needs_autograd(tensors):
        reason = "the kernels are forward-only and a gradient (or a forward-mode tangent) is needed"
    if reason:
        if backend == "numba":
            raise ValueError(f"backend='numba' cannot run: {reason}; use backend='torch' or 'auto'")
        return False
    _set_threads()
    return True


#: chunks per thread of a balanced parallel loop (see :func:`balanced`)
CHUNKS_PER_THREAD = 16


@contextlib.contextmanager
def balanced(iterations: int):
    """Run the ``prange`` loops inside dynamically scheduled, in chunks of about
    ``iterations / (threads * CHUNKS_PER_THREAD)``.

    numba splits a ``prange`` statically by default: one equal share per thread. When another
    process takes part of one core, the thread on it finishes its share late and the whole loop waits
    for it, so two threads were no faster than one beside a busy process. With small chunks handed
    out as threads become free, the faster thread takes the larger part of the work.
    """
    if not HAVE_NUMBA:
        yield
        return
    chunk = max(1, int(iterations) // (numba.get_num_threads() * CHUNKS_PER_THREAD))
    with numba.parallel_chunksize(chunk):
        yield


@functools.lru_cache(maxsize=8)
def _tile_order_cpu(H: int, W: int, tile: int) -> torch.Tensor:
    Hp, Wp = -(-H // tile) * tile, -(-W // tile) * tile
    idx = torch.arange(Hp * Wp).view(Hp // tile, tile, Wp // tile, tile).permute(0, 2, 1, 3).reshape(-1)
    y, x = idx // Wp, idx % Wp
    keep = (y < H) & (x < W)  # drop the padding of partial tiles
    return (y * W + x)[keep]


def _tile_order_traced(H: int, W: int, tile: int, device) -> torch.Tensor:
    # while dynamo traces: no cache (dynamo warns that it ignores it) and no boolean mask (a
    # data-dependent shape); a stable sort moves the H * W kept indices to the front, in order
    Hp, Wp = -(-H // tile) * tile, -(-W // tile) * tile
    idx = torch.arange(Hp * Wp, device=device).view(Hp // tile, tile, Wp // tile, tile).permute(0, 2, 1, 3).reshape(-1)
    y, x = idx // Wp, idx % Wp
    dropped = ((y >= H) | (x >= W)).to(torch.uint8)
    first = torch.sort(dropped, stable=True).indices[: H * W]
    return (y * W + x)[first]


def tile_order(H: int, W: int, device=None, tile: int = 16) -> torch.Tensor:
    """Permutation of the ``H * W`` row-major pixel indices that visits ``tile x tile`` blocks in
    turn (row by row inside each): the order in which the kernels visit an image's pixels, so that
    the texels of neighbouring pixels' lookups stay in cache."""
    if is_compiling():
        return _tile_order_traced(H, W, tile, device)
    return _tile_order_cpu(H, W, tile).to(device)


def require(module: str, extra: str, purpose: str):
    """Import the optional dependency ``module``, or raise ``ImportError`` naming the extra that installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{purpose} needs the optional dependency {module!r}: pip install 'torch-ifd[{extra}]' "
                          f"(or 'torch-ifd[all]')") from err


def to_numpy(t: torch.Tensor, dtype: np.dtype) -> np.ndarray:
    """A contiguous numpy array of ``t`` (detached, on the CPU) in ``dtype``, for a kernel."""
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(dtype, copy=False))
