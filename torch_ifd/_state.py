"""Module state that follows ``.to(device, dtype)``: precomputed containers and float64 tables.

``nn.Module.to`` only moves parameters and registered buffers. The precomputed containers of the
modules (prefiltered stacks, weight tables, band atlases) are dataclasses holding tensors, so the
modules route ``_apply`` through :func:`apply_to_container` for them. Tables that were computed in
float64 stay float64 under ``.half()`` / ``.float()`` (they are small and are cast at use); only
their device follows.

A container's *cache* fields (numpy copies of its tensors, derived on first use) are declared once,
with :func:`cache_field`; :func:`apply_to_container`, :func:`without_caches` and pickling
(:class:`DropsCachesOnPickle`) all read that mark, so a moved, replaced or pickled container never
carries a stale or duplicate copy.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Optional, Sequence

import torch
from torch import nn

__all__ = ["apply_to_container", "cache_field", "cache_fields", "without_caches", "DropsCachesOnPickle",
           "StatefulModule"]

TensorFn = Callable[[torch.Tensor], torch.Tensor]


#: the metadata key that marks a dataclass field as a cache
CACHE = "cache"


def cache_field():
    """A dataclass field that caches a copy derived from the container's tensors (None until first use)."""
    return dataclasses.field(default=None, repr=False, compare=False, metadata={CACHE: True})


def cache_fields(obj) -> tuple:
    """Names of the fields of the dataclass ``obj`` marked by :func:`cache_field`."""
    return tuple(f.name for f in dataclasses.fields(obj) if f.metadata.get(CACHE))


def without_caches(obj, **changes):
    """A copy of the dataclass ``obj`` with ``changes`` and every cache field reset (None)."""
    return dataclasses.replace(obj, **{**dict.fromkeys(cache_fields(obj)), **changes})


class DropsCachesOnPickle:
    """Mixin for dataclasses: pickling (``torch.save``, ``deepcopy``, DataLoader workers started by
    spawn) leaves the cache fields out; they would write a second copy of the tensors."""

    def __getstate__(self):
        return {**self.__dict__, **dict.fromkeys(cache_fields(self))}


def _device_only(fn: TensorFn, t: torch.Tensor) -> torch.Tensor:
    """``t`` moved to the device ``fn`` sends it to, keeping its dtype (``fn`` may also cast)."""
    target = fn(t[:0] if t.dim() else t.reshape(1)[:0])
    return t.to(device=target.device)


def _apply_value(value, fn: TensorFn, keep_dtype: bool):
    if isinstance(value, torch.Tensor):
        return _device_only(fn, value) if keep_dtype else fn(value)
    if isinstance(value, tuple):
        return tuple(_apply_value(v, fn, keep_dtype) for v in value)
    if isinstance(value, list):
        return [_apply_value(v, fn, keep_dtype) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return apply_to_container(value, fn, keep_dtype)
    return value


def apply_to_container(obj, fn: TensorFn, keep_dtype: bool = False):
    """A copy of the dataclass ``obj`` with ``fn`` applied to every tensor in it (or only its device)."""
    # cache fields (numpy copies) are reset: they would hold the values of before the move
    changes = {f.name: None if f.metadata.get(CACHE) else _apply_value(getattr(obj, f.name), fn, keep_dtype)
               for f in dataclasses.fields(obj)}
    return dataclasses.replace(obj, **changes)


class StatefulModule(nn.Module):
    """An ``nn.Module`` whose ``.to()`` also moves its precomputed containers.

    Subclasses list in ``_float64_buffers`` the registered buffers that keep their float64 dtype,
    and in ``_containers`` the attributes holding dataclass containers (or tuples of tensors);
    ``_float64_containers`` names those whose tensors keep their dtype. ``_after_apply`` runs after a
    move (e.g. to drop caches of numpy copies).
    """

    _float64_buffers: Sequence[str] = ()
    _containers: Sequence[str] = ()
    _float64_containers: Sequence[str] = ()

    def _apply(self, fn, recurse=True):
        kept = {n: self._buffers[n] for n in self._float64_buffers if self._buffers.get(n) is not None}
        super()._apply(fn, recurse)
        for name, t in kept.items():
            self._buffers[name] = _device_only(fn, t)
        for name in self._containers:
            value: Optional[object] = getattr(self, name, None)
            if value is not None:
                object.__setattr__(self, name, _apply_value(value, fn, name in self._float64_containers))
        self._after_apply()
        return self

    def _after_apply(self) -> None:
        pass
