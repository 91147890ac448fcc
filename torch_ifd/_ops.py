"""What the ``torch.library`` custom ops of the package share: when a traced call runs them, and
how their gradients are recomputed through the differentiable torch path.

Under ``torch.compile`` dynamo cannot trace into numba's dispatcher, so the fused CPU kernels are
registered as custom ops (:mod:`torch_ifd.planar._ops`, :mod:`torch_ifd.sphere._ops`,
the DCT shrinkage): opaque nodes of the graph with a fake implementation (the output's
shape and dtype) and an autograd formula. The formula recomputes the op's value with the torch
path under ``enable_grad`` and differentiates that (the kernels are forward only); the recomputation
is traced into the backward graph like any torch code. Eager calls do not go through the ops: they
call the kernels directly, as before (see ``docs/compile.rst``).
"""
from __future__ import annotations

from typing import Callable, List, Optional, Sequence

import torch

from ._backends import KERNEL_DTYPES, is_compiling, numba_usable

__all__ = ["traced_kernels", "recomputed_grads"]


def traced_kernels(backend: str, device: torch.device, dtype: torch.dtype) -> bool:
    """Whether a call that dynamo traces runs the kernels as custom ops: ``backend`` is ``"auto"``
    or ``"numba"``, the data is a CPU float32/float64 tensor and numba can run in this process.
    False outside ``torch.compile`` (eager calls take :func:`torch_ifd._backends.use_numba`)."""
    if not is_compiling() or backend == "torch":
        return False
    return device.type == "cpu" and dtype in KERNEL_DTYPES and numba_usable()[0]


def recomputed_grads(value: Callable[..., torch.Tensor], grad: torch.Tensor,
                     inputs: Sequence[Optional[torch.Tensor]], needs: Sequence[bool]) -> List[Optional[torch.Tensor]]:
    """The gradients of ``value(*inputs)`` (the torch path of an op) w.r.t. the inputs with ``needs``
    set, for the output gradient ``grad``; None elsewhere (and where the value does not depend on one)."""
    with torch.enable_grad():
        leaves = [t.detach().requires_grad_(bool(n)) if isinstance(t, torch.Tensor) and n else t
                  for t, n in zip(inputs, needs)]
        wrt = [t for t, n in zip(leaves, needs) if n and isinstance(t, torch.Tensor)]
        if not wrt:
            return [None] * len(leaves)
        out = value(*leaves)
        found = iter(torch.autograd.grad(out, wrt, grad, allow_unused=True))
    return [next(found) if n and isinstance(t, torch.Tensor) else None for t, n in zip(inputs, needs)]

