"""The fused shading kernels of spherical IFD as a ``torch.library`` custom op, for ``torch.compile``.

``torch_ifd::sphere_shade`` (:func:`shade`) runs :func:`~torch_ifd.sphere._evaluate.shade_fused`
and the residual detail kernel on pixels ``(P, 3)``. The kernels read the prefiltered environment
and the weight tables in their own cached layouts, so those are not tensor arguments: the op takes
a key (:func:`shading_context`) naming them (held here by weak reference), evaluated once while
dynamo traces and a constant of the graph; prefiltering another environment makes a new object,
which dynamo's guards see (a recompilation, a new key). The lookup directions are tensors and
passed as such. The op is forward only: a traced call that needs a gradient takes the
differentiable torch path instead (``docs/compile.rst``).
"""
from __future__ import annotations

import itertools
import weakref
from typing import Dict, Optional

import torch

from .._backends import use_numba
from ._evaluate import shade_fused
from .environment import ShadingTables
from .residual import detail_correction_fused

__all__ = ["shading_context", "shade", "fused_shading"]

Tensor = torch.Tensor

_CONTEXTS: Dict[int, tuple] = {}
_KEYS: Dict[tuple, int] = {}
_NEXT_KEY = itertools.count(1)


def _ref(obj):
    return (lambda: None) if obj is None else weakref.ref(obj)


def _resolve(key: int):
    refs, param_range = _CONTEXTS[key]
    env, brdf, views, params = (r() for r in refs)
    if env is None or brdf is None or views is None or (params is None and refs[3]() is not None):
        raise RuntimeError("the prefiltered environment or the tables of this compiled shading call no longer exist; "
                           "call torch._dynamo.reset() and compile again")
    return env, brdf, views, params, param_range


@torch._dynamo.assume_constant_result
def shading_context(env, brdf, views, params, param_range) -> int:
    """The key of an environment, a BRDF and its weight tables for :func:`shade` (the same objects, the same key)."""
    ids = (id(env), id(brdf), id(views), id(params), tuple(param_range))
    key = _KEYS.get(ids)
    if key is not None:
        refs = _CONTEXTS[key][0]
        if all(r() is o for r, o in zip(refs, (env, brdf, views, params))):
            return key
    key = next(_NEXT_KEY)
    _CONTEXTS[key] = ((weakref.ref(env), weakref.ref(brdf), weakref.ref(views), _ref(params)), tuple(param_range))
    _KEYS[ids] = key
    return key


@torch.library.custom_op("torch_ifd::sphere_shade", mutates_args=())
def shade(n: Tensor, v: Tensor, t: Optional[Tensor], p: Optional[Tensor], directions: Tensor, dir_index: Tensor,
          band_of: Tensor, *, context: int, order: int, residual_samples: int) -> Tensor:
    """Radiance ``(P, 3)`` float64 of pixels with normals, views (tangents, parameters) ``(P, 3)``
    under the environment and tables named by ``context``; ``residual_samples``: of the detail
    correction (0: none)."""
    env, brdf, views, params, param_range = _resolve(context)
    tables = ShadingTables(brdf, order, directions, dir_index, band_of, views, param_range, params)
    use_numba("numba", n.device, torch.float64)  # raises where the kernels cannot run; sets their threads
    vals = shade_fused(env, tables, n, v, t, p)
    if residual_samples and env.detail is not None:
        vals = vals + detail_correction_fused(env.detail, brdf, residual_samples, n, v, t, p,
                                              **tables.detail_nodes(p)).to(vals.dtype)
    return vals.to(torch.float64).contiguous()


@shade.register_fake
def _shade_fake(n, v, t, p, directions, dir_index, band_of, *, context, order, residual_samples):
    return n.new_empty(n.shape[0], 3, dtype=torch.float64)


def fused_shading(env, tables: ShadingTables, n: Tensor, v: Tensor, t: Optional[Tensor], p: Optional[Tensor], *,
                  residual_samples: int) -> Tensor:
    """:func:`shade` of ``env`` and ``tables`` (what :func:`~torch_ifd.sphere.shading.shade_prefiltered`
    calls while dynamo traces and no gradient is needed) -> (P, 3) float64."""
    key = shading_context(env, tables.brdf, tables.views, tables.params, tables.param_range)
    return shade(n, v, t, p, tables.directions, tables.dir_index, tables.band_of, context=key, order=tables.order,
                 residual_samples=int(residual_samples))
