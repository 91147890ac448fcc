"""``torch_ifd.warmup()``: compile every CPU kernel ahead of the first real call.

For container images and shared installs: run ``python -m torch_ifd warmup`` once at build time
(as the user and with the ``NUMBA_CACHE_DIR`` the image will run with), and numba's disk cache then
holds every kernel, so the first photo is as fast as the hundredth. See docs/install.rst.

Each step runs a tiny input through the public functions, so the kernels are compiled for exactly
the argument types the library passes them (a hand-written signature that differed in one array
flag would compile a specialisation no call uses). Where the disk cache already holds a kernel the
step only loads it (about a second in all).
"""
from __future__ import annotations

import time
import warnings
from typing import Callable, Dict, Optional, Sequence, TextIO

import torch

__all__ = ["warmup", "warmup_report", "WARMUP_STEPS"]


def _filtering(dtype: torch.dtype) -> None:
    # the prefilter's separable kernels; per-pixel lookups of an RGB and of a gray image (the block
    # kernel gather_image); scattered points (gather_points); a constant transform (whole-image shifts)
    from .planar import IFDFilter2d, anisotropic_gaussian, decompose2d

    dec = decompose2d(anisotropic_gaussian(sigma_u=2.0, sigma_v=1.0, size=9), terms=4)
    layer = IFDFilter2d(dec)
    gen = torch.Generator().manual_seed(0)
    rgb = torch.rand(1, 3, 20, 24, generator=gen, dtype=dtype)
    angle = torch.rand(1, 1, 20, 24, generator=gen, dtype=dtype)
    scale = 0.75 + 0.5 * torch.rand(1, 1, 20, 24, generator=gen, dtype=dtype)
    with torch.no_grad():
        layer(rgb, angle=angle, scale=scale)
        layer(rgb[:, :1], angle=angle, scale=scale)
        layer(rgb, angle=0.3, scale=1.0)
        layer.prefilter(rgb)
        layer.sample(torch.tensor([[[3.5, 7.25], [10.0, 2.0]]], dtype=dtype), angle=0.3)


def _denoising(dtype: torch.dtype) -> None:
    # the threaded shrinkage kernel through denoise(), then its serial build (run by processes
    # forked after numba's threads started, e.g. DataLoader workers) on the same argument types
    import numpy as np

    from ._dct_shrink import PATCH, shrink_accumulate
    from .denoising import denoise
    from .shrinkage import dct_matrix

    gen = torch.Generator().manual_seed(0)
    clean = torch.linspace(0, 1, 48, dtype=dtype).expand(1, 3, 48, 48)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the note that 48 x 48 px is too small to estimate a noise model from
        denoise((clean + 0.05 * torch.randn(clean.shape, generator=gen, dtype=dtype)).clamp(0, 1))
    npdt = np.float32 if dtype == torch.float32 else np.float64
    planes = np.ascontiguousarray(np.random.default_rng(0).random((1, 16, 16)), dtype=npdt)
    psd = np.ones((1, PATCH, PATCH), dtype=npdt)
    level = np.full((1, 3, 3), 0.01, dtype=npdt)
    shrink_accumulate(planes, planes, psd, level, dct_matrix(PATCH).numpy(), 4, threshold=2.7, wiener=False,
                      centre=True, parallel=False)


def _shading(dtype: torch.dtype) -> None:
    # the band lookups, the bright lights and the residual detail correction, in both their builds
    # whatever ``dtype`` (a float32 G-buffer shades in float32, any other in float64: one step, so
    # that warming up for one image dtype still covers the shaders' float32 G-buffers)
    from . import sphere

    gen = torch.Generator().manual_seed(0)
    env = 0.5 + torch.rand(3, 16, 32, generator=gen, dtype=torch.float32)
    env[:, 3, 5] = 200.0  # a bright source, so that the shader has lights
    brdf = sphere.Lambert(0.5) + sphere.GGX(alpha=0.3)
    shader = sphere.SphericalIFD(brdf, order=2, lights=4, residual_samples=4).prefilter(env)
    with torch.no_grad():
        for dt in (torch.float32, torch.float64):
            g = sphere.sphere_gbuffer(8, dtype=dt)
            shader(g["normal"], g["view"], tangent=g["tangent"], mask=g["mask"])


#: the steps of :func:`warmup`: ``(name, function of the dtype, dtype-dependent)``
WARMUP_STEPS = (("filtering", _filtering, True), ("denoising", _denoising, True), ("shading", _shading, False))


def warmup(dtypes: Sequence[torch.dtype] = (torch.float32, torch.float64),
           progress: Optional[Callable[[int, int, str], None]] = None) -> Dict[str, float]:
    """Compile every CPU kernel now (or load it from numba's disk cache), for ``dtypes``.

    Parameters
    ----------
    dtypes : sequence of torch.dtype
        The image dtypes to compile the planar and denoising kernels for (float32 and/or float64);
        the shading kernels' float32 and float64 builds are compiled whatever ``dtypes``.
    progress : callable, optional
        Called as ``progress(step, total, name)`` before each step (``step`` from 0), e.g. to
        print progress on a terminal.

    Returns
    -------
    dict
        Seconds of each step, ``{"filtering float32": 12.3, ...}``; a step that found every
        kernel in the cache takes well under a second.
    """
    dtypes = tuple(dtypes)
    if not dtypes or any(dt not in (torch.float32, torch.float64) for dt in dtypes):
        raise ValueError(f"dtypes must be a non-empty sequence of torch.float32 and torch.float64, got {dtypes!r}")
    plan = []
    for name, step, per_dtype in WARMUP_STEPS:
        for dt in (dtypes if per_dtype else dtypes[:1]):
            plan.append((f"{name} {str(dt).replace('torch.', '')}" if per_dtype else name, step, dt))
    seconds = {}
    for i, (label, step, dt) in enumerate(plan):
        if progress is not None:
            progress(i, len(plan), label)
        t = time.perf_counter()
        step(dt)
        seconds[label] = time.perf_counter() - t
    return seconds



def warmup_report(dtypes: Sequence[torch.dtype] = (torch.float32, torch.float64), stream: Optional[TextIO] = None) -> int:
    """:func:`warmup` with a line per step and a summary on ``stream`` (stderr by default), for a
    command line: ``python -m torch_ifd warmup`` (and ``torch-ifd warmup``). Returns 0.

    The lines::

        [1/5] filtering float32 ...
        ...
        compiled 16 kernels in 212.4 s (warmup 230.1 s); cache: /path/torch_ifd/__pycache__, ...

    The first-run notice is silenced meanwhile (these lines say the same) and restored after.
    """
    import sys

    from ._kernel_cache import cache_directories, compile_log, set_compile_notice

    out = sys.stderr if stream is None else stream
    before = len(compile_log())
    previous = set_compile_notice(False)
    try:
        seconds = warmup(dtypes, progress=lambda i, n, name: print(f"[{i + 1}/{n}] {name} ...", file=out, flush=True))
    finally:
        set_compile_notice(previous)
    compiled = compile_log()[before:]
    print(f"compiled {len(compiled)} kernels in {sum(s for _, s in compiled):.1f} s (warmup "
          f"{sum(seconds.values()):.1f} s); cache: {', '.join(cache_directories())}", file=out, flush=True)
    return 0
